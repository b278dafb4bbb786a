"""Subprocess jobs that a test module starts as soon as the session's tests are collected.

Most of the suite is compile-bound and keeps about one CPU core busy. A few tests delegate a
long, self-contained piece of work to a subprocess (the toy result test's training runs, the
8-device training); started right after collection, that work runs on the otherwise idle core
while the other tests run, and the test that owns it (moved to the end of the session) only
collects and checks the result. Nothing is weakened: the owning test makes exactly the same
checks on exactly the same work.

A test module opts in with a function `start_background_jobs()` that calls `start(...)`;
tests/conftest.py calls it after collection when that module has selected tests (set
TPFLOW_TEST_BACKGROUND=0 to start each job only when its test runs). The test calls `result(key)`,
which starts the job if nobody did and waits for it. stdout/stderr go to files, never to pipes
that nobody reads while the job runs. Jobs run at normal priority (niced jobs starve on a busy
machine, and on an idle one the tests and the jobs share the two cores about evenly anyway).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from tests.helpers.common import REPO

_JOBS: dict[str, "Job"] = {}


def enabled() -> bool:
    return os.environ.get("TPFLOW_TEST_BACKGROUND", "1") != "0"


class Job:
    def __init__(self, key: str, argv: list[str], env: dict):
        self.key = key
        self.dir = Path(tempfile.mkdtemp(prefix=f"tpflow_bg_{key}_"))
        self.workdir = self.dir / "work"
        argv = [str(a).replace("{workdir}", str(self.workdir)) for a in argv]
        self._out, self._err = open(self.dir / "stdout", "w"), open(self.dir / "stderr", "w")
        self.proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=self._out, stderr=self._err, text=True)
        self.started = time.monotonic()

    def wait(self, timeout: float) -> tuple[int, str, str]:
        """(returncode, stdout, stderr) once the job ends; kills it after timeout seconds."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._out.close()
        self._err.close()
        return self.proc.returncode, (self.dir / "stdout").read_text(), (self.dir / "stderr").read_text()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._out.close()
        self._err.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def start(key: str, argv: list[str], env: dict) -> Job:
    """Start the job `key` (once): argv with "{workdir}" replaced by a fresh empty directory's path."""
    if key not in _JOBS:
        _JOBS[key] = Job(key, argv, env)
    return _JOBS[key]


def result(key: str, argv: list[str], env: dict, timeout: float) -> tuple[int, str, str, Path]:
    """Wait for the job (starting it now if it was not started): (returncode, stdout, stderr, workdir)."""
    job = start(key, argv, env)
    code, out, err = job.wait(timeout)
    return code, out, err, job.workdir


def stop_all() -> None:
    """Kill every job still running and delete their directories (end of the session)."""
    while _JOBS:
        _JOBS.popitem()[1].stop()
