"""Few-shot closed-loop evaluation of a trained checkpoint on the SO-101 simulator.

    result = evaluate("runs/sim_tpflow", "runs/sim_tpflow/eval", suite="target", shots=(1, 2, 4, 6),
                      queries=128, seeds=3, backend="mjx")

For every eval task, seed and K the support set (tpflow_jax/eval/support.py) is encoded once;
then all query episodes of all cells roll out in batches of at most `batch_size` episodes with the
frozen policy in the loop (tpflow_jax/eval/loop.py). Cells (one support set and its Q query
episodes) per task and seed:
  main     every K: the task's queries with its clean support (diagnostics: the degraded support);
  clean    diagnostics, every K: the base task's queries (the same episodes) with clean support;
  bumped   K = quality K, tasks with a manipulated object: the same queries, the object knocked
           at step BUMP_STEP (contact recovery).
Probes on the side: prototype stability (cosine of the representations of disjoint support subsets)
and gate activation against Gaussian support noise. Writes OUT/results.json (schema in
tpflow_jax/eval/results.py), OUT/report.md and OUT/frames.npz (rollout frames for the frame grid).
"""
from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tpflow_jax import metrics
from tpflow_jax.benchmarks.common import time_compiled
from tpflow_jax.data.episodic import subsample_frames
from tpflow_jax.eval import loop, probes, suites
from tpflow_jax.eval.film import film as film_episodes
from tpflow_jax.eval.plan import BUMP_SPEED, BUMP_STEP, batch_of, batches, cell_demos, episodes, plan_cells, quality_k
from tpflow_jax.eval import support as sup
from tpflow_jax.io import atomic_write_bytes
from tpflow_jax.progress import progress_bar

JERK_THRESHOLD = {"ee": 0.5, "joint": 5.0}  # ||second difference|| of executed actions, env units
ENCODE_BATCH = 8  # support sets per encode call (one compile)
LATENCY_CALLS = 20


def _check_int(flag: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{flag}={value!r}: expected an int >= {lo}")
    return int(value)


def _check_args(cfg, shots, queries, seeds, backend, batch_size, ode_steps):
    shots = tuple(shots)
    if not shots:
        raise ValueError("--shots: empty; expected at least one K, e.g. 1,2,4,6")
    for k in shots:
        if not isinstance(k, (int, np.integer)) or not 1 <= k <= cfg.model.max_shots:
            raise ValueError(f"--shots: K={k!r} outside 1..model.max_shots={cfg.model.max_shots} of the checkpoint")
    _check_int("--queries", queries, 1)
    _check_int("--seeds", seeds, 1)
    _check_int("--batch-size", batch_size, 1)
    if ode_steps is not None:
        _check_int("--ode-steps", ode_steps, 1)
    if backend not in ("host", "mjx"):
        raise ValueError(f"--backend={backend!r}: expected 'host' or 'mjx'")
    if cfg.model.obs.text_mode == "embedding":
        raise ValueError("checkpoint: model.obs.text_mode='embedding' needs precomputed instruction embeddings, "
                         "which the simulator does not provide; evaluate a 'bytes' or 'none' text model")
    return tuple(sorted(set(int(k) for k in shots)))


def _check_devices(devices, backend: str) -> int:
    """Devices the MJX rollout splits its batches over: all local ones when None; 1 on the host."""
    available = jax.local_device_count()
    if devices is None:
        return available if backend == "mjx" else 1
    devices = _check_int("--devices", devices, 1)
    if devices > available:
        raise ValueError(f"--devices={devices}: only {available} local device(s) ({jax.devices()[0].platform})")
    if backend == "host" and devices > 1:
        raise ValueError(f"--devices={devices} with --backend=host: the C engine runs on the CPU; "
                         "use --backend mjx to split episodes over devices")
    return devices


class _Encoder:
    """Encodes support sets in fixed batches of ENCODE_BATCH (one compile) and keeps the caches.
    A support set in memory holds only the T' frames per demo the model reads (subsample_frames)."""

    def __init__(self, cfg, params, stats, tokens: dict):
        from tpflow_jax.model import api

        self.cfg, self.params, self.stats, self.tokens = cfg, params, stats, tokens
        self.fn = jax.jit(lambda p, s: api.encode_support(cfg, p, s))
        self.none_cache = None if cfg.model.uses_support else api.encode_support(cfg, params, None)

    def arrays(self, demos: dict, task: str) -> dict:
        m = self.cfg.model
        return sup.support_arrays(subsample_frames(demos, m.tokens_per_demo), m.max_shots, m.tokens_per_demo,
                                  self.stats, self.tokens[task])

    def encode(self, sets: list[dict]):
        """sets: model support arrays -> caches with a leading set axis (len(sets), ...)."""
        if self.none_cache is not None:
            return jax.tree.map(lambda x: jnp.broadcast_to(x, (len(sets),) + x.shape), self.none_cache)
        out = []
        for i in range(0, len(sets), ENCODE_BATCH):
            part = sets[i:i + ENCODE_BATCH]
            part = part + [part[0]] * (ENCODE_BATCH - len(part))
            batch = {k: np.stack([s[k] for s in part]) for k in part[0]}
            n = min(ENCODE_BATCH, len(sets) - i)
            out.append(jax.tree.map(lambda x, n=n: x[:n], self.fn(self.params, batch)))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *out)


