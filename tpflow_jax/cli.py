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
    from tpflow_jax.checkpoint import config_of, load_meta
    from tpflow_jax.io import atomic_write_text

    checkpoint = args.checkpoint or args.workdir
    if checkpoint is None:
        raise ValueError("eval: expected --checkpoint DIR (a training work dir or one checkpoint step directory)")
    cfg = config_of(load_meta(checkpoint)[0])
    source = cfg.data.source
    if source == "toy":
        if args.suite not in (None, "toy"):
            raise ValueError(f"--suite={args.suite!r}: the checkpoint was trained on the toy family; its held-out "
                             "tasks are --suite toy")
        from tpflow_jax.checkpoint import load_trained
        from tpflow_jax.evaluate_toy import evaluate_toy
        from tpflow_jax.report import sr_table

        if args.json is None and args.out is None:
            raise ValueError("eval: expected --out DIR (or --json FILE) for the results")
        cfg, params, stats, step = load_trained(checkpoint)
        result = evaluate_toy(cfg, params, stats, shots=args.shots, queries=args.queries, seeds=args.seeds)
        result["checkpoint_step"] = step
        path = args.json or args.out / "results.json"
        atomic_write_text(path, json.dumps(result, indent=2))
        print(sr_table({cfg.name: result}))
        print(f"wrote {path}")
        return 0
    if source != "sim":
        raise SystemExit(f"eval: the checkpoint's data.source is {source!r}; closed-loop evaluation needs a policy "
                         "trained on the SO-101 simulator ('sim') or the toy family ('toy')")
    if args.suite == "toy":
        raise ValueError("--suite=toy: the checkpoint was trained on the SO-101 simulator; choose a simulator suite "
                         "(target, representative, diagnostic, paper, all, quickstart or task names)")
    if args.out is None:
        raise ValueError("eval: expected --out DIR (results.json, report.md and frames.npz go there)")
    from tpflow_jax.eval.runner import evaluate
    from tpflow_jax.eval.tables import fewshot_table

    result = evaluate(checkpoint, args.out, suite=args.suite or "target", shots=args.shots or cfg.eval.shots,
                      queries=args.queries or cfg.eval.queries, seeds=args.seeds or cfg.eval.seeds,
                      backend=args.backend, batch_size=args.batch_size, demos=args.demos, pool=args.pool,
                      ode_steps=args.ode_steps, action_mode=args.action_mode)
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result, indent=1) + "\n")
    print(fewshot_table([result]))
    print(f"wrote {args.out / 'results.json'}, {args.out / 'report.md'} ({result['timings']['total_s']:.0f} s)")
    return 0


def cmd_compare(args) -> int:
    from tpflow_jax.eval.compare import compare

    r = compare(args.runs, args.out)
    print(r["markdown"])
    print(f"wrote {r['report']}, {r['json']}" + (", " + ", ".join(r["plots"]) if r["plots"] else ""))
    if r["plots_skipped"]:
        print(r["plots_skipped"])
    return 0


