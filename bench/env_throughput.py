"""SO-101 simulator throughput: control and physics steps per second vs parallel episodes.

    python bench/env_throughput.py [--batches 64,256,1024,4096] [--steps 20] [--image-sizes 0,64,96]
                                   [--backends mjx,host] [--task tray_red_cube_a] [--mixed]
                                   [--modes env,physics,render] [--humanoid] [--max-geom-pairs K]
                                   [--scene full|task] [--repeats 3] [--profile DIR]
                                   [--out FILE]

Modes (one record each per backend, batch size and image size):
  env       `SO101Env.step` (action sanitising, IK of the `ee` action, `substeps` physics steps,
            faults, success predicate, observation and, with --image-sizes > 0, the RGB render).
            MJX: `jit` of a `lax.scan` over --steps control steps of `vmap(env.step)`, random `ee`
            actions drawn inside the scan. host: `envs.host.HostEnv.step` (C MuJoCo physics, the
            rest jitted JAX on the CPU), episodes x control steps / wall.
  render    (--image-sizes > 0) the camera alone: `vmap(SO101Env.observe)` (state vector + RGB render) of every
            episode's reset state, --steps times in a `lax.scan` (the geoms nudged by 1e-6 m per step so no
            render is hoisted out of the loop): `images_per_s` = episodes x steps / wall. Both backends (the
            render is JAX either way; host takes its states from `HostEnv.reset`).
  physics   the scene's bare physics: `vmap(mjx.step)` (host: `mujoco.mj_step` per episode) for
            --steps x substeps steps from the task's reset state, with the scene's own solver options
            (MJX: the nominal model, jax's default matmul precision).
  physics_full (MJX) `physics` at the simulator's full matmul precision (`envs.precision`): physics
            against physics_full is the cost of the precision alone.
  physics_env  (MJX) the same with what `env` adds to the physics: each episode's randomised model
            fields and the simulator's full matmul precision; physics_full against physics_env is the
            cost of the batched model fields, env against physics_env the cost of the IK, the predicate,
            the observation and the faults.
  humanoid  (--humanoid) the yardstick of MuJoCo's `mujoco/mjx/testspeed.py`: the humanoid shipped
            in the mujoco-mjx package (test_data/humanoid/humanoid.xml), its options overridden as
            testspeed's defaults do (CG solver, 1 iteration, 4 line-search iterations), qvel ~ 0.01 N(0, 1),
            the same number of physics steps per call as `physics`. Records of the scene then carry
            `vs_humanoid`: their physics steps/s over the humanoid's at the same backend and batch.

--scene task simulates the scene of `EnvConfig(scene_tasks=...)` that holds only what the benchmarked task(s) use
(envs/scene.py); full (default) the whole task-suite scene.
--max-geom-pairs K replaces the scene's MJX pair culling (its custom numeric `max_geom_pairs`; -1 = every
pair at every step), so one process measures one setting and two runs give the ratio.
MJX timings: compile (trace + lower + compile) reported separately as `compile_s`; then one warm
call; then --repeats timed calls (`block_until_ready`), median reported (all kept in `wall_s`).
Physics steps/s = episodes x control steps x substeps / wall (substeps = 1 / (control_hz x timestep)).
Output: JSON (device, versions, git commit, command line, records) to --out, default
bench/results/env_throughput_<device>.json, and a Markdown table on stdout.
On a CPU keep it small (MJX there is ~3 ms per physics step per episode and compiles take ~30-40 s):
`--batches 4 --steps 2`.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs.mjx_import import mjx  # noqa: E402
from tpflow_jax.benchmarks import common, trace_summary  # noqa: E402

MODES = ("env", "physics", "render")
# testspeed.py's defaults
HUMANOID_OPTIONS = {"solver": "cg", "iterations": 1, "ls_iterations": 4}


def _ints(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None


def _choices(allowed: tuple[str, ...]):
    """argparse type: a comma-separated subset of `allowed`."""
    def parse(text: str) -> list[str]:
        out = [t.strip() for t in text.split(",") if t.strip()]
        if not out or set(out) - set(allowed):
            raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated subset of {', '.join(allowed)}")
        return out
    return parse


def humanoid_path() -> Path:
    """humanoid.xml of the installed mujoco-mjx package (test_data/humanoid/), else a search."""
    base = Path(mjx.__file__).resolve().parent
    p = base / "test_data" / "humanoid" / "humanoid.xml"
    if p.exists():
        return p
    found = sorted(base.rglob("humanoid.xml")) or sorted(Path(mujoco.__file__).resolve().parent.rglob("humanoid.xml"))
    if not found:
        raise FileNotFoundError(f"no humanoid.xml under {base}: is mujoco-mjx installed with its test data?")
    return found[0]


def _time_jitted(fn, args, repeats: int, profile: Path | None = None) -> dict:
    """{"compile_s", "wall_s" of `repeats` warm calls[, "profile": 2 more calls traced under `profile`]}."""
    compiled, compile_s = common.compile_fn(fn, args)
    out = {"compile_s": compile_s, "wall_s": common.wall_times(compiled, args, repeats)}
    if profile is not None:
        out["profile"] = trace_summary.profile_or_error(lambda: jax.block_until_ready(compiled(*args)), 2, profile)
    return out


def _task_names(task: str, mixed: bool) -> list[str]:
    from envs.tasks import task_names

    return list(task_names("source")) if mixed else [task]


def _task_batch(names: list[str], batch: int):
    from envs.tasks import stack_tasks

    return stack_tasks([names[i % len(names)] for i in range(batch)])


def _random_actions(key, batch: int, dim: int):
    a = jax.random.uniform(key, (batch, dim), minval=-0.5, maxval=0.5)
    return a.at[:, -1].set((a[:, -1] + 0.5))  # gripper target in [0, 1]


def bench_mjx_env(env, tasks, batch: int, steps: int, repeats: int, profile: Path | None = None) -> dict:
    reset = jax.jit(jax.vmap(env.reset))
    state = jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(0), batch), tasks))
    step = jax.vmap(env.step)
    dim = env.action_dim

    def run(state, key):
        def body(s, k):
            return step(s, _random_actions(k, batch, dim)), None

        s, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s.obs, s.data.qpos, s.info["success"]  # outputs that depend on the physics (no dead code)

    return _time_jitted(run, (state, jax.random.PRNGKey(1)), repeats, profile)


def bench_render(env, tasks, batch: int, steps: int, repeats: int, backend: str, profile: Path | None = None) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    if backend == "mjx":
        state = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(keys, tasks))
    else:
        from envs.host import HostEnv

        state = HostEnv(env, batch).reset(keys, tasks)
    observe = jax.vmap(env.observe)

    def run(data, info):
        def body(total, i):
            image = observe(data.replace(geom_xpos=data.geom_xpos + 1e-6 * i), info)["image"]
            return total + image.astype(jnp.float32).mean(), None

        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(steps, dtype=jnp.float32))[0]

    return _time_jitted(run, (state.data, state.info), repeats, profile)


def _time_physics(batched_step, args: tuple, nstep: int, repeats: int, wrap=lambda fn: fn,
                  profile: Path | None = None) -> dict:
    """Timing of `lax.scan` over nstep calls of batched_step(data, *rest) for args = (data, *rest);
    wrap(run) is what gets jitted (e.g. under a matmul precision)."""
    def run(d, *rest):
        d, _ = jax.lax.scan(lambda d, _: (batched_step(d, *rest), None), d, None, length=nstep)
        return d.qpos

    return _time_jitted(wrap(run), args, repeats, profile)


def bench_mjx_physics(model: mjx.Model, data, batch: int, nstep: int, repeats: int, wrap=lambda fn: fn,
                      profile: Path | None = None) -> dict:
    return _time_physics(jax.vmap(lambda x: mjx.step(model, x)), (data,), nstep, repeats, wrap, profile)


def bench_mjx_physics_as_env(env, state, nstep: int, repeats: int, profile: Path | None = None) -> dict:
    """The `physics` program with what the env step adds to it: each episode's randomised model fields
    (`env.model_for`) and the simulator's matmul precision (`full_precision`)."""
    from envs.precision import full_precision

    return _time_physics(jax.vmap(lambda x, r: mjx.step(env.model_for(r), x)), (state.data, state.info["dr"]),
                         nstep, repeats, wrap=full_precision, profile=profile)


