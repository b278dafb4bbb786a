"""Few-shot evaluation on the toy family's held-out tasks: SR@K with 95% bootstrap intervals.

For every seed and K, each target task gets K fresh expert demonstrations as its support set
(a PRNG stream disjoint from the query episodes'), the prototypes are encoded once, and all
query episodes of all tasks roll out in one jitted closed loop (sample chunk -> execute
`exec_steps` actions -> replan). No gradient step at test time. K is traced and the support
is padded to max_shots, so every K shares one compilation.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax import metrics
from tpflow_jax.model import api
from tpflow_jax.progress import progress_bar
from tpflow_jax.sampling import sample_chunk
from tpflow_jax.text import tokenize_batch

SCHEMA_VERSION = 1


def _normalizers(stats: dict):
    s_mean, s_std = jnp.asarray(stats["state_mean"]), jnp.asarray(stats["state_std"])
    a_mean, a_std = jnp.asarray(stats["action_mean"]), jnp.asarray(stats["action_std"])
    return (lambda x: (x - s_mean) / s_std), (lambda a: (a - a_mean) / a_std), (lambda a: a * a_std + a_mean)


def make_toy_rollout(cfg: Config, stats: dict, task_names: tuple[str, ...], queries: int):
    """jit(params, rng, k) -> {"success": (n_tasks, Q), "final_dist": ..., "chunks": ...}."""
    from envs import toy

    m = cfg.model
    n_tasks, kmax = len(task_names), m.max_shots
    tasks = toy.stack_tasks(task_names)
    demo_tasks = toy.stack_tasks(np.repeat(task_names, kmax))
    text = jnp.asarray(tokenize_batch([toy.instruction(n) for n in task_names], m.obs.text_max_len))
    norm_s, norm_a, denorm_a = _normalizers(stats)

    def run(params, rng, k):
        k_support, k_query = jax.random.split(rng)
        demos = toy.rollout_expert(k_support, demo_tasks, num_demos=n_tasks * kmax)
        shape = (n_tasks, kmax, toy.T)
        support = {
            "state": norm_s(demos["state"].reshape(shape + (-1,))),
            "actions": norm_a(demos["actions"].reshape(shape + (-1,))),
            "lengths": jnp.broadcast_to(jnp.where(jnp.arange(kmax) < k, toy.T, 0), (n_tasks, kmax)).astype(jnp.int32),
            "text_tokens": text,
        }
        cache = api.encode_support(cfg, params, support if m.uses_support else None)
        if not m.uses_support:
            cache = api.broadcast_cache(cache, n_tasks)

        def one_task(task, task_cache, task_text, key):
            def policy(states, key):
                obs = {"state": norm_s(states), "text_tokens": jnp.broadcast_to(task_text, (states.shape[0],) + task_text.shape)}
                return denorm_a(sample_chunk(cfg, params, task_cache, obs, key))

            return toy.rollout_policy(policy, key, task, queries, m.horizon, cfg.eval.exec_steps)

        out = jax.vmap(one_task)(tasks, cache, text, jax.random.split(k_query, n_tasks))
        return {k: out[k] for k in ("success", "final_dist", "min_dist_pre", "chunks")}

    return jax.jit(run)


def evaluate_toy(cfg: Config, params, stats: dict, *, shots=None, queries=None, seeds=None,
                 split: str = "target", progress: bool = True) -> dict:
    """SR@K over the split's tasks, `queries` episodes per task and seed, seeds 0..seeds-1."""
    from envs import toy

    shots = tuple(cfg.eval.shots if shots is None else shots)
    queries = cfg.eval.queries if queries is None else queries
    seeds = cfg.eval.seeds if seeds is None else seeds
    if not shots:
        raise ValueError("shots: empty; expected at least one K, e.g. 1,2,4,6")
    for field, value in (("queries", queries), ("seeds", seeds)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{field}={value!r}: expected an integer >= 1")
    for k in shots:
        if not 1 <= k <= cfg.model.max_shots:
            raise ValueError(f"shots: K={k} outside 1..model.max_shots={cfg.model.max_shots}")
    names = toy.task_names(split)
    rollout = make_toy_rollout(cfg, stats, names, queries)
    start = time.perf_counter()
    per_k = {k: [] for k in shots}
    smooth = {k: [] for k in shots}
    bar = progress_bar(len(shots) * seeds, "eval", enabled=progress)
    for seed in range(seeds):
        for k in shots:
            key = jax.random.fold_in(jax.random.PRNGKey(10_000 + seed), k)
            out = jax.device_get(rollout(params, key, jnp.int32(k)))
            per_k[k].append(np.asarray(out["success"], np.float64))  # (n_tasks, Q)
            smooth[k].append(np.asarray(metrics.smoothness(out["chunks"])).mean())
            bar.update(1)
    bar.close()
    sr_at_k, per_task = {}, {}
    for k in shots:
        succ = np.stack(per_k[k])  # (seeds, n_tasks, Q)
        sr_at_k[str(k)] = metrics.bootstrap_ci(succ.reshape(-1), seed=k)
        per_task[str(k)] = {n: float(succ[:, i].mean()) for i, n in enumerate(names)}
    return {
        "schema_version": SCHEMA_VERSION,
        "config": cfg.name,
        "suite": f"toy/{split}",
        "tasks": list(names),
        "shots": list(shots),
        "queries": queries,
        "seeds": list(range(seeds)),
        "sr_at_k": sr_at_k,
        "fs_auc": metrics.fs_auc({k: sr_at_k[str(k)]["mean"] for k in shots}),
        "per_task_sr": per_task,
        "smoothness": {str(k): float(np.mean(smooth[k])) for k in shots},
        "eval_seconds": time.perf_counter() - start,
    }
