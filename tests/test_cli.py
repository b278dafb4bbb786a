"""`tpflow-jax` command line: configs listing, input errors (exit 2, one line), train end to end."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from configs import get_config, list_configs
from tests.helpers.common import PYTHON, REPO, STATE_OVERRIDES, subprocess_env
from tpflow_jax.checkpoint import RunCheckpoints, load_trained
from tpflow_jax.cli import main


def _set(overrides):
    return [a for o in overrides for a in ("--set", o)]


def _steps(workdir):
    return [json.loads(l)["step"] for l in (workdir / "metrics.jsonl").read_text().splitlines() if l.strip()]


def test_configs_lists_every_config(capsys):
    assert main(["configs"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in out if line.strip()]
    assert names == list_configs()
    assert {"tiny", "tpflow", "toy_tpflow", "cfm"} <= set(names)
    for line, name in zip(out, names):
        assert get_config(name).description in line


def test_unknown_config_exits_2_with_suggestion(tmp_path, capsys):
    assert main(["train", "--config", "tinyy", "--workdir", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tpflow-jax train: error: unknown config 'tinyy'") and "Did you mean ['tiny'" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "w").exists()


def test_unknown_config_real_exit_status(tmp_path):
    proc = subprocess.run([PYTHON, "-m", "tpflow_jax.cli", "train", "--config", "toy_tpflw", "--workdir",
                           str(tmp_path / "w")], cwd=REPO, env=subprocess_env(), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Did you mean ['toy_tpflow'" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("override, expected", [
    ("model.hidden_dim=big", "override model.hidden_dim='big': expected a value of type int"),
    ("train.learning_rate=fast", "override train.learning_rate='fast': expected a value of type float"),
    ("model.obs.use_image=maybe", "override model.obs.use_image='maybe': expected a value of type bool"),
    ("model.context=attention", "override model.context='attention': expected one of ['none'"),
    ("model.hiden_dim=48", "ModelConfig has no field 'hiden_dim'; did you mean ['hidden_dim'"),
    ("model.hidden_dim", "expected the form dotted.field=value"),
    ("model.num_heads=5", "config field model.hidden_dim=32: expected a multiple of model.num_heads=5"),
])
def test_bad_set_names_field_and_type(tmp_path, capsys, override, expected):
    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path / "w"), "--set", override]) == 2
    err = capsys.readouterr().err
    assert expected in err, err
    assert len(err.strip().splitlines()) == 1


def test_train_state_only_writes_checkpoints_and_metrics(tmp_path, capsys):
    # exactly the shared state-only config of the training tests: its compiled step is in the cache
    workdir = tmp_path / "run"
    args = ["train", "--config", "tiny", "--workdir", str(workdir), *_set(STATE_OVERRIDES)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"trained tiny to step 8 in {workdir}; last loss" in out
    assert RunCheckpoints(workdir, create=False).all_steps() == [4, 8]
    assert _steps(workdir) == [2, 4, 6, 8]
    records = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in records)
    assert json.loads((workdir / "config.json").read_text())["model"]["obs"]["use_image"] is False
    cfg, params, _, step = load_trained(workdir)
    assert step == 8 and not cfg.model.obs.use_image
    # running again resumes at the end: nothing new, no duplicate log lines
    assert main(args) == 0
    assert "at step 8 already: nothing to train" in capsys.readouterr().out and _steps(workdir) == [2, 4, 6, 8]
    # the same work dir with another config is refused with exit 2, naming the field
    assert main([*args, "--set", "model.hidden_dim=48"]) == 2
    assert "model.hidden_dim: 32 != 48" in capsys.readouterr().err
    # eval refuses a fake-data run with a clear message
    with pytest.raises(SystemExit, match="data.source is 'fake'"):
        main(["eval", "--workdir", str(workdir), "--json", str(tmp_path / "r.json")])


def test_train_full_tiny_config(full_tiny_run):
    """The one training of the full tiny config (RGB + ResNet + state + text): the image path trains.

    `tpflow-jax train --config tiny --steps 2 --set train.log_every=1 --set train.checkpoint_every=1`
    runs in the session fixture full_tiny_run (tests/conftest.py), whose checkpoint
    tests/test_model.py reuses for the image path's forward shapes."""
    workdir, code, out = full_tiny_run
    assert code == 0
    assert "trained tiny to step 2" in out
    assert RunCheckpoints(workdir, create=False).all_steps() == [1, 2]
    assert _steps(workdir) == [1, 2]
    cfg, params, _, step = load_trained(workdir)
    assert step == 2 and cfg.model.obs.use_image and cfg.train.steps == 20  # --steps stops early; the schedule keeps its horizon
    assert any("resnet" in "/".join(str(k) for k in path).lower() or "conv" in "/".join(str(k) for k in path).lower()
               for path, _ in __import__("jax").tree_util.tree_flatten_with_path(params)[0])


def test_eval_rejects_bad_counts(capsys):
    from configs import get_config
    from tpflow_jax.evaluate_toy import evaluate_toy

    cfg = get_config("toy_tpflow")
    for kwargs, match in (({"queries": 0}, "queries=0"), ({"seeds": -1}, "seeds=-1"), ({"shots": (7,)}, "K=7"),
                          ({"shots": ()}, "shots: empty")):
        with pytest.raises(ValueError, match=match):
            evaluate_toy(cfg, {}, {}, **kwargs)


