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

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tpflow_jax import metrics
from tpflow_jax.data.episodic import subsample_frames
from tpflow_jax.eval import loop, probes, suites
from tpflow_jax.eval import support as sup
from tpflow_jax.io import atomic_write_bytes, atomic_write_text
from tpflow_jax.progress import progress_bar

BUMP_STEP, BUMP_SPEED = 8, 0.7  # as the source `correction` tasks (envs.tasks.bumped)
JERK_THRESHOLD = {"ee": 0.5, "joint": 5.0}  # ||second difference|| of executed actions, env units
ENCODE_BATCH = 8  # support sets per encode call (one compile)
FILM_SIZE = 96
FILM_COLUMNS = ("start", "1/3", "2/3", "end")
LATENCY_CALLS = 20


@dataclasses.dataclass(frozen=True)
class Cell:
    task: str
    condition: str  # main | clean | bumped
    k: int
    seed: int

    @property
    def query_task(self) -> str:
        return suites.query_task(self.task)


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


def quality_k(shots) -> int:
    """The K of the action-quality, contact-recovery and probe measurements: 4 as in the paper if run."""
    return 4 if 4 in shots else max([k for k in shots if k <= 4] or shots)


def plan_cells(names, shots, seeds: int, kq: int) -> list[Cell]:
    from envs.tasks import get_task

    cells = []
    for seed in range(seeds):
        for name in names:
            diag = suites.diagnostic_base(name) is not None
            for k in shots:
                cells.append(Cell(name, "main", k, seed))
                if diag:
                    cells.append(Cell(name, "clean", k, seed))
            if not diag and bool(np.asarray(get_task(name).obj_active).any()):
                cells.append(Cell(name, "bumped", kq, seed))
    return cells


def _cell_demos(cell: Cell, pools: dict, failed: dict, env_cfg) -> dict:
    """The raw (unnormalised) K demos of a cell's support set."""
    from envs.perturb import POST_HOC, degrade_support
    from envs.tasks import get_spec

    perturbation = get_spec(cell.task).perturbation if cell.condition == "main" else "none"
    source = cell.task if perturbation not in ("none",) + POST_HOC else cell.query_task
    demos = pools[source]
    idx = sup.permutation(cell.seed, source, len(demos["lengths"]))[: cell.k]
    chosen = sup.select(demos, idx)
    if perturbation in POST_HOC:
        rng = np.random.default_rng([cell.seed, cell.k, 17])
        chosen = degrade_support(chosen, perturbation, rng, failed=failed.get(cell.task))
    return chosen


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


def _episodes(cells: list[Cell], queries: int, tokens: dict) -> dict:
    """Flat per-episode arrays of all cells: keys, noise keys, cell index, query task, text tokens."""
    from envs.tasks import get_task

    seeds = {}
    for c in cells:
        seeds.setdefault((c.query_task, c.seed), sup.query_seeds(c.seed, c.query_task, queries))
    ep_seed = np.concatenate([seeds[(c.query_task, c.seed)] for c in cells])
    keys, noise = sup.episode_keys(ep_seed)
    cell = np.repeat(np.arange(len(cells)), queries)
    horizon = {c.query_task: int(get_task(c.query_task).max_steps) for c in cells}
    return {"seed": ep_seed, "keys": keys, "noise_keys": noise, "cell": cell,
            "task": [cells[i].query_task for i in cell], "bumped": np.array([cells[i].condition == "bumped" for i in cell]),
            "text": np.stack([tokens[cells[i].task] for i in cell]),
            "horizon": np.array([horizon[cells[i].query_task] for i in cell], np.int32), "query_seeds": seeds}


def _tasks(names, bumped):
    from envs.tasks import get_task
    from envs.task import stack

    built = {n: get_task(n) for n in dict.fromkeys(names)}
    tasks = [built[n].replace(bump_step=np.int32(BUMP_STEP), bump_speed=np.float32(BUMP_SPEED)) if b else built[n]
             for n, b in zip(names, bumped)]
    return stack(tasks)


