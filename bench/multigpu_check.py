"""Multi-device training checks for the multi-GPU run (bench/scripts/multigpu.sh).

    python bench/multigpu_check.py losses ONE_DIR N_DIR [--rtol 0.01]   # loss curves of two work dirs
    python bench/multigpu_check.py digest DIR                           # the latest checkpoint, restored here

`losses` compares the metrics.jsonl of the same config trained on 1 and on N devices (the same
global batch, so the same data): per logged step the relative loss difference, its maximum, and
PASS when it stays under --rtol. `digest` restores DIR's latest checkpoint on this process's
default device (tpflow_jax.checkpoint.load_trained) and prints its step and a SHA-256 of the
params: run it once with CUDA_VISIBLE_DEVICES=0 and once on all devices; equal digests mean the
N-device checkpoint restores bit for bit on one device. Prints one JSON line each.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def losses(one: Path, many: Path) -> dict:
    """{step: (loss on 1 device, loss on N)} over the steps both logs have."""
    def read(d: Path) -> dict:
        path = d / "metrics.jsonl"
        if not path.exists():
            raise SystemExit(f"{path}: no such file (train the work dir first)")
        return {r["step"]: r["loss"] for r in map(json.loads, path.read_text().splitlines()) if "loss" in r}

    a, b = read(one), read(many)
    steps = sorted(set(a) & set(b))
    if not steps:
        raise SystemExit(f"{one} and {many}: no logged step in common")
    return {s: (a[s], b[s]) for s in steps}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    lo = sub.add_parser("losses")
    lo.add_argument("one", type=Path)
    lo.add_argument("many", type=Path)
    lo.add_argument("--rtol", type=float, default=0.01)
    dg = sub.add_parser("digest")
    dg.add_argument("workdir", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "losses":
        pairs = losses(args.one, args.many)
        rel = {s: abs(b - a) / max(abs(a), 1e-12) for s, (a, b) in pairs.items()}
        worst = max(rel.values())
        print(json.dumps({"check": "losses", "steps": list(pairs), "loss_one": [a for a, _ in pairs.values()],
                          "loss_many": [b for _, b in pairs.values()], "max_rel_diff": worst, "rtol": args.rtol,
                          "verdict": "PASS" if worst < args.rtol else "FAIL"}))
        return 0 if worst < args.rtol else 1
    import jax

    from tpflow_jax.checkpoint import load_trained, tree_digest

    _, params, _, step = load_trained(args.workdir)
    print(json.dumps({"check": "digest", "workdir": str(args.workdir), "step": step, "devices": jax.device_count(),
                      "restored_on": sorted({d.id for x in jax.tree.leaves(params) for d in x.sharding.device_set}),
                      "sha256": tree_digest(params)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