def test_quickstart_methods_must_fit_the_plan(tmp_path, capsys):
    """--methods and --set are checked before any demo is generated: unknown names, other families and
    unknown override fields exit 2."""
    for methods, message in (("qs_tpflow,nope", "unknown config 'nope'"), ("qs_tpflow,sim_cfm", "'sim_cfm' observes")):
        assert main(["quickstart", "--out", str(tmp_path / "qs"), "--methods", methods]) == 2
        assert message in capsys.readouterr().err
    assert main(["quickstart", "--out", str(tmp_path / "qs"), "--set", "train.seeed=1"]) == 2  # --set: checked first
    assert "seeed" in capsys.readouterr().err
    assert main(["quickstart", "--suite", "toy", "--out", str(tmp_path / "qs"), "--set", "train.seed=1"]) == 2
    assert "--set train.seed=1: the toy quickstart takes no overrides" in capsys.readouterr().err
    assert not (tmp_path / "qs").exists()


def test_train_says_when_max_seconds_stopped_it_short(monkeypatch, tmp_path, capsys):
    import types

    import tpflow_jax.train as train_mod

    stopped = {"step": 0}
    monkeypatch.setattr(train_mod, "train", lambda cfg, workdir, steps=None, max_seconds=None: (
        types.SimpleNamespace(step=stopped["step"]), [{"loss": 0.5}]))
    args = ["train", "--config", "tiny", "--workdir", str(tmp_path), "--steps", "40", "--max-seconds", "9"]
    stopped["step"] = 31
    assert main(args) == 0
    assert "train: stopped at step 31 of 40 (--max-seconds=9.0); the same command resumes" in capsys.readouterr().out
    stopped["step"] = 40
    assert main(args) == 0
    assert "stopped at" not in capsys.readouterr().out


def test_compiles_persist_where_the_environment_says(monkeypatch, tmp_path):
    from tpflow_jax.cli import persist_compiles

    for tpflow, jax_dir, expected in ((None, None, str(Path.home() / ".cache" / "tpflow_jax" / "xla")),
                                      (str(tmp_path), None, str(tmp_path)), ("off", None, None),
                                      (str(tmp_path), "/elsewhere", "/elsewhere")):
        for name, value in (("TPFLOW_JAX_CACHE", tpflow), ("JAX_COMPILATION_CACHE_DIR", jax_dir)):
            if value is None:
                monkeypatch.delenv(name, raising=False)
            else:
                monkeypatch.setenv(name, value)
        persist_compiles()
        assert os.environ.get("JAX_COMPILATION_CACHE_DIR") == expected


@pytest.mark.parametrize("command", [["train", "--config", "tiny", "--workdir"], ["compare", "runs", "--out"],
                                     ["gen-demos", "--suite", "quick", "--episodes-per-task", "1", "--out"]])
def test_an_existing_file_as_the_output_directory_is_refused_before_any_work(command, tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    assert main(command + [str(target)]) == 2
    err = capsys.readouterr().err
    assert f"{command[-1]} {target}: an existing file; expected a directory" in err and "Traceback" not in err
    assert target.read_text() == "keep me"


def test_results_files_of_the_wrong_shape_name_the_field(tmp_path):
    from tpflow_jax.eval import results

    toy = tmp_path / "toy" / "results.json"
    toy.parent.mkdir()
    toy.write_text(json.dumps({"schema_version": 1, "sr_at_k": {"1": 0.5}, "shots": [1]}))
    with pytest.raises(ValueError, match="a toy-family evaluation"):
        results.load(toy.parent)
    bad = tmp_path / "bad.json"
    base = {"schema": results.SCHEMA, "schema_version": results.SCHEMA_VERSION, "method": "m", "config": {},
            "cells": [], "probes": {}, "latency": {}}
    bad.write_text(json.dumps(base | {"protocol": "oops"}))
    with pytest.raises(ValueError, match="field protocol is a str; expected a dict"):
        results.load(bad)
    bad.write_text(json.dumps(base | {"protocol": {"queries": "8"}}))
    with pytest.raises(ValueError, match="protocol.queries='8'; expected an int"):
        results.load(bad)


def test_a_checkpoint_step_without_its_state_item_is_named(tmp_path):
    step = tmp_path / "checkpoints" / "3"
    (step / "meta").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"checkpoints/3: no 'state' item \(found \['meta'\]\)"):
        RunCheckpoints(tmp_path, create=False).restore(3, None)


def test_progress_bars_in_a_log_redraw_rarely(monkeypatch):
    """stderr that is not a terminal (a log file, CI): bars redraw every LOG_INTERVAL_S, in a terminal 10 times a s."""
    import io
    import sys

    from tpflow_jax import progress

    monkeypatch.delenv("TPFLOW_NO_PROGRESS", raising=False)
    for interactive, interval in ((False, progress.LOG_INTERVAL_S), (True, 0.1)):
        stream = io.StringIO()
        monkeypatch.setattr(stream, "isatty", lambda: interactive, raising=False)
        monkeypatch.setattr(sys, "stderr", stream)
        bar = progress.progress_bar(10, "demo")
        assert bar.mininterval == interval
        bar.close()
