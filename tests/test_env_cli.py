"""The simulator's commands (envs/demos.py via tpflow_jax/cli.py): tasks, check-experts, gen-demos.

Host backend only (MuJoCo's C engine, no MJX compile). Rollouts of the quick suite share one batch
shape (24 episodes, horizon 110), so after the first the persistent compilation cache serves them.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from configs import get_config
from envs import demos
from envs.dataset import DemoWriter, load_demos, read_meta, read_shard
from envs.sim import FAULTS
from envs.tasks import TASK_NAMES, get_spec, task_names
from tpflow_jax.cli import main
from tpflow_jax.data.sources import make_source


def test_tasks_json_lists_every_task(capsys):
    assert main(["tasks", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["tasks"]
    assert [r["name"] for r in rows] == list(TASK_NAMES)
    for r in rows:
        spec = get_spec(r["name"])
        assert (r["split"], r["group"], r["instruction"], r["perturbation"]) == (
            spec.split, spec.group, spec.instruction, spec.perturbation)
        assert r["max_steps"] >= 1
    assert {r["split"] for r in rows} == {"source", "target", "diagnostic"}
    assert {r["perturbation"] for r in rows if r["split"] == "diagnostic"} >= {"clutter", "occlusion"}

    assert main(["tasks", "--suite", "target", "--json"]) == 0
    assert [r["name"] for r in json.loads(capsys.readouterr().out)["tasks"]] == list(task_names("target"))
    assert main(["tasks", "--suite", "quick"]) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in demos.QUICK_SUITE) and "6 tasks in suite 'quick'" in out
    splits = [get_spec(n).split for n in demos.QUICK_SUITE]
    assert splits.count("source") == 4 and splits.count("target") == 2


def test_unknown_suite_is_a_clear_error(capsys):
    assert main(["tasks", "--suite", "sorce"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tpflow-jax tasks: error: suite: unknown suite 'sorce'")
    assert all(s in err for s in demos.SUITES) and len(err.strip().splitlines()) == 1
    assert main(["gen-demos", "--suite", "nope", "--episodes-per-task", "1", "--out", "/nonexistent/x"]) == 2
    assert "unknown suite 'nope'" in capsys.readouterr().err
    assert demos.suite_tasks("press_stapler_06cm,close_book_left") == ("press_stapler_06cm", "close_book_left")
    assert main(["tasks", "--suite", "press_stapler_06cm,close_bok_left"]) == 2
    assert "did you mean close_book_left" in capsys.readouterr().err


def test_check_experts_quick(tmp_path, capsys):
    out = tmp_path / "experts.json"
    code = main(["check-experts", "--suite", "quick", "--episodes", "2", "--json", str(out), "--min-sr", "0.5"])
    res = json.loads(out.read_text())
    assert code == (1 if res["failed"] else 0)
    assert list(res["tasks"]) == list(demos.QUICK_SUITE)
    for name, t in res["tasks"].items():
        assert (t["split"], t["group"]) == (get_spec(name).split, get_spec(name).group)
        assert 0 <= t["language_only_sr"] <= 1 and t["expert_sr"] >= 0.5, (name, t)
    expert = np.mean([t["expert_sr"] for t in res["tasks"].values()])
    lang = np.mean([t["language_only_sr"] for t in res["tasks"].values()])
    assert expert >= 0.9 and expert > lang, (expert, lang)
    groups = {get_spec(n).group for n in demos.QUICK_SUITE}
    assert set(res["groups"]) == groups and set(res["splits"]) == {"source", "target"}
    g = res["groups"]["press_stapler"]
    assert g["tasks"] == 2 and g["expert_sr"] == pytest.approx(
        np.mean([res["tasks"][n]["expert_sr"] for n in ("press_stapler_06cm", "press_stapler_08cm")]))
    assert res["config"] | {"wall_s": 0} == {"suite": "quick", "episodes": 2, "language_only_episodes": 2,
                                             "backend": "host", "seed": 0, "scene": "full",
                                             "action_mode": "ee", "batch_size": 256, "min_sr": 0.5, "wall_s": 0}
    table = capsys.readouterr().out
    assert "language-only SR" in table and all(n in table for n in demos.QUICK_SUITE)


def _fake_batch(fail: set):
    """run_batch stand-in: the full expert fails on the tasks in `fail` (its episodes faulting with
    "penetration"), language-only always fails."""
    def run_batch(config, names, seed, *, language_only=False, backend="host", pad_to=None, pad_task=None):
        lang = np.broadcast_to(np.asarray(language_only, bool), (len(names),))
        ok = np.array([n not in fail for n in names]) & ~lang
        fault = np.where(np.isin(names, list(fail)) & ~lang, FAULTS.index("penetration"), 0).astype(np.int32)
        return {"success": ok, "fault": fault}
    return run_batch


def test_check_experts_exit_code_and_json_on_failure(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sub" / "experts.json"
    monkeypatch.setattr(demos, "run_batch", _fake_batch({"tray_red_cube_a"}))
    assert main(["check-experts", "--suite", "quick", "--episodes", "3", "--json", str(out), "--batch-size", "5"]) == 1
    err = capsys.readouterr().err
    assert "expert SR < 0.95 on 1 task(s): tray_red_cube_a (0.00)" in err
    res = json.loads(out.read_text())  # written despite the failure
    assert res["failed"] == ["tray_red_cube_a"] and res["tasks"]["tray_red_cube_a"]["expert_sr"] == 0.0
    assert res["tasks"]["lift_red_cube_left"] | {"split": 0, "group": 0} == {
        "split": 0, "group": 0, "expert_sr": 1.0, "language_only_sr": 0.0, "episodes": 3, "expert_faults": 0,
        "language_only_episodes": 3, "language_only_faults": 0, "expert_fault_kinds": {},
        "language_only_fault_kinds": {}}
    tray = res["tasks"]["tray_red_cube_a"]
    assert (tray["expert_faults"], tray["expert_fault_kinds"], tray["language_only_faults"]) == (3, {"penetration": 3}, 0)
    assert res["groups"]["place"]["expert_sr"] == 0.0 and res["splits"]["source"]["expert_sr"] == 0.75
    monkeypatch.setattr(demos, "run_batch", _fake_batch(set()))
    assert main(["check-experts", "--suite", "quick", "--episodes", "1", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["failed"] == []
    assert main(["check-experts", "--suite", "quick", "--episodes", "0"]) == 2


class _Killed(Exception):
    pass


def test_check_experts_json_keeps_the_finished_tasks_of_a_run_cut_short(tmp_path, monkeypatch):
    out = tmp_path / "experts.json"
    fake, calls = _fake_batch({"tray_red_cube_a"}), []

    def run_batch(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise _Killed
        return fake(*args, **kwargs)

    monkeypatch.setattr(demos, "run_batch", run_batch)
    with pytest.raises(_Killed):  # 3 + 3 episodes per task, 5 per call: two calls finish one task
        main(["check-experts", "--suite", "quick", "--episodes", "3", "--json", str(out), "--batch-size", "5"])
    res = json.loads(out.read_text())
    done, pending = list(res["tasks"]), res["partial"]["tasks_pending"]
    assert len(done) == 1 and sorted(done + pending) == sorted(demos.QUICK_SUITE)
    assert res["partial"]["calls_done"] == 2 and res["partial"]["calls"] == -(-6 * len(demos.QUICK_SUITE) // 5)
    assert res["tasks"][done[0]]["expert_sr"] == (0.0 if done[0] == "tray_red_cube_a" else 1.0)
    monkeypatch.setattr(demos, "run_batch", fake)
    main(["check-experts", "--suite", "quick", "--episodes", "3", "--json", str(out), "--batch-size", "5"])
    res = json.loads(out.read_text())
    assert "partial" not in res and sorted(res["tasks"]) == sorted(demos.QUICK_SUITE)


def test_gen_demos_resume_and_training_source(tmp_path, monkeypatch, capsys):
    root = tmp_path / "demos"
    args = ["gen-demos", "--suite", "quick", "--episodes-per-task", "4", "--out", str(root)]
    # 1. a run killed after two shards were committed
    committed = []
    original = DemoWriter.write_shard

    def dying_write(self, task, batch, index=None, info=None):
        if len(committed) == 2:
            raise _Killed
        committed.append(task.name)
        return original(self, task, batch, index=index, info=info)

    monkeypatch.setattr(DemoWriter, "write_shard", dying_write)
    with pytest.raises(_Killed):
        main(args)
    monkeypatch.setattr(DemoWriter, "write_shard", original)
    first = list(committed)
    meta = read_meta(root)
    assert sorted(meta["tasks"]) == sorted(first)
    stamps = {n: (root / "tasks" / n / "shard-00000" / "state.npy").stat().st_mtime_ns for n in first}

    # 2. without --resume: refused; with it: only the missing shards are written, and the rerun
    # of the interrupted call reproduces the committed shards exactly
    assert main(args) == 2 and "--resume" in capsys.readouterr().err
    seen = {}
    real_run = demos.run_batch

    def spy(config, names, seed, **kw):
        rec = real_run(config, names, seed, **kw)
        seen.update(names=list(names), rec=rec, seed=seed)
        return rec

    monkeypatch.setattr(demos, "run_batch", spy)
    assert main(args + ["--resume"]) == 0
    assert "wrote 4 shard(s), skipped 2" in capsys.readouterr().out
    for n in first:
        assert (root / "tasks" / n / "shard-00000" / "state.npy").stat().st_mtime_ns == stamps[n]
        shard = read_shard(root, n, 0)
        pos = seen["names"].index(n)
        np.testing.assert_array_equal(shard["state"], seen["rec"]["state"][pos:pos + 4, :shard["state"].shape[1]])
        np.testing.assert_array_equal(shard["seed"], seen["seed"] + np.arange(pos, pos + 4))
        assert shard["info"]["info"]["batch_offset"] == pos

    # 3. resuming a complete dataset runs nothing and rewrites nothing
    monkeypatch.setattr(demos, "run_batch", lambda *a, **k: pytest.fail("no rollout expected"))
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*.npy")}
    assert main(args + ["--resume"]) == 0
    assert "wrote 0 shard(s), skipped 6" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*.npy")} == stamps

    # 4. the reader sees every task with the right shapes and metadata
    meta = read_meta(root)
    assert meta["meta"]["suite"] == "quick" and meta["meta"]["image_size"] is None
    assert meta["meta"]["generator"]["perturbations"] == {}
    data = load_demos(root, successful_only=False, extras=("phase", "success", "seed", "hidden"))
    assert sorted(data) == sorted(demos.QUICK_SUITE)
    for n, d in data.items():
        t = int(get_spec(n).build().max_steps)
        assert d["state"].shape == (4, t, 10) and d["actions"].shape == (4, t, 7), n
        assert d["phase"].shape == (4, t) and d["hidden"].shape == (4, 4) and d["seed"].dtype == np.int64
        assert d["instruction"] == get_spec(n).instruction and np.all(np.isfinite(d["state"]))
        assert np.all((d["lengths"] >= 1) & (d["lengths"] <= t))
        assert len(set(d["seed"].tolist())) == 4
    assert sum(d["success"].sum() for d in data.values()) >= 20
    assert meta["tasks"]["press_stapler_06cm"]["split"] == "source"
    assert meta["tasks"]["tray_purple_cube_b"]["split"] == "target"

    # 5. the trainer's sim source reads it
    cfg = get_config("tiny", ["data.source=sim", f"data.root={root}", "data.suite=all", "model.obs.use_image=false",
                              "model.max_shots=1", "eval.shots=1"])
    batch = make_source(cfg).next()
    assert batch["query"]["actions"].shape == (4, 2, 8, 7)
    assert batch["support_a"]["state"].shape[:2] == (4, 1)


def test_check_experts_on_the_scene_of_its_suite(tmp_path):
    """--scene suite: the expert runs in the copy of the scene that holds only the suite's items and still
    succeeds (the suite of tests/test_env.py's smaller scene: its compiled pieces are reused). A diagnostic's
    scene holds what its support demos add (the clutter task's distractor cube)."""
    from envs.sim import EnvConfig

    suite = "tray_red_cube_a,stack_blue_on_red_mark_a"
    out = tmp_path / "experts.json"
    assert main(["check-experts", "--suite", suite, "--episodes", "1", "--language-only-episodes", "1",
                 "--scene", "suite", "--json", str(out)]) == 0  # 4 episodes: test_env's batch shape
    res = json.loads(out.read_text())
    assert res["config"]["scene"] == "suite" and [t["expert_sr"] for t in res["tasks"].values()] == [1.0, 1.0]
    clutter = "diag_clutter_tray_red_cube_a"
    assert EnvConfig(scene_tasks=(clutter,)).scene.obj_present[:2].tolist() == [True, True]  # cube_b: the distractor
    assert EnvConfig(scene_tasks=("tray_red_cube_a",)).scene.obj_present[:2].tolist() == [True, False]
    assert demos.demo_meta(clutter, scene="suite").generator["env_config"]["scene"] == "suite"
    with pytest.raises(ValueError, match="--scene='tiny'"):
        demos.scene_tasks("tiny", (suite,))


def test_gen_demos_records_diagnostic_perturbations():
    """Diagnostic tasks keep their registry group; the perturbation goes to meta.generator."""
    meta = demos.demo_meta("diagnostic")
    assert meta.generator["perturbations"] == {n: get_spec(n).perturbation for n in task_names("diagnostic")}
    assert set(meta.generator["perturbations"].values()) == {"clutter", "subsample8", "pose_shift", "failed_demo",
                                                            "shifted_press", "occlusion"}
    assert demos.demo_meta("quick").generator["perturbations"] == {}


def test_an_unknown_evaluation_suite_names_the_suites_not_every_task():
    from tpflow_jax.eval.suites import SUITES, eval_tasks

    with pytest.raises(ValueError, match=r"--suite='bogus': unknown 'bogus'; expected an evaluation suite") as err:
        eval_tasks("bogus")
    assert all(s in str(err.value) for s in SUITES) and "lift_red_cube_left" not in str(err.value)
    with pytest.raises(ValueError, match="representative, paper and quickstart are evaluation suites"):
        demos.suite_tasks("representative")
