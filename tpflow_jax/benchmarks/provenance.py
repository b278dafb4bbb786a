"""Which code a benchmark record came from, without importing jax (bench/export_latency.py runs on
torch alone)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def git_commit() -> str:
    """HEAD of this checkout (+ "-dirty"), or $TPFLOW_GIT_COMMIT where set (a copied tree whose .git is stale)."""
    if os.environ.get("TPFLOW_GIT_COMMIT"):
        return os.environ["TPFLOW_GIT_COMMIT"]
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True).stdout
        return sha + ("-dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