def _batch(ep: dict, rows: np.ndarray) -> dict:
    return {"keys": jnp.asarray(ep["keys"][rows]), "noise_keys": jnp.asarray(ep["noise_keys"][rows]),
            "set_index": jnp.asarray(ep["cell"][rows], jnp.int32), "text": jnp.asarray(ep["text"][rows]),
            "tasks": _tasks([ep["task"][i] for i in rows], ep["bumped"][rows])}


def _batches(rows: np.ndarray, batch_size: int) -> list[tuple[np.ndarray, int]]:
    """(rows padded to the batch size, real count) per batch of the given row order."""
    b = min(batch_size, rows.size)
    return [(np.concatenate([rows[i:i + b], np.repeat(rows[i:i + 1], b - rows[i:i + b].size)]), rows[i:i + b].size)
            for i in range(0, rows.size, b)]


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
                 progress) -> tuple[dict, list[float], int]:
    """Per-episode outcomes of every episode (longest tasks first, in batches of at most batch_size),
    the host loop's policy-call wall times and the batch size used. On MJX a batch that runs out of
    device memory is retried at half the size (episodes do not depend on their batch)."""
    n = ep["cell"].size
    out = {k: np.zeros(n, dt) for k, dt in (("success", bool), ("success_step", np.int32), ("fault", np.int32),
                                           ("steps", np.int32), ("smoothness", np.float64),
                                           ("action_norm", np.float64), ("replan_error", np.float64),
                                           ("jerk_events", np.int64))}
    pending = np.argsort(-ep["horizon"], kind="stable")
    run = loop.make_mjx_rollout(env, policy, cfg, int(ep["horizon"].max()), exec_steps) if backend == "mjx" else None
    policy_jit, policy_s = jax.jit(policy), []
    bar = progress_bar(n, f"eval ({backend})", enabled=progress)
    try:
        while pending.size:
            rows, real = _batches(pending, batch_size)[0]
            batch = _batch(ep, rows)
            if backend == "mjx":
                try:
                    rec = jax.device_get(run(params, caches, batch))
                except Exception as err:  # XlaRuntimeError: its module differs between jax versions
                    if not _out_of_memory(err) or batch_size == 1:
                        raise
                    batch_size = max(1, rows.size // 2)
                    print(f"eval: batch of {rows.size} episodes ran out of device memory; retrying with {batch_size}",
                          flush=True)
                    continue
            else:
                rec = loop.rollout_host(loop.host_env(env, rows.size), policy_jit, params, caches, batch,
                                        int(ep["horizon"][rows].max()), exec_steps, cfg)
                policy_s += rec["policy_s"]
            _record(out, rows[:real], rec, exec_steps, threshold)
            pending = pending[real:]
            bar.update(real)
    finally:
        bar.close()
    return out, policy_s, batch_size


def _latency(policy, params, caches, ep, cfg) -> dict:
    """Wall time of one chunk (B = 1) of the loop's policy, jitted and compiled beforehand; median of
    LATENCY_CALLS calls (the inputs' values do not change the work: zeros of the right shapes)."""
    o = cfg.model.obs
    obs = {"state": jnp.zeros((1, o.state_dim))}
    if o.use_image:
        obs["image"] = jnp.zeros((1, o.image_size, o.image_size, 3), jnp.uint8)
    fn = jax.jit(policy)
    args = (params, caches, jnp.zeros(1, jnp.int32), obs, jnp.asarray(ep["text"][:1]), jnp.asarray(ep["noise_keys"][:1]))
    jax.block_until_ready(fn(*args, 0))
    wall = []
    for r in range(LATENCY_CALLS):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args, r))
        wall.append(time.perf_counter() - start)
    return {"chunk_ms_b1": 1e3 * float(np.median(wall)), "device": str(jax.devices()[0].device_kind)}