def bench_host_env(env, tasks, batch: int, steps: int, repeats: int) -> dict:
    from envs.host import HostEnv

    host = HostEnv(env, batch)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    act_keys = jax.random.split(jax.random.PRNGKey(1), steps)
    actions = [np.asarray(_random_actions(k, batch, env.action_dim)) for k in act_keys]
    t0 = time.perf_counter()
    state = host.step(host.reset(keys, tasks), actions[0])  # compiles the jitted parts
    jax.block_until_ready(state.obs)
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(repeats):
        state = host.reset(keys, tasks)
        jax.block_until_ready(state.obs)
        t0 = time.perf_counter()
        for a in actions:
            state = host.step(state, a)
        jax.block_until_ready(state.obs)
        walls.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "wall_s": walls}


def bench_host_physics(model: mujoco.MjModel, datas: list, nstep: int, repeats: int) -> dict:
    start = [(d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.mocap_pos.copy(), d.mocap_quat.copy()) for d in datas]
    walls = []
    for _ in range(repeats):
        for d, (q, v, c, mp, mq) in zip(datas, start):
            d.qpos[:], d.qvel[:], d.ctrl[:], d.mocap_pos[:], d.mocap_quat[:] = q, v, c, mp, mq
            mujoco.mj_forward(model, d)
        t0 = time.perf_counter()
        for d in datas:
            for _ in range(nstep):
                mujoco.mj_step(model, d)
        walls.append(time.perf_counter() - t0)
    return {"compile_s": 0.0, "wall_s": walls}


