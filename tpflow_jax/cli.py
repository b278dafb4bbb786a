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


def cmd_tasks(args) -> int:
    from envs.demos import format_task_table, task_table

    rows = task_table(args.suite)
    if args.json:
        print(json.dumps({"suite": args.suite, "tasks": rows}, indent=2))
    else:
        print(format_task_table(rows))
        print(f"{len(rows)} tasks in suite {args.suite!r}")
    return 0


def cmd_check_experts(args) -> int:
    from envs.demos import check_experts, format_expert_table, write_json

    result = check_experts(args.suite, args.episodes, backend=args.backend, seed=args.seed,
                           action_mode=args.action_mode, batch_size=args.batch_size, min_sr=args.min_sr,
                           language_only_episodes=args.language_only_episodes)
    print(format_expert_table(result))
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    if result["failed"]:
        print(f"check-experts: expert SR < {args.min_sr} on {len(result['failed'])} task(s): "
              + ", ".join(f"{n} ({result['tasks'][n]['expert_sr']:.2f})" for n in result["failed"]), file=sys.stderr)
        return 1
    return 0


def cmd_gen_demos(args) -> int:
    from envs.demos import generate_demos

    if (args.out / "dataset.json").exists() and not (args.resume or args.overwrite):
        raise ValueError(f"--out {args.out} already holds a demo dataset; pass --resume to continue it (completed "
                         "shards are skipped) or --overwrite to replace it")
    r = generate_demos(args.out, args.suite, args.episodes_per_task, image_size=args.image_size,
                       action_mode=args.action_mode, backend=args.backend, seed=args.seed, resume=args.resume,
                       overwrite=args.overwrite, shard_size=args.shard_size, batch_size=args.batch_size)
    ep, ok = sum(r["episodes"].values()), sum(r["successful"].values())
    print(f"gen-demos: wrote {len(r['written'])} shard(s), skipped {len(r['skipped'])} already present; "
          f"{args.out} holds {ep} episodes of {len(r['episodes'])} tasks, {ok} successful ({r['wall_s']:.1f} s)")
    low = [f"{n} ({r['successful'][n]}/{e})" for n, e in r["episodes"].items() if r["successful"][n] < e]
    if low:
        print("gen-demos: tasks with failed episodes (kept, flagged success=false): " + ", ".join(low))
    return 0


BENCHES = {"latency": "tpflow_jax.benchmarks.latency", "train": "tpflow_jax.benchmarks.train_throughput"}


def cmd_bench(args) -> int:
    import importlib

    return importlib.import_module(BENCHES[args.which]).main(args.bench_args)


def cmd_convert(args) -> int:
    from tpflow_jax.data.lerobot import convert_sim_demos

    r = convert_sim_demos(args.src, args.out, split=args.split, max_episodes_per_task=args.max_episodes_per_task,
                          joint_units=args.joint_units, calibration=args.calibration, version=args.codebase_version,
                          overwrite=args.overwrite)
    print(f"convert: wrote {r['episodes']} episodes ({r['frames']} frames, {r['tasks']} task strings) as a LeRobotDataset "
          f"{args.codebase_version} to {r['root']}")
    return 0


def _env_args(p: argparse.ArgumentParser, suite_default: str) -> None:
    p.add_argument("--suite", default=suite_default,
                   help="a split (source, target, diagnostic), all, or quick (a few tasks for CPU runs)")
    p.add_argument("--backend", choices=("host", "mjx"), default="host",
                   help="host: MuJoCo's C engine (CPU); mjx: jitted MJX (GPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-mode", choices=("ee", "joint"), default="ee")
    p.add_argument("--batch-size", type=int, default=256, help="episodes per rollout call")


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

    ts = sub.add_parser("tasks", help="list the simulator's registered tasks (split, group, instruction, perturbation)")
    ts.add_argument("--suite", default="all", help="a split (source, target, diagnostic), all, or quick")
    ts.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ts.set_defaults(fn=cmd_tasks)

    c = sub.add_parser("check-experts", help="success rates of the scripted expert and the language-only expert")
    _env_args(c, "quick")
    c.add_argument("--episodes", type=int, default=8, help="episodes per task and expert")
    c.add_argument("--language-only-episodes", type=int, default=None,
                   help="episodes per task of the language-only expert (default: --episodes)")
    c.add_argument("--json", type=Path, default=None, help="where to write the results JSON")
    c.add_argument("--min-sr", type=float, default=0.95, help="exit code 1 if a task's expert SR is below this")
    c.set_defaults(fn=cmd_check_experts)

    g = sub.add_parser("gen-demos", help="generate expert demonstrations (tpflow-sim-demos dataset, resumable)")
    _env_args(g, "source")
    g.add_argument("--episodes-per-task", type=int, required=True)
    g.add_argument("--out", type=Path, required=True, help="dataset root (train with data.source=sim data.root=DIR)")
    g.add_argument("--image-size", type=int, default=0, help="square RGB size of the front camera (0 = state only)")
    g.add_argument("--shard-size", type=int, default=64, help="episodes per shard (fixed for a dataset)")
    g.add_argument("--resume", action="store_true", help="continue an existing dataset: completed shards are skipped")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    g.set_defaults(fn=cmd_gen_demos)

    b = sub.add_parser("bench", help="benchmarks: latency (per chunk) or train (throughput); --help after the name")
    b.add_argument("which", choices=sorted(BENCHES))
    b.add_argument("bench_args", nargs=argparse.REMAINDER, help="the benchmark's own options")
    b.set_defaults(fn=cmd_bench)

    v = sub.add_parser("convert", help="write simulated demos (tpflow-sim-demos) as a LeRobotDataset (docs/LEROBOT.md)")
    v.add_argument("--in", dest="src", type=Path, required=True, help="tpflow-sim-demos root (gen-demos --action-mode joint)")
    v.add_argument("--out", type=Path, required=True, help="the LeRobotDataset root to write (atomically)")
    v.add_argument("--format", choices=("lerobot",), default="lerobot")
    v.add_argument("--codebase-version", choices=("v3.0", "v2.1"), default="v3.0")
    v.add_argument("--joint-units", choices=("degrees", "range_m100_100"), default="degrees",
                   help="LeRobot so101_follower units: use_degrees=True (degrees) or its default range_m100_100")
    v.add_argument("--calibration", default="", help="LeRobot calibration JSON for range_m100_100 (default: MJCF ranges)")
    v.add_argument("--split", choices=("source", "target", "diagnostic"), default=None, help="only this split's tasks")
    v.add_argument("--max-episodes-per-task", type=int, default=None)
    v.add_argument("--overwrite", action="store_true", help="replace an existing LeRobotDataset at --out")
    v.set_defaults(fn=cmd_convert)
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
