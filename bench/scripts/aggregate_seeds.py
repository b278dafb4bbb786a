"""SR@K of several training seeds per method, from `tpflow-jax eval` results (main-condition cells).

    python bench/scripts/aggregate_seeds.py RUN_DIR... [--json OUT]

Each RUN_DIR is an eval output directory (results.json inside); runs are grouped by their method.
Per method and K: the SR of every training seed, their mean and standard deviation, and a 95 %
cluster-bootstrap interval whose clusters are the (training seed, evaluation seed) pairs, then
episodes within them (tpflow_jax.metrics.bootstrap_ci, as `eval` clusters by evaluation seed).
"""
from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from tpflow_jax.eval import results
from tpflow_jax.metrics import bootstrap_ci


def aggregate(run_dirs: list[Path]) -> dict:
    by_method = collections.defaultdict(list)
    for d in run_dirs:
        r = results.load(d)
        by_method[r["method"]].append(r)
    out = {}
    for method, runs in by_method.items():
        shots = runs[0]["protocol"]["shots"]
        out[method] = {"training_seeds": [r["config"]["train"]["seed"] for r in runs], "sr_at_k": {}}
        for k in shots:
            cells = [[c for c in r["cells"] if c["condition"] == "main" and c["k"] == k] for r in runs]
            per_run = [np.concatenate([c["episodes"]["success"] for c in cs]).astype(np.float64) for cs in cells]
            groups = np.concatenate([np.full(len(c["episodes"]["success"]), 1000 * i + c["seed"])
                                     for i, cs in enumerate(cells) for c in cs])
            values = np.concatenate(per_run)
            seeds_sr = [float(v.mean()) for v in per_run]
            ci = bootstrap_ci(values, groups=groups)
            out[method]["sr_at_k"][str(k)] = {"per_seed": seeds_sr, "mean": float(np.mean(seeds_sr)),
                                              "std": float(np.std(seeds_sr)), "ci_low": ci["ci_low"],
                                              "ci_high": ci["ci_high"], "episodes": int(values.size)}
    return out


def markdown(agg: dict) -> str:
    ks = next(iter(agg.values()))["sr_at_k"].keys()
    rows = ["| method | training seeds | " + " | ".join(f"SR@{k} (per seed)" for k in ks) + " | " +
            " | ".join(f"SR@{k} mean [95% CI]" for k in ks) + " |",
            "|---|---|" + "---|" * (2 * len(ks))]
    for method, a in agg.items():
        per = [" / ".join(f"{100 * v:.1f}" for v in a["sr_at_k"][k]["per_seed"]) for k in ks]
        mean = [f"{100 * a['sr_at_k'][k]['mean']:.1f} [{100 * a['sr_at_k'][k]['ci_low']:.1f}, "
                f"{100 * a['sr_at_k'][k]['ci_high']:.1f}]" for k in ks]
        rows.append(f"| {method} | {', '.join(map(str, a['training_seeds']))} | " + " | ".join(per + mean) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    agg = aggregate(args.runs)
    if args.json:
        from tpflow_jax.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(agg, indent=2))
    print(markdown(agg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
