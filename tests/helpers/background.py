"""Subprocess jobs that a test module starts as soon as the session's tests are collected.

Most of the suite is compile-bound and keeps about one CPU core busy. A few tests delegate a
long, self-contained piece of work to a subprocess (the toy result test's training runs, the
8-device training, the MJX check, the simulated-arm JAX/torch episodes); started right after
collection, that work runs on the otherwise idle core while the other tests run, and the test that owns it (moved to the end of the session) only
collects and checks the result. Nothing is weakened: the owning test makes exactly the same
checks on exactly the same work.

A test module opts in with a function `start_background_jobs()` that calls `start(...)`;
tests/conftest.py calls it after collection when that module has selected tests (set
TPFLOW_TEST_BACKGROUND=0 to start each job only when its test runs). The test calls `result(key)`,
which starts the job if nobody did and waits for it. stdout/stderr go to files, never to pipes
that nobody reads while the job runs. Jobs run niced (TPFLOW_TEST_BACKGROUND_NICE, default 10; 0
for normal priority): the session's own tests are the critical path, and at equal priority the job
processes (five at once) share the two cores with them as equals (fresh clone on the 2-core CI
machine, 2026-12-20: 1034 s of tests at normal priority, 769 s niced). The jobs' owners run last,
when the jobs get every core.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from tests.helpers.common import REPO

_JOBS: dict[str, "Job"] = {}
POLL_S = 5.0  # how often a waiting test looks at its job
NICENESS = int(os.environ.get("TPFLOW_TEST_BACKGROUND_NICE", "10"))  # the session's own tests come first
PROGRESS_CPU_S = 1.0  # CPU seconds a job must use to count as making progress


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process `pid` (all its threads) from /proc; None without /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def enabled() -> bool:
    return os.environ.get("TPFLOW_TEST_BACKGROUND", "1") != "0"


class Job:
    def __init__(self, key: str, argv: list[str], env: dict):
        self.key = key
        self.dir = Path(tempfile.mkdtemp(prefix=f"tpflow_bg_{key}_"))
        self.workdir = self.dir / "work"
        argv = [str(a).replace("{workdir}", str(self.workdir)) for a in argv]
        env = {k: v.replace("{workdir}", str(self.workdir)) for k, v in env.items()}
        self._out, self._err = open(self.dir / "stdout", "w"), open(self.dir / "stderr", "w")
        if NICENESS and shutil.which("nice"):  # the `nice` program: no Python code between fork and exec
            argv = ["nice", "-n", str(NICENESS), *argv]
        self.proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=self._out, stderr=self._err, text=True)
        self.started = time.monotonic()
        self.stalled = False

    def wait(self, timeout: float, stall_s: float | None = None,
             progress_cpu_s: float = PROGRESS_CPU_S) -> tuple[int, str, str]:
        """(returncode, stdout, stderr) once the job ends; kills it after timeout seconds, or as soon
        as it has used less than progress_cpu_s of CPU in stall_s seconds (`stalled` is then set:
        a wedged process sleeps, a slow one on a loaded machine still computes). A stalled job
        gets SIGABRT first, so a job run with PYTHONFAULTHANDLER=1 prints where its threads were."""
        deadline = time.monotonic() + timeout
        poll_s = POLL_S if stall_s is None else min(POLL_S, stall_s / 4)
        mark_t, mark_cpu = time.monotonic(), cpu_seconds(self.proc.pid)
        while True:
            try:
                self.proc.wait(timeout=max(0.0, min(poll_s, deadline - time.monotonic())))
                break
            except subprocess.TimeoutExpired:
                now, cpu = time.monotonic(), cpu_seconds(self.proc.pid)
                if now >= deadline:
                    self._end(signal.SIGKILL)
                    break
                if stall_s is None or cpu is None or mark_cpu is None:
                    continue
                if cpu - mark_cpu >= progress_cpu_s:
                    mark_t, mark_cpu = now, cpu
                elif now - mark_t >= stall_s:
                    self.stalled = True
                    self._end(signal.SIGABRT)
                    break
        self._out.close()
        self._err.close()
        return self.proc.returncode, (self.dir / "stdout").read_text(), (self.dir / "stderr").read_text()

    def _end(self, sig: int) -> None:
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._out.close()
        self._err.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def start(key: str, argv: list[str], env: dict) -> Job:
    """Start the job `key` (once): argv and env with "{workdir}" replaced by the path of a fresh
    directory that does not exist yet (the job creates it)."""
    if key not in _JOBS:
        _JOBS[key] = Job(key, argv, env)
    return _JOBS[key]


def result(key: str, argv: list[str], env: dict, timeout: float,
           stall_s: float | None = None) -> tuple[int, str, str, Path]:
    """Wait for the job (starting it now if it was not started): (returncode, stdout, stderr, workdir).
    See Job.wait for timeout and stall_s."""
    job = start(key, argv, env)
    code, out, err = job.wait(timeout, stall_s)
    return code, out, err, job.workdir


def json_result(key: str, argv: list[str], env: dict, timeout: float) -> tuple[dict, Path]:
    """result() of a job that prints one line `RESULT <json>`: (the parsed JSON, workdir). Fails the
    calling test (with the tail of stderr or stdout) if the job exits non-zero or prints no single
    RESULT line."""
    code, out, err, workdir = result(key, argv, env, timeout=timeout)
    assert code == 0, err[-4000:]
    lines = [l for l in out.splitlines() if l.startswith("RESULT ")]
    assert len(lines) == 1, out[-2000:]
    return json.loads(lines[0][len("RESULT "):]), workdir


def stop_all() -> None:
    """Kill every job still running and delete their directories (end of the session)."""
    while _JOBS:
        _JOBS.popitem()[1].stop()