def _probe(cfg, params, encoder, pools, names, seeds, kq) -> dict:
    """Prototype stability (cosines of disjoint support subsets) and gate activation vs support noise."""
    represent, gate = probes.make_represent(cfg), probes.make_gate_probe(cfg)
    out = {"stability": [], "gates": []}
    targets = [n for n in names if suites.diagnostic_base(n) is None]
    if not targets:  # a diagnostics-only suite: the probes run on target tasks
        return out
    if represent is not None:
        sets, meta = [], []
        for name in targets:
            n = len(pools[name]["lengths"])
            k = min(kq, n // 2)
            for seed in range(seeds):
                perm = sup.permutation(seed + 1_000, name, n)
                subsets = [perm[i * k:(i + 1) * k] for i in range(min(3, n // k))]
                for a in range(len(subsets)):
                    for b in range(a + 1, len(subsets)):
                        sets += [encoder.arrays(sup.select(pools[name], subsets[a]), name),
                                 encoder.arrays(sup.select(pools[name], subsets[b]), name)]
                        meta.append({"task": name, "seed": seed, "k": k})
        reps = _representations(cfg, params, encoder, represent, sets)
        for i, m in enumerate(meta):
            out["stability"].append(m | {"cosine": float(metrics.token_cosine(reps[2 * i], reps[2 * i + 1]))})
    if gate is not None:
        sets, frames, meta = [], [], []
        for name in targets:
            demos = pools[name]
            for seed in range(seeds):
                idx = sup.permutation(seed, name, len(demos["lengths"]))[:kq]
                clean = encoder.arrays(sup.select(demos, idx), name)
                rng = np.random.default_rng([seed, 23])
                obs = _probe_obs(cfg, encoder, sup.select(demos, idx[:1]), name)
                for std in sup.GAUSSIAN_NOISE:
                    sets.append(sup.add_noise(clean, std, rng) if std else clean)
                    frames.append(obs)
                    meta.append({"task": name, "seed": seed, "noise": std})
        caches = encoder.encode(sets)
        obs = {k: jnp.asarray(np.stack([f[k] for f in frames])) for k in frames[0]}
        values = np.asarray(gate(params, caches, obs))
        out["gates"] = [m | {"gate": float(v)} for m, v in zip(meta, values)]
    return out


def _representations(cfg, params, encoder, represent, sets: list[dict]) -> np.ndarray:
    """(len(sets), M', d): the prototypes the encoder computes anyway (TP-Flow variants), Pooled-Demo
    CFM's pooled vector from its cache, else `represent` (In-Context Flow's mean support token)."""
    if cfg.model.context in ("prototypes", "pooled_support"):
        caches = encoder.encode(sets)
        reps = caches["prototypes"] if "prototypes" in caches else caches["context"]["vector"][:, None]
        return np.asarray(reps)
    return _in_batches(lambda s: represent(params, s), sets)


def _probe_obs(cfg, encoder, demo: dict, task: str) -> dict:
    """Observations of the gate probe: the T' subsampled frames of one clean demo, normalised."""
    arr = encoder.arrays(demo, task)
    obs = {"state": arr["state"][0]}
    if "image" in arr:
        obs["image"] = arr["image"][0]
    if cfg.model.obs.text_mode == "bytes":
        obs["text_tokens"] = np.broadcast_to(arr["text_tokens"], (arr["state"].shape[1],) + arr["text_tokens"].shape)
    return obs


def _in_batches(fn, sets: list[dict]) -> np.ndarray:
    out = []
    for i in range(0, len(sets), ENCODE_BATCH):
        part = sets[i:i + ENCODE_BATCH]
        n = len(part)
        part = part + [part[0]] * (ENCODE_BATCH - n)
        out.append(np.asarray(fn({k: np.stack([s[k] for s in part]) for k in part[0]}))[:n])
    return np.concatenate(out) if out else np.zeros((0,))


def _film(cells, ep, caches, params, cfg, env, policy, exec_steps, film_k, batch: int) -> dict | None:
    """Rollout frames (tasks x FILM_COLUMNS) of the first query episode of each target task's main cell
    at K = film_k, seed 0: re-run on the host engine (a batch of `batch` rows, the filmed ones first,
    so a host evaluation reuses its compiled batch) with the geometry recorded, rendered at FILM_SIZE."""
    from envs.render import RenderSpec, render
    from envs.scene import SCENE
    from envs.sim import jittered_light

    picks = [i for i, c in enumerate(cells) if c.condition == "main" and c.k == film_k and c.seed == 0
             and suites.diagnostic_base(c.task) is None]
    if not picks:
        return None
    n = len(picks)
    rows = np.array([int(np.flatnonzero(ep["cell"] == i)[0]) for i in picks])
    rows = np.concatenate([rows, np.repeat(rows[:1], max(batch, n) - n)])
    rec = loop.rollout_host(loop.host_env(env, rows.size), jax.jit(policy), params, caches, _batch(ep, rows),
                            int(ep["horizon"][rows].max()), exec_steps, cfg, film=tuple(range(n)))
    spec = RenderSpec.from_model(SCENE.model, camera=env.config.camera, height=FILM_SIZE, width=FILM_SIZE)
    draw = jax.jit(lambda xp, xm, cp, cm, rgba, size, light: render(spec, xp, xm, cp, cm, rgba, size,
                                                                    jittered_light(light))["rgb"])
    cam, f = spec.camera_id, rec["film"]
    frames, steps = [], []
    for j in range(n):
        cols = np.round(np.linspace(0, int(rec["active"][j].sum()), len(FILM_COLUMNS))).astype(int)
        dr = jax.tree.map(lambda x: x[j], rec["film_dr"])
        frames.append([np.asarray(draw(f["geom_xpos"][j, t], f["geom_xmat"][j, t], f["cam_xpos"][j, t, cam],
                                       f["cam_xmat"][j, t, cam], dr["geom_rgba"], dr["geom_size"], dr["light"]))
                       for t in cols])
        steps.append(cols)
    return {"frames": np.asarray(frames, np.uint8), "tasks": np.array([cells[i].task for i in picks]),
            "steps": np.asarray(steps), "success": rec["success"][:n], "episode_steps": rec["active"][:n].sum(1),
            "columns": np.array(FILM_COLUMNS), "rows": rows[:n]}


def evaluate(checkpoint, out, *, suite: str = "target", shots=(1, 2, 4, 6), queries: int = 128, seeds: int = 3,
             backend: str = "host", batch_size: int = 256, demos=None, pool: int | None = None,
             ode_steps: int | None = None, action_mode: str | None = None, film: bool = True,
             progress: bool = True) -> dict:
    """Evaluate the checkpoint (work dir or step dir) few-shot; write OUT/{results.json, report.md,
    frames.npz}; return the results dict (tpflow_jax/eval/results.py)."""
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
    ep = _episodes(cells, queries, tokens)
    sup.check_disjoint({n: pools[n]["seed"] for n in pools}, ep["query_seeds"])
    encoder = _Encoder(cfg, params, stats, tokens)
    t1 = time.perf_counter()
    caches = encoder.encode([encoder.arrays(_cell_demos(c, pools, failed, env_cfg), c.task) for c in cells])
    timings["encode_s"] = time.perf_counter() - t1
    env = make_env(env_cfg)
    policy = loop.make_policy(cfg, stats, ode_steps)
    t2 = time.perf_counter()
    outcome, policy_s, batch_used = _run_batches(ep, cells, caches, params, cfg, env, policy, backend, batch_size,
                                                 cfg.eval.exec_steps, JERK_THRESHOLD[env_cfg.action_mode], progress)
    timings["rollout_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    probe = _probe(cfg, params, encoder, pools, names, seeds, kq)
    latency = _latency(policy, params, caches, ep, cfg)
    if policy_s:
        latency["host_loop_call_ms"] = 1e3 * float(np.median(policy_s))
    timings["probes_s"] = time.perf_counter() - t3
    film_batch = min(batch_used, ep["cell"].size) if backend == "host" else 1
    frames = _film(cells, ep, caches, params, cfg, env, policy, cfg.eval.exec_steps, kq, film_batch) if film else None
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
