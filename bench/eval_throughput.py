"""Closed-loop evaluation throughput: query episodes per second against parallel episodes.

    python bench/eval_throughput.py [--config sim_tpflow | --checkpoint DIR] [--batches 64,256,1024]
                                    [--obs state,rgb] [--backend mjx|host] [--task tray_red_cube_a]
                                    [--horizon N] [--repeats 2] [--devices 1,8] [--out FILE]

What is timed is the evaluation's own closed loop (tpflow_jax/eval/loop.py): reset, then per replan
observe -> sample a chunk (the config's ODE steps, support caches encoded once beforehand) ->
execute cfg.eval.exec_steps actions, for the task's whole horizon (or --horizon). MJX: one jitted
lax.scan per batch, compile reported separately (`compile_s`), then --repeats timed calls (median).
host: the C-engine loop (tpflow_jax/eval/loop.rollout_host), first call (compiles) separate.
Without --checkpoint the policy has random weights of --config and unit normalisation: the work per
step is the same as a trained policy's. `obs=state` drops the RGB branch (model.obs.use_image=false);
`rgb` renders cfg's image size every control step. Reports episodes/s, control steps/s and the
time the issue's full evaluation (7 tasks x 4 K x 128 queries x 3 seeds = 10,752 episodes) would
take at that rate. JSON (device, versions, git commit, command, records) to --out, default
bench/results/eval_throughput_<device>.json, and a Markdown table on stdout.
`--devices 1,8` (MJX) splits each batch over the first N local devices, as `tpflow-jax eval
--devices` does (the batch is the total over the devices; a multiple of N). On a CPU keep it
small: `--backend host --batches 8 --horizon 20`.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tpflow_jax.benchmarks import common  # noqa: E402

FULL_EVAL_EPISODES = 7 * 4 * 128 * 3


def _full_eval_steps() -> int:
    """Control steps of the full evaluation if every episode ran its whole horizon."""
    from envs.tasks import get_task
    from tpflow_jax.eval.suites import REPRESENTATIVE

    return FULL_EVAL_EPISODES * int(np.mean([int(get_task(n).max_steps) for n in REPRESENTATIVE]))


def _ints(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None


def _policy_setup(args, obs: str):
    """(cfg, params, stats, caches (1 set)) for one observation mode."""
    from configs import get_config
    from tpflow_jax.checkpoint import load_trained
    from tpflow_jax.model import api

    if args.checkpoint:
        cfg, params, stats, _ = load_trained(args.checkpoint)
        if obs == "state" and cfg.model.obs.use_image:
            raise SystemExit("--obs state: the checkpoint observes RGB; benchmark it with --obs rgb")
    else:
        cfg = get_config(args.config, ["model.obs.use_image=false"] if obs == "state" else [])
        params = api.init_params(cfg, jax.random.PRNGKey(0))
        m = cfg.model
        stats = {"state_mean": np.zeros(m.obs.state_dim, np.float32), "state_std": np.ones(m.obs.state_dim, np.float32),
                 "action_mean": np.zeros(m.action_dim, np.float32), "action_std": np.ones(m.action_dim, np.float32)}
    support = jax.tree.map(lambda x: jnp.asarray(x)[None], cfg.fake_support(min(4, cfg.model.max_shots)))
    cache = api.encode_support(cfg, params, support if cfg.model.uses_support else None)
    if not cfg.model.uses_support:
        cache = api.broadcast_cache(cache, 1)
    return cfg, params, stats, cache


def _env_config(cfg):
    from envs.sim import EnvConfig, STATE_OBS

    image = cfg.model.obs.image_size if cfg.model.obs.use_image else 0
    for state_obs in STATE_OBS:
        env_cfg = EnvConfig(action_mode="ee" if cfg.model.action_dim == 7 else "joint", image_size=image,
                            state_obs=state_obs)
        if len(env_cfg.state_fields) == cfg.model.obs.state_dim:
            return env_cfg
    raise SystemExit(f"config: model.obs.state_dim={cfg.model.obs.state_dim} is no observation of the simulator")


def _batch(task: str, b: int, cfg):
    from envs.tasks import get_spec
    from tpflow_jax.eval import support as sup
    from tpflow_jax.eval.plan import stack_tasks
    from tpflow_jax.text import tokenize

    keys, noise = sup.episode_keys(sup.query_seeds(0, task, b))
    text = np.broadcast_to(tokenize(get_spec(task).instruction, cfg.model.obs.text_max_len), (b, cfg.model.obs.text_max_len))
    return {"keys": jnp.asarray(keys), "noise_keys": jnp.asarray(noise), "set_index": jnp.zeros(b, jnp.int32),
            "text": jnp.asarray(text), "tasks": stack_tasks([task] * b, [False] * b)}


def bench(args, obs: str, b: int, devices: int = 1) -> dict:
    from envs.sim import make_env
    from envs.tasks import get_task
    from tpflow_jax.eval import loop

    cfg, params, stats, caches = _policy_setup(args, obs)
    env = make_env(_env_config(cfg))
    horizon = args.horizon or int(get_task(args.task).max_steps)
    n = cfg.eval.exec_steps
    policy = loop.make_policy(cfg, stats)
    batch = _batch(args.task, b, cfg)
    walls = []
    if args.backend == "mjx":
        rollout = loop.make_mjx_rollout(env, policy, cfg, horizon, n, devices)
        run, compile_s = common.compile_fn(rollout, (params, caches, batch))
        walls = common.wall_times(run, (params, caches, batch), args.repeats)
    else:
        host, fn = loop.host_env(env, b), jax.jit(policy)
        t0 = time.perf_counter()
        loop.rollout_host(host, fn, params, caches, batch, horizon, n, cfg)
        compile_s = time.perf_counter() - t0  # first call: compiles, plus one rollout
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            rec = loop.rollout_host(host, fn, params, caches, batch, horizon, n, cfg)
            walls.append(time.perf_counter() - t0)
        horizon = int(np.asarray(rec["active"]).sum(1).max())
    wall = statistics.median(walls)
    eps = b / wall
    return {"backend": args.backend, "devices": devices, "obs": obs, "image_size": env.config.image_size, "episodes": b, "horizon": horizon,
            "exec_steps": n, "ode_steps": cfg.flow.ode_steps, "config": cfg.name, "compile_s": round(compile_s, 2),
            "wall_s": [round(w, 4) for w in walls], "episodes_per_s": round(eps, 2),
            "control_steps_per_s": round(eps * horizon, 1), "full_eval_s": round(_full_eval_steps() / (eps * horizon), 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="sim_tpflow")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--batches", type=_ints, default=[64, 256, 1024])
    p.add_argument("--obs", default="state,rgb")
    p.add_argument("--backend", choices=("mjx", "host"), default="mjx")
    p.add_argument("--task", default="tray_red_cube_a")
    p.add_argument("--horizon", type=int, default=None, help="control steps (default: the task's max_steps)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--devices", type=_ints, default=[1], help="MJX: local device counts to split batches over")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.backend == "mjx":
        from envs.cpu_mjx import pin_to_one_core

        pin_to_one_core("bench/eval_throughput.py (mjx)")  # no-op on a GPU; the header's cpu_cores says
    bad = [n for n in args.devices if not 1 <= n <= jax.local_device_count() or (n > 1 and args.backend == "host")]
    if bad:
        raise SystemExit(f"--devices {bad}: expected counts in 1..{jax.local_device_count()} (1 with --backend host)")
    bad = [(b, n) for b in args.batches for n in args.devices if b % n]
    if bad:
        raise SystemExit(f"--batches/--devices {bad}: each batch must be a multiple of each device count")
    modes = [m.strip() for m in args.obs.split(",") if m.strip()]
    if not modes or any(m not in ("state", "rgb") for m in modes):
        raise SystemExit(f"--obs {args.obs!r}: expected state, rgb or both")
    header = common.run_header("eval_throughput")
    out = args.out or common.default_out("eval_throughput", header["device"])
    records = []
    for obs in modes:
        for b in args.batches:
            for n in args.devices:
                r = bench(args, obs, b, n)
                records.append(r)
                common.write_result(out, header | {"records": records}, complete=False)
                print(json.dumps(r), flush=True)
    common.write_result(out, header | {"records": records})
    print("\n| backend | devices | obs | episodes | horizon | episodes/s | control steps/s | full eval (10.7k ep) s "
          "| compile s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in records:
        print(f"| {r['backend']} | {r['devices']} | {r['obs']} | {r['episodes']} | {r['horizon']} | {r['episodes_per_s']} | "
              f"{r['control_steps_per_s']} | {r['full_eval_s']} | {r['compile_s']} |")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
