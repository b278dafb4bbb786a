"""The toy-family quickstart (`tpflow-jax quickstart --suite toy`): train TP-Flow and its baselines
on the 2-D toy family, evaluate few-shot, report.

CPU-only, no downloads. Writes OUT/<config>/ (checkpoints, metrics.jsonl, eval.json),
OUT/results.json and OUT/report.md, and prints the SR@K table.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from configs import get_config
from tpflow_jax.checkpoint import load_trained
from tpflow_jax.evaluate_toy import evaluate_toy
from tpflow_jax.io import atomic_write_text
from tpflow_jax.report import describe_protocol, sr_table
from tpflow_jax.train import train

METHODS = ("toy_tpflow", "toy_incontext", "toy_pooled", "toy_cfm")


def quickstart_toy(out: str | Path, methods=METHODS, steps: int | None = None, queries: int | None = None,
               seeds: int | None = None) -> dict:
    """Train and evaluate each method with its config's budget; returns name -> eval result."""
    out = Path(out)
    results, timings = {}, {}
    for name in methods:
        cfg = get_config(name)
        print(f"== {name}: {cfg.description}", flush=True)
        start = time.perf_counter()
        train(cfg, out / name, steps=steps)
        trained = time.perf_counter()
        # evaluate exactly what `tpflow-jax eval` would: the checkpoint with its stored normaliser
        cfg, params, stats, step = load_trained(out / name)
        result = evaluate_toy(cfg, params, stats, queries=queries, seeds=seeds)
        result["train_steps"] = step
        result["train_seconds"] = trained - start
        atomic_write_text(out / name / "eval.json", json.dumps(result, indent=2))
        results[name] = result
        timings[name] = (trained - start, result["eval_seconds"])
    baseline = "toy_cfm" if "toy_cfm" in results else None
    table = sr_table(results, baseline=baseline)
    first = next(iter(results.values()))
    report = "\n".join([
        "# tpflow-jax quickstart: few-shot SR@K on the toy family", "",
        describe_protocol(first), "",
        table, "",
        "| method | train steps | train s | eval s |", "|---|---|---|---|",
        *[f"| {n} | {results[n]['train_steps']} | {t:.0f} | {e:.0f} |" for n, (t, e) in timings.items()], "",
    ])
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    atomic_write_text(out / "report.md", report)
    print("\n" + table)
    print(f"\nreport: {out / 'report.md'}   results: {out / 'results.json'}   runs: {out}/<config>/")
    return results
