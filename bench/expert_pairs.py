"""Paired expert episodes on MJX and on the C engine: the same episode keys on both, the failures dumped.

    python bench/expert_pairs.py --tasks push_green_cube_mark_a,pour_bottle_into_cup_left --episodes 128
        [--backends mjx,host] [--out FILE]

For each task: the expert's success rate per backend over the same `episodes` episodes (keys of
`envs.demos.batch_seed(0, "diag/<task>")`), and for every episode that failed on either backend: both
outcomes, the first control step where the two engines' 10-d states differ by more than 1 cm / 0.01 rad,
the phase changes, and the final object positions. MJX on a CPU runs on one core (envs/cpu_mjx.py).
"""
from __future__ import annotations

from envs.cpu_mjx import pin_to_one_core

pin_to_one_core("bench/expert_pairs.py")  # before jax starts; a no-op where a GPU is expected

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

DIVERGE = 0.01  # state difference [m or rad] that counts as the engines' paths splitting


def failures(recs: dict) -> list[dict]:
    """One row per episode that failed on any backend of recs ({backend: run_batch records})."""
    names = list(recs)
    a, b = recs[names[0]], recs[names[-1]]
    rows = []
    for i in np.flatnonzero(~np.logical_and.reduce([r["success"] for r in recs.values()])):
        gap = np.abs(a["state"][i] - b["state"][i]).max(-1)
        row = {"episode": int(i), "diverge_step": int(np.argmax(gap > DIVERGE)) if (gap > DIVERGE).any() else -1}
        for name, r in recs.items():
            row[name] = {"success": bool(r["success"][i]), "success_step": int(r["success_step"][i]),
                         "fault": int(r["fault"][i]), "final_obj_pos": np.round(r["final_obj_pos"][i], 4).tolist(),
                         "phase_changes": np.flatnonzero(np.diff(r["phase"][i]) != 0).tolist()}
        rows.append(row)
    return rows


def main(argv=None) -> int:
    from envs.demos import batch_seed, run_batch
    from envs.sim import EnvConfig
    from tpflow_jax.benchmarks import common
    from tpflow_jax.io import atomic_write_text

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="push_green_cube_mark_a,pour_bottle_into_cup_left")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--backends", default="mjx,host")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    backends = [b for b in args.backends.split(",") if b]
    bad = [b for b in backends if b not in ("mjx", "host")]
    if bad or not backends:
        p.error(f"--backends={args.backends!r}: expected a comma-separated subset of mjx,host")
    if args.episodes < 1:
        p.error(f"--episodes={args.episodes}: expected >= 1")
    result = common.run_header("expert_pairs", episodes=args.episodes, backends=backends) | {"tasks": {}}
    for task in [t for t in args.tasks.split(",") if t]:
        recs, entry = {}, {"success_rate": {}, "seconds": {}}
        for backend in backends:
            start = time.perf_counter()
            recs[backend] = run_batch(EnvConfig(), [task] * args.episodes, batch_seed(0, f"diag/{task}"), backend=backend)
            entry["success_rate"][backend] = float(recs[backend]["success"].mean())
            entry["seconds"][backend] = round(time.perf_counter() - start, 1)
            print(f"{task} {backend}: SR {entry['success_rate'][backend]:.4f} ({entry['seconds'][backend]} s)", flush=True)
        entry["failures"] = failures(recs)
        result["tasks"][task] = entry
        for row in entry["failures"]:
            print(json.dumps({k: row[k] for k in ("episode", "diverge_step")} | {b: row[b]["success"] for b in backends}))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
