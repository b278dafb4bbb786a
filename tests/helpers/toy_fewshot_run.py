"""Subprocess for tests/test_toy_fewshot.py: train one toy config with its own budget, then SR@1.

    python tests/helpers/toy_fewshot_run.py CONFIG WORKDIR QUERIES SEEDS

Trains CONFIG (its own train.steps) in WORKDIR, evaluates the checkpoint with its stored
normaliser (as `tpflow-jax eval` does) at K=1 on the held-out tasks, and prints one line
`RESULT <json>` with the first and last logged losses and SR@1 (mean, 95% CI, n).

A subprocess because this work is bound by run time (1500 train steps), not compile time: the
test starts it with XLA's default CPU optimisation, not the test session's fast-compile flags.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from configs import get_config  # noqa: E402
from tpflow_jax.checkpoint import load_trained  # noqa: E402
from tpflow_jax.evaluate_toy import evaluate_toy  # noqa: E402
from tpflow_jax.train import train  # noqa: E402


def main(name: str, workdir: Path, queries: int, seeds: int) -> dict:
    _, history = train(get_config(name), workdir, progress=False)
    cfg, params, stats, step = load_trained(workdir)
    result = evaluate_toy(cfg, params, stats, shots=(1,), queries=queries, seeds=seeds, progress=False)
    return {"config": name, "step": step, "first_loss": history[0]["loss"], "last_loss": history[-1]["loss"],
            "sr_at_1": result["sr_at_k"]["1"]}


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))), flush=True)
