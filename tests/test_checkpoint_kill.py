"""A trainer SIGKILLed in the middle of a checkpoint save loses nothing but that save.

tests/helpers/kill_mid_save.py trains the shared state-only tiny config (checkpoints at steps 4
and 8) and hangs inside the step-8 save after orbax wrote the `meta` item into its temporary
step directory, before the commit file and the rename; we kill it there for real.

The uninterrupted reference run is the session fixture `state_run8` (tests/conftest.py); it is
set up before the helper starts, so the helper loads the compiled programs from the persistent
cache instead of compiling them again.
"""
from __future__ import annotations

import json
import queue
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.common import PYTHON, REPO, assert_trees_equal, leaves, state_cfg, subprocess_env
from tpflow_jax.checkpoint import COMMIT_FILE, TMP_SUFFIX, RunCheckpoints, load_trained, resolve_checkpoint
from tpflow_jax.train import train

HELPER = REPO / "tests" / "helpers" / "kill_mid_save.py"
CFG = state_cfg()


def _wait_for_marker(proc: subprocess.Popen, prefix: str, timeout: float) -> str:
    """Read proc's stdout line by line until one starts with prefix; return it."""
    lines: queue.Queue = queue.Queue()
    seen: list[str] = []

    def pump():
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    while True:
        try:
            line = lines.get(timeout=timeout)
        except queue.Empty:
            line = None
        if line is None:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"no {prefix!r} line from the helper (rc={proc.returncode}); stdout={seen}\n"
                        f"stderr tail:\n{err[-3000:]}")
        seen.append(line)
        if line.startswith(prefix):
            return line.strip()


def test_sigkill_mid_save_keeps_previous_checkpoint_and_resumes(tmp_path, state_run8):
    workdir = tmp_path / "killed"
    proc = subprocess.Popen([PYTHON, str(HELPER), str(workdir)], cwd=REPO, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        marker = _wait_for_marker(proc, "MID_SAVE ", timeout=600)
        _, step, item_dir = marker.split(" ", 2)
        item_dir = Path(item_dir)
        step_tmp = item_dir.parent
        ckpt_dir = workdir / "checkpoints"
        # the save is really in flight: its temporary step dir holds the written meta item, unfinalised
        assert int(step) == 8
        assert step_tmp.parent == ckpt_dir and step_tmp.name.startswith(f"8{TMP_SUFFIX}"), step_tmp
        assert step_tmp.is_dir() and (item_dir / "metadata").is_file()
        assert json.loads((item_dir / "metadata").read_text())["data_state"] == {"count": 8}
        assert not (step_tmp / COMMIT_FILE).exists()
        assert not (ckpt_dir / "8").exists()
        assert (ckpt_dir / "4" / COMMIT_FILE).exists()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL

    # the previous checkpoint is the latest and restores; a read-only look leaves the temporary alone
    assert step_tmp.is_dir()
    assert RunCheckpoints(workdir, create=False).latest_step() == 4
    assert resolve_checkpoint(workdir) == (workdir.absolute(), 4)
    _, params4, _, step4 = load_trained(workdir)
    assert step4 == 4 and all(np.all(np.isfinite(x)) for x in leaves(params4))
    assert step_tmp.is_dir()
    # the killed run had logged step 8 before saving it
    assert [json.loads(l)["step"] for l in (workdir / "metrics.jsonl").read_text().splitlines()] == [2, 4, 6, 8]

    # an uninterrupted run of the same length, in this process
    ref_dir, reference, _ = state_run8
    assert_trees_equal(params4, load_trained(ref_dir / "checkpoints" / "4")[1])

    # resuming the killed run finishes it bit for bit like the uninterrupted one
    state, history = train(CFG, workdir, progress=False)
    assert [h["step"] for h in history] == [6, 8]
    assert int(state.step) == 8
    assert_trees_equal(state.params, reference.params)
    assert_trees_equal(state.opt_state, reference.opt_state)
    assert RunCheckpoints(workdir, create=False).all_steps() == [4, 8]
    assert not step_tmp.exists(), "the trainer's manager should clean up the dead save's temporary"
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir() if TMP_SUFFIX in p.name) == []
    steps = [json.loads(l)["step"] for l in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6, 8]
    assert_trees_equal(load_trained(workdir)[1], reference.params)
    ref_losses = [json.loads(l)["loss"] for l in (ref_dir / "metrics.jsonl").read_text().splitlines()]
    assert [json.loads(l)["loss"] for l in (workdir / "metrics.jsonl").read_text().splitlines()] == ref_losses

