"""Held-out support demonstrations and query seeds of a few-shot evaluation.

Support sets come from a demo dataset of the eval tasks (`tpflow-sim-demos`, docs/DATASET.md):
`--demos DIR`, or one that the evaluation generates into OUT/heldout_demos with gen-demos's seed
scheme under its own seed, HELDOUT_SEED + --seed (so its episodes are not the training demos).
Query episodes start from seeds `batch_seed(seed, "eval/query/<task>") + q` and the support demos
from `batch_seed(heldout seed, "demo/<shard>/<group>") + p`: disjoint namespaces of a 2**63 space,
checked at run time (`check_disjoint`) and by tests.

For seed s and task t, the support set of size K is the first K of a permutation of the task's
successful held-out demos drawn from (s, t): support sets of one seed are nested in K. Diagnostic
tasks get their degraded support (envs/perturb.py): recorded perturbations come from the dataset
(gen-demos records a diagnostic task's support with them), post-hoc ones (subsample8, failed_demo,
occlusion) are applied here; `failed_demo` swaps in a failed language-only rollout of the task.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

HELDOUT_SEED = 7_919  # added to --seed for generated held-out demos (training datasets use seed 0..)
GAUSSIAN_NOISE = (0.0, 0.25, 0.5, 1.0)  # std (normalised units) of support noise for the gate probe
FRAME_KEYS = ("state", "actions", "image")


def query_seeds(seed: int, task: str, queries: int) -> np.ndarray:
    """(Q,) int64 episode seeds of the query episodes of `task` (a diagnostic uses its base task's)."""
    from envs.demos import batch_seed

    return batch_seed(seed, f"eval/query/{task}") + np.arange(queries, dtype=np.int64)


def episode_keys(seeds) -> tuple[np.ndarray, np.ndarray]:
    """(reset keys, policy-noise keys) (Q, 2) uint32 of episode seeds."""
    import jax

    from envs.demos import episode_key

    keys = episode_key(np.asarray(seeds))
    noise = np.asarray(jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))
    return keys, noise


def check_disjoint(support_seeds: dict, query: dict) -> None:
    """Raise if any query episode starts from the seed of a support demonstration."""
    used = set(np.concatenate([np.asarray(s, np.int64).reshape(-1) for s in support_seeds.values()]).tolist())
    for task, seeds in query.items():
        clash = used.intersection(np.asarray(seeds, np.int64).tolist())
        if clash:
            raise ValueError(f"query episodes of {task!r} reuse the seeds of support demonstrations {sorted(clash)[:4]}; "
                             "the support and query streams must be disjoint")


def demo_tasks(names) -> list[str]:
    """Tasks whose demos the evaluation of `names` needs: each target task; for a diagnostic its base
    task (the clean support, degraded here for post-hoc perturbations) and, if its perturbation is
    recorded (envs.perturb.RECORDED), the diagnostic task itself."""
    from envs.perturb import RECORDED
    from envs.tasks import get_spec
    from tpflow_jax.eval.suites import diagnostic_base

    out = []
    for n in names:
        base = diagnostic_base(n)
        out += [n] if base is None else [base] + ([n] if get_spec(n).perturbation in RECORDED else [])
    return list(dict.fromkeys(out))


def ensure_heldout(root: Path, names, env_cfg, pool: int, *, backend: str, seed: int, batch_size: int,
                   progress: bool = True) -> dict:
    """Generate (or resume) the held-out demo dataset at root: `pool` episodes per needed task."""
    from envs.demos import generate_demos

    return generate_demos(root, ",".join(demo_tasks(names)), pool, image_size=env_cfg.image_size,
                          action_mode=env_cfg.action_mode, backend=backend, seed=HELDOUT_SEED + seed,
                          resume=True, batch_size=batch_size, shard_size=min(pool, batch_size),
                          state_obs=env_cfg.state_obs, progress=progress)