def cmd_quickstart(args) -> int:
    if args.suite == "toy":
        from tpflow_jax.quickstart_toy import quickstart_toy

        quickstart_toy(args.out)
        return 0
    from tpflow_jax.quickstart import quickstart

    quickstart(args.out, device=args.device)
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
                           action_mode=args.action_mode, batch_size=args.batch_size, min_sr=args.min_sr)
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
                       overwrite=args.overwrite, shard_size=args.shard_size, batch_size=args.batch_size,
                       state_obs=args.state_obs)
    ep, ok = sum(r["episodes"].values()), sum(r["successful"].values())
    print(f"gen-demos: wrote {len(r['written'])} shard(s), skipped {len(r['skipped'])} already present; "
          f"{args.out} holds {ep} episodes of {len(r['episodes'])} tasks, {ok} successful ({r['wall_s']:.1f} s)")
    low = [f"{n} ({r['successful'][n]}/{e})" for n, e in r["episodes"].items() if r["successful"][n] < e]
    if low:
        print("gen-demos: tasks with failed episodes (kept, flagged success=false): " + ", ".join(low))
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

    e = sub.add_parser("eval", help="closed-loop few-shot evaluation of a trained checkpoint on held-out tasks")
    e.add_argument("--checkpoint", default=None, help="training work dir (its latest checkpoint) or one step directory")
    e.add_argument("--workdir", default=None, help=argparse.SUPPRESS)  # the old name of --checkpoint
    e.add_argument("--suite", default=None,
                   help="target (default), representative, diagnostic, paper, all, quickstart, or task names "
                        "separated by commas; toy for toy-family checkpoints")
    e.add_argument("--out", type=Path, default=None, help="output directory: results.json, report.md, frames.npz")
    e.add_argument("--json", type=Path, default=None, help="also write the results JSON here")
    e.add_argument("--shots", type=_shots, default=None, help="K values, e.g. 1,2,4,6 (default: the config's)")
    e.add_argument("--queries", type=int, default=None, help="query episodes per task, K and seed")
    e.add_argument("--seeds", type=int, default=None, help="evaluation seeds (support sets and query episodes)")
    e.add_argument("--backend", choices=("host", "mjx"), default="host",
                   help="host: MuJoCo's C engine (CPU); mjx: one jitted closed loop (GPU)")
    e.add_argument("--batch-size", type=int, default=256, help="most query episodes per rollout call")
    e.add_argument("--demos", type=Path, default=None,
                   help="held-out demo dataset of the eval tasks (gen-demos); default: generated into OUT/heldout_demos")
    e.add_argument("--pool", type=int, default=None, help="held-out demos per task to generate (default 2 x max K)")
    e.add_argument("--ode-steps", type=int, default=None, help="ODE steps of the sampler (default: the config's)")
    e.add_argument("--action-mode", choices=("ee", "joint"), default=None,
                   help="must match the checkpoint's (default: the checkpoint's)")
    e.set_defaults(fn=cmd_eval)

    cp = sub.add_parser("compare", help="the paper's tables and plots over evaluation runs (eval --out dirs)")
    cp.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    cp.add_argument("--out", type=Path, default=Path("runs/compare"))
    cp.set_defaults(fn=cmd_compare)

    q = sub.add_parser("quickstart", help="the main job: demos, train TP-Flow and CFM, few-shot closed-loop eval, "
                                          "tables and plots (SO-101 simulator)")
    q.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    q.add_argument("--device", choices=("cpu", "gpu"), default="cpu",
                   help="cpu: small, state-only, C-engine physics; gpu: full size, 64px RGB, MJX")
    q.add_argument("--suite", choices=("sim", "toy"), default="sim",
                   help="sim: the SO-101 simulator; toy: the earlier 2-D toy-family quickstart")
    q.set_defaults(fn=cmd_quickstart)

    ts = sub.add_parser("tasks", help="list the simulator's registered tasks (split, group, instruction, perturbation)")
    ts.add_argument("--suite", default="all", help="a split (source, target, diagnostic), all, or quick")
    ts.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ts.set_defaults(fn=cmd_tasks)

    c = sub.add_parser("check-experts", help="success rates of the scripted expert and the language-only expert")
    _env_args(c, "quick")
    c.add_argument("--episodes", type=int, default=8, help="episodes per task and expert")
    c.add_argument("--json", type=Path, default=None, help="where to write the results JSON")
    c.add_argument("--min-sr", type=float, default=0.95, help="exit code 1 if a task's expert SR is below this")
    c.set_defaults(fn=cmd_check_experts)

    g = sub.add_parser("gen-demos", help="generate expert demonstrations (tpflow-sim-demos dataset, resumable)")
    _env_args(g, "source")
    g.add_argument("--episodes-per-task", type=int, required=True)
    g.add_argument("--out", type=Path, required=True, help="dataset root (train with data.source=sim data.root=DIR)")
    g.add_argument("--image-size", type=int, default=0, help="square RGB size of the front camera (0 = state only)")
    g.add_argument("--state-obs", choices=("proprio", "scene"), default="proprio",
                   help="proprio: the arm's 10-d proprioception; scene: followed by every object's and fixture's pose")
    g.add_argument("--shard-size", type=int, default=64, help="episodes per shard (fixed for a dataset)")
    g.add_argument("--resume", action="store_true", help="continue an existing dataset: completed shards are skipped")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    g.set_defaults(fn=cmd_gen_demos)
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