def _out_of_memory(err: Exception) -> bool:
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def _record(out: dict, rows: np.ndarray, rec: dict, exec_steps: int, threshold: float) -> None:
    """Per-episode outcomes and action metrics of one batch's first len(rows) episodes into out."""
    r = slice(0, rows.size)
    q = metrics.chunk_quality(rec["chunks"][r], rec["chunk_active"][r])
    out["success"][rows] = rec["success"][r]
    out["success_step"][rows] = rec["success_step"][r]
    out["fault"][rows] = rec["fault"][r]
    out["steps"][rows] = np.asarray(rec["active"][r]).sum(1)
    out["smoothness"][rows] = q["smoothness"]
    out["action_norm"][rows] = q["action_norm"]
    out["replan_error"][rows] = metrics.replan_error(rec["chunks"][r], rec["chunk_active"][r], exec_steps)
    out["jerk_events"][rows] = metrics.jerk_events(rec["actions"][r], rec["active"][r], threshold)


def _run_batches(ep, cells, caches, params, cfg, env, policy, backend, batch_size, exec_steps, threshold,
                 progress, devices: int = 1) -> tuple[dict, list[float], int]:
    """Per-episode outcomes of every episode (longest tasks first, in equal batches of at most
    batch_size: plan.batches, so MJX compiles one rollout), the host loop's policy-call wall times and
    the batch size run. On MJX each batch is split over the first `devices` local devices (batch_size
    rounded up to a multiple of them), and a batch that runs out of device memory is retried at half
    the size, with the pending episodes re-split (episodes do not depend on their batch)."""
    n = ep["cell"].size
    out = {k: np.zeros(n, dt) for k, dt in (("success", bool), ("success_step", np.int32), ("fault", np.int32),
                                           ("steps", np.int32), ("smoothness", np.float64),
                                           ("action_norm", np.float64), ("replan_error", np.float64),
                                           ("jerk_events", np.int64))}
    pending = np.argsort(-ep["horizon"], kind="stable")
    run = None
    if backend == "mjx":
        run = loop.make_mjx_rollout(env, policy, cfg, int(ep["horizon"].max()), exec_steps, devices)
        batch_size = -(-batch_size // devices) * devices
    policy_jit, policy_s = jax.jit(policy), []
    bar = progress_bar(n, f"eval ({backend})", enabled=progress)
    queue, used = batches(pending, batch_size, devices), 0
    try:
        while queue:
            rows, real = queue[0]
            batch = batch_of(ep, rows)
            if backend == "mjx":
                try:
                    rec = jax.device_get(run(params, caches, batch))
                except Exception as err:  # XlaRuntimeError: its module differs between jax versions
                    if not _out_of_memory(err) or batch_size <= devices:
                        raise
                    batch_size = max(devices, rows.size // 2 // devices * devices)
                    print(f"eval: batch of {rows.size} episodes ran out of device memory; retrying with {batch_size}",
                          flush=True)
                    queue = batches(pending, batch_size, devices)
                    continue
            else:
                rec = loop.rollout_host(loop.host_env(env, rows.size), policy_jit, params, caches, batch,
                                        int(ep["horizon"][rows].max()), exec_steps, cfg)
                policy_s += rec["policy_s"]
            _record(out, rows[:real], rec, exec_steps, threshold)
            pending, queue, used = pending[real:], queue[1:], rows.size
            bar.update(real)
    finally:
        bar.close()
    return out, policy_s, used


def _latency(policy, params, caches, ep, cfg) -> dict:
    """Wall time of one chunk (B = 1) of the loop's policy, jitted and compiled beforehand; median of
    LATENCY_CALLS calls (the inputs' values do not change the work: zeros of the right shapes)."""
    o = cfg.model.obs
    obs = {"state": jnp.zeros((1, o.state_dim))}
    if o.use_image:
        obs["image"] = jnp.zeros((1, o.image_size, o.image_size, 3), jnp.uint8)
    text = loop.instruction_features(cfg, params, jnp.asarray(ep["text"][:1]))  # once per episode, not per chunk
    args = (params, caches, jnp.zeros(1, jnp.int32), obs, text, jnp.asarray(ep["noise_keys"][:1]))
    timing = time_compiled(jax.jit(policy), [(*args, r) for r in range(LATENCY_CALLS)], LATENCY_CALLS, warmup=1)
    return {"chunk_ms_b1": timing["median_ms"], "device": str(jax.devices()[0].device_kind)}


def evaluate(checkpoint, out, *, suite: str = "target", shots=(1, 2, 4, 6), queries: int = 128, seeds: int = 3,
             backend: str = "host", batch_size: int = 256, demos=None, pool: int | None = None,
             ode_steps: int | None = None, action_mode: str | None = None, film: bool = True,
             progress: bool = True, devices: int | None = None) -> dict:
    """Evaluate the checkpoint (work dir or step dir) few-shot; write OUT/{results.json, report.md,
    frames.npz}; return the results dict (tpflow_jax/eval/results.py). devices: how many local
    devices the MJX rollout splits each batch over (default all; the host backend uses one)."""
    from envs.sim import make_env
    from envs.tasks import get_spec
    from tpflow_jax.checkpoint import load_meta, load_trained
    from tpflow_jax.eval import results as res
    from tpflow_jax.text import tokenize

    t0 = time.perf_counter()
    out = Path(out)
    cfg, params, stats, step = load_trained(checkpoint)
    data_meta = load_meta(checkpoint)[0].get("data_meta")
    shots = _check_args(cfg, shots, queries, seeds, backend, batch_size, ode_steps)
    devices = _check_devices(devices, backend)
    env_cfg = suites.env_config_for(cfg, data_meta, action_mode)
    if stats is None:
        raise ValueError(f"checkpoint {checkpoint}: no normalisation statistics stored (trained on fake data?)")
    names = suites.eval_tasks(suite)
    suites.check_held_out(names, data_meta)
    kq = quality_k(shots)
    pool = 2 * max(shots) if pool is None else _check_int("--pool", pool, max(shots))
    timings = {}
    if demos is None:
        demos = out / "heldout_demos"
        sup.ensure_heldout(demos, names, env_cfg, pool, backend=backend, seed=0, batch_size=batch_size,
                           progress=progress)
    timings["demos_s"] = time.perf_counter() - t0
    pools = sup.load_pools(demos, names, env_cfg, max(shots))
    failed = {n: sup.failed_rollout(env_cfg, suites.query_task(n), 0, backend) for n in names
              if get_spec(n).perturbation == "failed_demo"}
    tokens = {n: tokenize(get_spec(n).instruction, cfg.model.obs.text_max_len)
              for n in dict.fromkeys(list(names) + sup.demo_tasks(names))}
    cells = plan_cells(names, shots, seeds, kq)
    ep = episodes(cells, queries, tokens)
    sup.check_disjoint({n: pools[n]["seed"] for n in pools}, ep["query_seeds"])
    encoder = _Encoder(cfg, params, stats, tokens)
    t1 = time.perf_counter()
    caches = encoder.encode([encoder.arrays(cell_demos(c, pools, failed, env_cfg), c.task) for c in cells])
    timings["encode_s"] = time.perf_counter() - t1
    env = make_env(env_cfg)
    policy = loop.make_policy(cfg, stats, ode_steps)
    t2 = time.perf_counter()
    outcome, policy_s, batch_used = _run_batches(ep, cells, caches, params, cfg, env, policy, backend, batch_size,
                                                 cfg.eval.exec_steps, JERK_THRESHOLD[env_cfg.action_mode], progress,
                                                 devices)
    timings["rollout_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    probe = probes.run_probes(cfg, params, encoder, pools, names, seeds, kq, ode_steps)
    latency = _latency(policy, params, caches, ep, cfg)
    if policy_s:
        latency["host_loop_call_ms"] = 1e3 * float(np.median(policy_s))
    latency["rollout_devices"] = devices
    timings["probes_s"] = time.perf_counter() - t3
    film_batch = min(batch_used, ep["cell"].size) if backend == "host" else 1
    frames = film_episodes(cells, ep, caches, params, cfg, env, policy, cfg.eval.exec_steps, kq, film_batch) if film else None
    timings["total_s"] = time.perf_counter() - t0
    result = res.build(cfg, checkpoint=str(Path(checkpoint).absolute()), step=step, suite=suite, names=names,
                       shots=shots, queries=queries, seeds=seeds, backend=backend, env_cfg=env_cfg,
                       ode_steps=ode_steps or cfg.flow.ode_steps,
                       pool={t: int(len(p["lengths"])) for t, p in pools.items()}, demos=str(demos), kq=kq,
                       jerk_threshold=JERK_THRESHOLD[env_cfg.action_mode], cells=cells, ep=ep, outcome=outcome,
                       probes=probe, latency=latency, timings=timings, bump=(BUMP_STEP, BUMP_SPEED),
                       batch_size=batch_used)
    res.write(out, result)
    if frames is not None:
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, **frames)
        atomic_write_bytes(out / "frames.npz", buf.getvalue())
    return result