def load_pools(root, names, env_cfg, need: int) -> dict:
    """{task: demos with "seed"} of the needed tasks; errors if the dataset does not fit env_cfg or a
    task has fewer than `need` successful demos."""
    from envs.dataset import load_demos, read_meta

    meta = read_meta(root)["meta"]
    for field, want in (("action_mode", env_cfg.action_mode), ("state_fields", list(env_cfg.state_fields))):
        if meta[field] != want:
            raise ValueError(f"--demos {root}: the dataset's {field} is {meta[field]!r}; the checkpoint needs {want!r}")
    if env_cfg.image_size and meta["image_size"] != env_cfg.image_size:
        raise ValueError(f"--demos {root}: the dataset stores image_size={meta['image_size']}; the checkpoint "
                         f"observes {env_cfg.image_size}x{env_cfg.image_size} RGB")
    pools = load_demos(root, tasks=demo_tasks(names), with_images=bool(env_cfg.image_size), extras=("seed",))
    for task in demo_tasks(names):
        have = 0 if task not in pools else len(pools[task]["lengths"])
        if have < need:
            raise ValueError(f"--shots: K={need} needs {need} successful held-out demonstrations of {task!r}; "
                             f"{root} has {have} (generate more with a larger --pool or a new --out)")
    return pools


def permutation(seed: int, task: str, n: int) -> np.ndarray:
    """The support order of task's n held-out demos for eval seed `seed`."""
    return np.random.default_rng([seed, zlib.crc32(task.encode())]).permutation(n)


def failed_rollout(env_cfg, task: str, seed: int, backend: str, tries: int = 16) -> dict:
    """A failed language-only episode of `task` (the failed demo of the failed_demo diagnostic)."""
    from envs.demos import batch_seed, run_batch

    rec = run_batch(env_cfg, [task] * tries, batch_seed(seed, f"eval/failed/{task}"), language_only=True,
                    backend=backend)
    failed = np.flatnonzero(~rec["success"])
    if failed.size == 0:
        raise ValueError(f"failed_demo diagnostic: all {tries} language-only rollouts of {task!r} succeeded; "
                         "there is no failed demonstration to swap in")
    i = failed[0]
    return {k: rec[k][i:i + 1] for k in ("state", "actions", "image", "lengths") if k in rec}


def select(demos: dict, idx) -> dict:
    """The demos at indices idx (frames cut to their longest length)."""
    idx = np.asarray(idx)
    t = int(np.max(demos["lengths"][idx]))
    return {k: np.asarray(demos[k])[idx][:, :t] for k in FRAME_KEYS if k in demos} | {
        "lengths": np.asarray(demos["lengths"])[idx].astype(np.int32)}


def support_arrays(demos: dict, k_max: int, t_sup: int, stats: dict, tokens: np.ndarray) -> dict:
    """Model input of one support set: demos (K, T, ...) padded to (k_max, t_sup) and normalised with
    the checkpoint's statistics; frames past a demo's length and padded demos are 0."""
    k = demos["lengths"].shape[0]
    out = {"lengths": np.zeros(k_max, np.int32), "text_tokens": tokens}
    out["lengths"][:k] = np.minimum(demos["lengths"], t_sup)
    valid = np.arange(t_sup)[None] < out["lengths"][:k, None]  # (K, t_sup)
    for key in FRAME_KEYS:
        if key not in demos:
            continue
        x = np.asarray(demos[key])[:, :t_sup]
        if key != "image":
            prefix = "state" if key == "state" else "action"
            x = (x - stats[f"{prefix}_mean"]) / stats[f"{prefix}_std"]
        full = np.zeros((k_max, t_sup) + x.shape[2:], np.uint8 if key == "image" else np.float32)
        full[:k, : x.shape[1]] = x
        full[:k] *= valid.reshape(valid.shape + (1,) * (full.ndim - 2)).astype(full.dtype)
        out[key] = full
    return out


def add_noise(support: dict, std: float, rng: np.random.Generator) -> dict:
    """Gaussian noise of `std` on the valid frames of a normalised support set's state and actions."""
    out = dict(support)
    valid = np.arange(support["state"].shape[1])[None] < support["lengths"][:, None]
    for key in ("state", "actions"):
        noise = rng.standard_normal(support[key].shape).astype(np.float32) * std
        out[key] = support[key] + noise * valid[..., None]
    return out
