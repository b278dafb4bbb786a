"""`tpflow-jax` command line: thin wrappers, each command calls one library function."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tpflow_jax.export_format import TORCH_COMPILE_MODES


def _shots(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shots {text!r}: expected comma-separated integers such as 1,2,4,6")


def cmd_configs(args) -> int:
    from configs import get_config, list_configs

    names = list_configs()
    width = max(map(len, names)) + 2
    for name in names:
        print(f"{name:{width}s}{get_config(name).description}")
    return 0


def cmd_train(args) -> int:
    from configs import get_config
    from tpflow_jax.train import train

    cfg = get_config(args.config, args.set)
    state, history = train(cfg, args.workdir, steps=args.steps, max_seconds=args.max_seconds)
    if history:
        print(f"trained {cfg.name} to step {int(state.step)} in {args.workdir}; last loss {history[-1].get('loss', float('nan')):.4f}")
    else:
        print(f"{args.workdir} holds {cfg.name} at step {int(state.step)} already: nothing to train")
    target = args.steps or cfg.train.steps
    if int(state.step) < target:
        print(f"train: stopped at step {int(state.step)} of {target} (--max-seconds={args.max_seconds}); the same "
              f"command resumes from there")
    return 0


def cmd_eval(args) -> int:
    from tpflow_jax.checkpoint import config_of, load_meta
    from tpflow_jax.io import atomic_write_text

    checkpoint = args.checkpoint or args.workdir
    if checkpoint is None:
        raise ValueError("eval: expected --checkpoint DIR (a training work dir or one checkpoint step directory)")
    cfg = config_of(load_meta(checkpoint)[0])
    source = cfg.data.source
    # the options only the simulator's evaluation takes, those given (the rest keep `evaluate`'s defaults)
    simulator_options = {k: v for k, v in (("backend", args.backend), ("batch_size", args.batch_size),
                                           ("devices", args.devices), ("demos", args.demos), ("pool", args.pool),
                                           ("ode_steps", args.ode_steps), ("action_mode", args.action_mode))
                         if v is not None}
    if source == "toy":
        if args.suite not in (None, "toy"):
            raise ValueError(f"--suite={args.suite!r}: the checkpoint was trained on the toy family; its held-out "
                             "tasks are --suite toy")
        from tpflow_jax.checkpoint import load_trained
        from tpflow_jax.evaluate_toy import evaluate_toy
        from tpflow_jax.report import sr_table

        if args.json is None and args.out is None:
            raise ValueError("eval: expected --out DIR (or --json FILE) for the results")
        if simulator_options:
            flags = ", ".join("--" + k.replace("_", "-") for k in simulator_options)
            raise ValueError(f"{flags}: the checkpoint was trained on the toy family, whose evaluation takes "
                             "--shots, --queries and --seeds only")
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
                      **simulator_options)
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


def cmd_seeds(args) -> int:
    from tpflow_jax.eval.seeds import aggregate, markdown

    agg = aggregate(args.runs, args.vs)
    print(markdown(agg))
    if args.json:
        from tpflow_jax.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(agg, indent=2))
        print(f"wrote {args.json}")
    return 0


def cmd_quickstart(args) -> int:
    if args.suite == "toy":
        if args.set:
            raise ValueError(f"--set {args.set[0]}: the toy quickstart takes no overrides; expected --suite sim")
        from tpflow_jax.quickstart_toy import quickstart_toy

        quickstart_toy(args.out)
        return 0
    from tpflow_jax.quickstart import quickstart

    quickstart(args.out, device=args.device, methods=tuple(args.methods.split(",")) if args.methods else None,
               overrides=tuple(args.set))
    return 0


def cmd_tasks(args) -> int:
    from envs.demos import format_task_table, task_table

    rows = task_table(args.suite)
    if args.json:
        print(json.dumps({"suite": args.suite, "tasks": rows}, indent=2))
    else:
        print(format_task_table(rows))
        print(f"{len(rows)} task{'s' if len(rows) != 1 else ''} in suite {args.suite!r}")
    return 0


def cmd_check_experts(args) -> int:
    from envs.demos import check_experts, format_expert_table, write_json

    result = check_experts(args.suite, args.episodes, backend=args.backend, seed=args.seed,
                           action_mode=args.action_mode, batch_size=args.batch_size, min_sr=args.min_sr,
                           language_only_episodes=args.language_only_episodes, scene=args.scene,
                           on_partial=(lambda partial: write_json(args.json, partial)) if args.json else None)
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
                       state_obs=args.state_obs, scene=args.scene)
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


def cmd_export(args) -> int:
    from tpflow_jax.export import export_policy

    config = export_policy(args.checkpoint, args.out, support=args.support, task=args.task, shots=args.shots,
                           action_mode=args.action_mode, camera=args.camera, n_action_steps=args.n_action_steps,
                           use_ema=not args.no_ema, overwrite=args.overwrite, program=args.pt2)
    support = config["support"]
    print(f"exported {config['variant']} (step {config['source']['step']}) to {args.out}"
          + (f" with a {support['shots']}-shot support set of {support['task']!r}" if support else ""))
    return 0


def _camera(text: str) -> tuple[str, str | int]:
    name, sep, index = text.partition("=")
    if not sep or not name or not index:
        raise argparse.ArgumentTypeError(f"--camera {text!r}: expected NAME=INDEX (e.g. front=0) or NAME=/dev/videoN")
    return name, int(index) if index.isdigit() else index


def cmd_run_arm(args) -> int:
    from tpflow_jax.arm.robots import make_sim_follower, make_so101_follower
    from tpflow_jax.arm.runner import ArmRunner, ArmSettings, load_policy

    policy, interface = load_policy(args.policy, device=args.device, prototypes=args.prototypes,
                                    compile_mode=args.compile, threads=args.threads)
    obs = policy.cfg.model.obs
    max_steps = args.max_steps
    if args.robot == "sim":
        if not args.sim_task:
            raise ValueError("run-arm --robot sim: pass --sim-task NAME (see `tpflow-jax tasks`)")
        robot = make_sim_follower(args.sim_task, policy.camera if obs.use_image else None, obs.image_size, args.seed)
        instruction = args.task or robot.instruction
    else:
        if not args.port:
            raise ValueError("run-arm --robot so101: pass --port (the follower's serial port, e.g. /dev/ttyACM0)")
        cameras = dict(args.camera)
        if obs.use_image and policy.camera not in cameras:
            raise ValueError(f"run-arm: the policy reads camera {policy.camera!r}; pass --camera {policy.camera}=INDEX "
                             f"(got {sorted(cameras)})")
        robot = make_so101_follower(args.port, cameras, args.robot_id, args.camera_width, args.camera_height, args.fps)
        instruction = args.task or policy.support_task
    if not instruction and obs.text_mode == "bytes":
        raise ValueError("run-arm: no instruction; pass --task TEXT (the policy's support set records none)")
    if args.robot == "sim" and max_steps is None:
        max_steps = robot.max_steps
    if args.no_realtime and args.robot != "sim":
        raise ValueError("run-arm --no-realtime: only for --robot sim (the arm needs the control period)")
    settings = ArmSettings(hz=args.hz, max_steps=max_steps or 300, start_step=args.start_step,
                           realtime=not args.no_realtime, log_path=args.log, noise_seed=args.noise_seed)
    try:
        summary = ArmRunner(policy, robot, interface, instruction, settings).run()
    except RuntimeError as err:  # the runner stopped the robot; report why
        print(f"tpflow-jax run-arm: stopped: {err}", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


def _env_args(p: argparse.ArgumentParser, suite_default: str) -> None:
    p.add_argument("--suite", default=suite_default,
                   help="a split (source, target, diagnostic), all, or quick (a few tasks for CPU runs)")
    p.add_argument("--backend", choices=("host", "mjx"), default="host",
                   help="host: MuJoCo's C engine (CPU); mjx: jitted MJX (GPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-mode", choices=("ee", "joint"), default="ee")
    p.add_argument("--batch-size", type=int, default=256, help="episodes per rollout call")
    p.add_argument("--scene", choices=("full", "suite"), default="full",
                   help="full: the task-suite scene; suite: a copy that holds only the suite's objects and fixtures "
                   "(fewer dofs and contacts per physics step: faster on a GPU; envs/README.md)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tpflow-jax", description="TP-Flow: task-prototype guided flow matching")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("configs", help="list the named configs").set_defaults(fn=cmd_configs)

    t = sub.add_parser("train", help="train a named config (resumes from the work dir's latest checkpoint)")
    t.add_argument("--config", required=True)
    t.add_argument("--workdir", required=True)
    t.add_argument("--steps", type=int, default=None, help="total steps (default: the config's train.steps)")
    t.add_argument("--max-seconds", type=float, default=None,
                   help="wall-clock budget of this call: checkpoint the step reached and stop (resumable)")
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
    e.add_argument("--backend", choices=("host", "mjx"), default=None,
                   help="host (default): MuJoCo's C engine (CPU); mjx: one jitted closed loop (GPU)")
    e.add_argument("--batch-size", type=int, default=None, help="most query episodes per rollout call (default 256)")
    e.add_argument("--devices", type=int, default=None,
                   help="mjx: split each batch of episodes over this many local devices (default: all)")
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

    sd = sub.add_parser("seeds", help="SR@K (and noise-drop) over several training seeds per method: each seed's, their "
                        "mean with a Student-t interval, and differences paired by seed (eval --out dirs or stored "
                        "summaries)")
    sd.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    sd.add_argument("--vs", default=None, metavar="METHOD", help="the other methods' SR minus this method's, per seed")
    sd.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON (atomically)")
    sd.set_defaults(fn=cmd_seeds)

    q = sub.add_parser("quickstart", help="the main job: demos, train TP-Flow and CFM, few-shot closed-loop eval, "
                                          "tables and plots (SO-101 simulator)")
    q.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    q.add_argument("--methods", default=None, help="configs to compare, separated by commas (default: TP-Flow "
                   "and CFM of the device's family; e.g. qs_tpflow,qs_cfm,qs_pooled,qs_incontext)")
    q.add_argument("--device", choices=("cpu", "gpu"), default="cpu",
                   help="cpu: small, state-only, C-engine physics; gpu: full size, 64px RGB, MJX")
    q.add_argument("--suite", choices=("sim", "toy"), default="sim",
                   help="sim: the SO-101 simulator; toy: the earlier 2-D toy-family quickstart")
    q.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="dotted override of every method's config, repeatable (e.g. train.seed=1; sim suite only)")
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
    c.add_argument("--json", type=Path, default=None, help="where to write the results JSON (rewritten after every rollout "
                   "call with the tasks finished so far, marked \"partial\", then the final results)")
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

    x = sub.add_parser("export", help="a training checkpoint -> a LeRobot-style torch policy folder (docs/EXPORT.md)")
    x.add_argument("--checkpoint", required=True, help="training work dir (latest checkpoint) or one step directory")
    x.add_argument("--out", required=True, type=Path, help="the policy folder to write")
    x.add_argument("--support", type=Path, default=None, help="demo dataset (gen-demos) whose demos become the "
                   "precomputed support set")
    x.add_argument("--task", default=None, help="task of --support (needed when it holds several)")
    x.add_argument("--shots", type=int, default=None, help="demos of the support set (default: all, up to model.max_shots)")
    x.add_argument("--action-mode", choices=("joint", "ee"), default=None,
                   help="declare the SO-101 action interface when the checkpoint's data source does not record it")
    x.add_argument("--camera", default="front", help="camera name of the image input observation.images.<camera>")
    x.add_argument("--n-action-steps", type=int, default=None, help="actions executed per chunk (default "
                   "eval.exec_steps)")
    x.add_argument("--no-ema", action="store_true", help="export the raw parameters even if an EMA copy exists")
    x.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    x.add_argument("--pt2", action="store_true", help="also write online.pt2 (torch.export of the online path, "
                   "support set baked in; needs torch)")
    x.set_defaults(fn=cmd_export)

    r = sub.add_parser("run-arm", help="drive the SO-101 (LeRobot follower, or the simulator) with a policy at 10 Hz")
    r.add_argument("--policy", required=True, help="export folder (torch) or training work dir / step dir (JAX)")
    r.add_argument("--robot", choices=("so101", "sim"), default="so101")
    r.add_argument("--port", default=None, help="serial port of the follower arm (--robot so101)")
    r.add_argument("--robot-id", default=None, help="LeRobot calibration id of the follower")
    r.add_argument("--camera", type=_camera, action="append", default=[], metavar="NAME=INDEX",
                   help="OpenCV camera, repeatable; NAME must include the policy's camera")
    r.add_argument("--camera-width", type=int, default=640)
    r.add_argument("--camera-height", type=int, default=480)
    r.add_argument("--fps", type=int, default=30, help="camera frame rate")
    r.add_argument("--task", default=None, help="instruction (default: the support set's, or the sim task's)")
    r.add_argument("--sim-task", default=None, help="simulator task name (--robot sim)")
    r.add_argument("--prototypes", type=Path, default=None, help="support file to use instead of the folder's")
    r.add_argument("--max-steps", type=int, default=None, help="control steps (default: 300; sim: the task's)")
    r.add_argument("--hz", type=float, default=10.0)
    r.add_argument("--start-step", type=float, default=2.0, help="safe start: max joint change per step (deg)")
    r.add_argument("--no-realtime", action="store_true", help="do not keep the control period (simulator only)")
    r.add_argument("--log", type=Path, default=None, help="per-step latency log (JSON lines)")
    r.add_argument("--device", default="cpu", help="torch device of an exported policy")
    r.add_argument("--compile", choices=TORCH_COMPILE_MODES, default=None,
                   help="torch.compile the exported policy's sampler in this mode (reduce-overhead: CUDA graphs, "
                        "the fast choice on a GPU); compiles before the arm moves")
    r.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads of an exported policy (default torch's; 1 can be faster on a busy CPU)")
    r.add_argument("--seed", type=int, default=0, help="simulator episode seed")
    r.add_argument("--noise-seed", type=int, default=None,
                   help="draw every chunk's x_0 noise from this seed (reproducible runs; a JAX and a torch policy get the same noise)")
    r.set_defaults(fn=cmd_run_arm)
    return p


def persist_compiles() -> None:
    """Keep XLA's compiled programs between runs (a second eval or quickstart of the same shapes skips
    its compiles) in $TPFLOW_JAX_CACHE, default ~/.cache/tpflow_jax/xla ("off": no cache), unless
    JAX_COMPILATION_CACHE_DIR is set. It sets the environment only, which jax reads when first imported."""
    where = os.environ.get("TPFLOW_JAX_CACHE", str(Path.home() / ".cache" / "tpflow_jax" / "xla"))
    if where != "off":
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", where)


# the directory each command writes into, by its flag; an existing file there is refused before any work
OUTPUT_DIRS = {"train": "workdir", "eval": "out", "compare": "out", "quickstart": "out", "gen-demos": "out",
               "convert": "out", "export": "out"}


def check_output_dir(args) -> None:
    flag = OUTPUT_DIRS.get(args.command)
    path = getattr(args, flag, None) if flag else None
    if path is not None and Path(path).exists() and not Path(path).is_dir():
        raise ValueError(f"--{flag} {path}: an existing file; expected a directory to write into (or a path that "
                         "does not exist yet)")


def main(argv=None) -> int:
    persist_compiles()
    args = build_parser().parse_args(argv)
    if getattr(args, "backend", None) == "mjx":
        from envs.cpu_mjx import pin_to_one_core

        pin_to_one_core(f"{args.command} --backend mjx on the CPU")
    try:
        check_output_dir(args)
        return args.fn(args)
    except ValueError as err:  # bad input: one clear line, no traceback
        print(f"tpflow-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        # NonFiniteLossError comes from tpflow_jax.train; commands that never imported it (run-arm on a
        # computer without jax) must not import jax here
        train = sys.modules.get("tpflow_jax.train")
        if train is None or not isinstance(err, train.NonFiniteLossError):
            raise
        print(f"tpflow-jax {args.command}: {err}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