def _humanoid_model() -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_path(str(humanoid_path()))
    m.opt.solver = {"cg": mujoco.mjtSolver.mjSOL_CG, "newton": mujoco.mjtSolver.mjSOL_NEWTON}[HUMANOID_OPTIONS["solver"]]
    m.opt.iterations = HUMANOID_OPTIONS["iterations"]
    m.opt.ls_iterations = HUMANOID_OPTIONS["ls_iterations"]
    return m


def _humanoid_datas(m: mujoco.MjModel, batch: int) -> list:
    rng = np.random.default_rng(0)
    datas = []
    for _ in range(batch):
        d = mujoco.MjData(m)
        d.qvel[:] = 0.01 * rng.standard_normal(m.nv)
        datas.append(d)
    return datas


def run(args, emit=lambda result: None) -> dict:
    """The records of every backend x batch x image size (and the bare physics, and the humanoid);
    emit(result so far) after each."""
    from envs.precision import PRECISION, full_precision
    from envs.sim import EnvConfig, SO101Env

    names = _task_names(args.task, args.mixed)
    base = EnvConfig(scene_tasks=tuple(names) if args.scene == "task" else ())
    scene = base.scene
    if args.max_geom_pairs is not None:  # before any environment copies the model to MJX
        scene.model.numeric_data[scene.numeric_id("max_geom_pairs")] = args.max_geom_pairs
    substeps = base.substeps
    nstep = args.steps * substeps
    records = []
    header = common.run_header("env_throughput", mujoco=mujoco.__version__, mujoco_mjx=common.package_version("mujoco-mjx"),
                               sim_matmul_precision=PRECISION) | {
        "scene": {"xml": str(Path(scene.xml_path).relative_to(REPO)) if str(scene.xml_path).startswith(str(REPO))
                  else str(scene.xml_path), "timestep": float(scene.model.opt.timestep),
                  "nv": int(scene.model.nv), "ngeom": int(scene.model.ngeom), "npair": int(scene.model.npair),
                  "tasks": list(base.scene_tasks),
                  "max_geom_pairs": int(scene.model.numeric_data[scene.numeric_id("max_geom_pairs")])},
        "humanoid": {"xml": str(humanoid_path()), "options": HUMANOID_OPTIONS} if args.humanoid else None}

    def record(backend, mode, batch, image_size, res, task=None):
        wall = statistics.median(res["wall_s"])
        control = batch * args.steps / wall
        rec = {"backend": backend, "mode": mode, "task": task, "mixed": bool(args.mixed and mode != "humanoid"),
               "batch": batch, "image_size": image_size, "control_steps": args.steps, "substeps": substeps,
               "physics_steps_per_call": 0 if mode == "render" else nstep, "compile_s": round(res["compile_s"], 3),
               "wall_s_median": wall, "wall_s": res["wall_s"],
               "control_steps_per_s": control if mode == "env" else None,
               "physics_steps_per_s": None if mode == "render" else batch * nstep / wall,
               "images_per_s": control if mode == "render" else None,
               **({"profile": res["profile"]} if "profile" in res else {})}
        records.append(rec)
        emit(header | {"records": records})
        rate = (f"images {control:,.0f}/s" if mode == "render" else f"physics {rec['physics_steps_per_s']:,.0f} steps/s")
        print(f"  {backend:4s} {mode:12s} B={batch:<5d} S={image_size:<3d} compile {res['compile_s']:6.1f}s  "
              f"median {wall:.3f}s  {rate}", file=sys.stderr, flush=True)

    task_label = "source-mix" if args.mixed else args.task

    def trace_dir(mode, batch, size):  # --profile: where the mode's traced calls go (MJX only)
        return None if args.profile is None else args.profile / f"{mode}_b{batch}_s{size}"

    for backend in args.backends:
        for batch in args.batches:
            tasks = _task_batch(names, batch)
            for size in args.image_sizes if "env" in args.modes else ():
                env = SO101Env(dataclasses.replace(base, image_size=size))
                res = (bench_mjx_env(env, tasks, batch, args.steps, args.repeats, trace_dir("env", batch, size))
                       if backend == "mjx" else bench_host_env(env, tasks, batch, args.steps, args.repeats))
                record(backend, "env", batch, size, res, task_label)
            for size in [s for s in args.image_sizes if s > 0] if "render" in args.modes else ():
                env = SO101Env(dataclasses.replace(base, image_size=size))
                record(backend, "render", batch, size, bench_render(env, tasks, batch, args.steps, args.repeats, backend,
                                                                    trace_dir("render", batch, size)), task_label)
            if "physics" not in args.modes:
                continue
            # bare physics of the scene from the reset state
            env = SO101Env(base)
            if backend == "mjx":
                state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch), tasks)
                # the per-episode randomised model fields are batched data here; use the nominal model
                res = bench_mjx_physics(env.mjx_model, state.data, batch, nstep, args.repeats,
                                        profile=trace_dir("physics", batch, 0))
            else:
                from envs.host import HostEnv

                host = HostEnv(env, batch)
                host.reset(jax.random.split(jax.random.PRNGKey(0), batch), tasks)
                res = bench_host_physics(host.model, host.datas, nstep, args.repeats)
            record(backend, "physics", batch, 0, res, task_label)
            if backend == "mjx":
                record(backend, "physics_full", batch, 0,
                       bench_mjx_physics(env.mjx_model, state.data, batch, nstep, args.repeats, full_precision), task_label)
                record(backend, "physics_env", batch, 0, bench_mjx_physics_as_env(
                    env, state, nstep, args.repeats, trace_dir("physics_env", batch, 0)), task_label)
            if args.humanoid:
                m = _humanoid_model()
                datas = _humanoid_datas(m, batch)
                if backend == "mjx":
                    mx = mjx.put_model(m)
                    d = jax.vmap(lambda v: mjx.make_data(mx).replace(qvel=v))(
                        jnp.asarray(np.stack([x.qvel for x in datas]), jnp.float32))
                    res = bench_mjx_physics(mx, d, batch, nstep, args.repeats)
                else:
                    res = bench_host_physics(m, datas, nstep, args.repeats)
                record(backend, "humanoid", batch, 0, res, "humanoid")
    for r in records:
        if r["mode"] not in ("humanoid", "render"):
            ref = [h for h in records if h["mode"] == "humanoid" and h["backend"] == r["backend"]
                   and h["batch"] == r["batch"]]
            r["vs_humanoid"] = r["physics_steps_per_s"] / ref[0]["physics_steps_per_s"] if ref else None
    return header | {"records": records}


