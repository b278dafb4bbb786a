"""`tpflow-jax` command line: thin wrappers, each command calls one library function."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _shots(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shots {text!r}: expected comma-separated integers such as 1,2,4,6")


def cmd_configs(args) -> int:
    from configs import get_config, list_configs

    for name in list_configs():
        print(f"{name:16s} {get_config(name).description}")
    return 0


def cmd_train(args) -> int:
    from configs import get_config
    from tpflow_jax.train import train

    cfg = get_config(args.config, args.set)
    state, history = train(cfg, args.workdir, steps=args.steps)
    last = history[-1] if history else {}
    print(f"trained {cfg.name} to step {int(state.step)} in {args.workdir}; last loss {last.get('loss', float('nan')):.4f}")
    return 0


def cmd_eval(args) -> int:
    from tpflow_jax.checkpoint import load_trained
    from tpflow_jax.evaluate_toy import evaluate_toy
    from tpflow_jax.io import atomic_write_text
    from tpflow_jax.report import sr_table

    cfg, params, stats, step = load_trained(args.workdir)
    if cfg.data.source != "toy":
        raise SystemExit(f"eval: the checkpoint's data.source is {cfg.data.source!r}; only 'toy' runs can be "
                         "evaluated until the simulator lands")
    result = evaluate_toy(cfg, params, stats, shots=args.shots, queries=args.queries, seeds=args.seeds)
    result["checkpoint_step"] = step
    atomic_write_text(args.json, json.dumps(result, indent=2))
    print(sr_table({cfg.name: result}))
    print(f"wrote {args.json}")
    return 0


def cmd_quickstart(args) -> int:
    from tpflow_jax.quickstart import quickstart

    quickstart(args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tpflow-jax", description="TP-Flow: task-prototype guided flow matching")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("configs", help="list the named configs").set_defaults(fn=cmd_configs)

    t = sub.add_parser("train", help="train a named config (resumes from the work dir's latest checkpoint)")
    t.add_argument("--config", required=True)
    t.add_argument("--workdir", required=True)
    t.add_argument("--steps", type=int, default=None, help="total steps (default: the config's train.steps)")
    t.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="dotted override, repeatable")
    t.set_defaults(fn=cmd_train)

    e = sub.add_parser("eval", help="few-shot SR@K of a trained toy run on its held-out tasks")
    e.add_argument("--workdir", required=True, help="training work dir or one checkpoint step directory")
    e.add_argument("--json", required=True, type=Path, help="where to write the results JSON")
    e.add_argument("--shots", type=_shots, default=None)
    e.add_argument("--queries", type=int, default=None)
    e.add_argument("--seeds", type=int, default=None)
    e.set_defaults(fn=cmd_eval)

    q = sub.add_parser("quickstart", help="the main job: train TP-Flow and baselines on the toy family, evaluate, report")
    q.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    q.set_defaults(fn=cmd_quickstart)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from tpflow_jax.train import NonFiniteLossError

    try:
        return args.fn(args)
    except ValueError as err:  # bad input: one clear line, no traceback
        print(f"tpflow-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLossError as err:
        print(f"tpflow-jax {args.command}: {err}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
