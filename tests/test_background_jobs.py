"""tests/helpers/background.py: a job that stops using CPU is taken for wedged and aborted (with
its Python stacks on stderr); a job that computes is left to finish."""
from __future__ import annotations

import sys

from tests.helpers import background
from tests.helpers.common import subprocess_env

BLOCKED = "import threading; print('blocking', flush=True); threading.Event().wait()"
BUSY = "import time\nwhile time.process_time() < 3.0: pass\nprint('done')"


def _wait(key: str, code: str, stall_s: float, progress_cpu_s: float = background.PROGRESS_CPU_S):
    job = background.start(key, [sys.executable, "-c", code], subprocess_env(PYTHONFAULTHANDLER="1"))
    try:
        return job, *job.wait(timeout=120, stall_s=stall_s, progress_cpu_s=progress_cpu_s)
    finally:
        job.stop()


def test_blocked_job_is_aborted_as_stalled_with_its_stacks():
    job, code, out, err = _wait("stall_blocked", BLOCKED, stall_s=1.0)
    assert job.stalled and code != 0 and "blocking" in out
    assert "Fatal Python error: Aborted" in err and "threading" in err, err


def test_computing_job_is_not_taken_for_stalled():
    # computes for longer than stall_s; 0.1 CPU s per second is a tenth of a core, which the suite's
    # start (background jobs starting beside it on 2 cores) still leaves the child
    job, code, out, _ = _wait("stall_busy", BUSY, stall_s=1.0, progress_cpu_s=0.1)
    assert not job.stalled and code == 0 and "done" in out