def markdown(result: dict) -> str:
    lines = [f"Device: {result['device']} ({result['platform']}), jax {result['jax']}, mujoco {result['mujoco']}, "
             f"mujoco-mjx {result['mujoco_mjx']}, commit {result['git_commit'][:12]}, "
             f"max_geom_pairs {result['scene']['max_geom_pairs']}, scene nv {result['scene']['nv']} "
             f"({', '.join(result['scene']['tasks']) or 'every task'})", "",
             "| backend | mode | task | episodes | image | control steps/s | physics steps/s | images/s | vs humanoid | "
             "compile s |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in result["records"]:
        cs, ps, ims = (f"{r[k]:,.0f}" if r.get(k) else "-" for k in ("control_steps_per_s", "physics_steps_per_s",
                                                                     "images_per_s"))
        vs = f"{r['vs_humanoid']:.3f}" if r.get("vs_humanoid") else "-"
        img = f"{r['image_size']}x{r['image_size']}" if r["image_size"] else "-"
        lines.append(f"| {r['backend']} | {r['mode']} | {r['task']} | {r['batch']} | {img} | {cs} | {ps} | {ims} | {vs} | "
                     f"{r['compile_s']:.1f} |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    from envs.cpu_mjx import gpu_expected

    gpu = gpu_expected()  # without starting jax's backends: the MJX pin (main) must come first
    p.add_argument("--batches", type=_ints, default=[64, 256, 1024, 4096] if gpu else [8, 32])
    p.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    p.add_argument("--image-sizes", type=_ints, default=[0, 64, 96] if gpu else [0])
    p.add_argument("--backends", type=_choices(("mjx", "host")), default=["mjx"] if gpu else ["mjx", "host"])
    p.add_argument("--task", default="tray_red_cube_a")
    p.add_argument("--mixed", action="store_true", help="a batch cycling over every source task instead of --task")
    p.add_argument("--modes", type=_choices(MODES), default=list(MODES),
                   help="env and/or physics (physics: the physics, physics_full and physics_env records)")
    p.add_argument("--humanoid", action="store_true", help="also time MuJoCo's MJX humanoid (testspeed yardstick)")
    p.add_argument("--max-geom-pairs", type=int, default=None,
                   help="MJX pair culling per geom-type group (-1: off); default: the scene's")
    p.add_argument("--scene", choices=("full", "task"), default="full",
                   help="the whole task-suite scene, or only what the benchmarked task(s) use")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="MJX: also trace 2 calls of the env, physics and physics_env programs under DIR; their records "
                   "get a \"profile\" summary (kernels per call, device busy fraction, top kernels)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or not args.batches or min(args.batches) < 1:
        p.error("--steps, --repeats and every batch size must be >= 1")
    if args.max_geom_pairs is not None and (args.max_geom_pairs == 0 or args.max_geom_pairs < -1):
        p.error(f"--max-geom-pairs={args.max_geom_pairs}: expected -1 (off) or a count >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if "mjx" in args.backends:
        from envs.cpu_mjx import pin_to_one_core

        pin_to_one_core("bench/env_throughput.py (mjx)")  # no-op on a GPU; the header's cpu_cores says
    out = args.out or common.default_out("env_throughput", jax.devices()[0].device_kind)
    result = run(args, emit=lambda partial: common.write_result(out, partial, complete=False))
    common.write_result(out, result)
    print(markdown(result))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
