"""Model-internal probes of an evaluation: task representations (prototype stability), gate activation
(against support noise) and where chunk roughness comes from (the prior's noise, its mean, or the field):
jitted functions over a batch of E support sets, and `run_probes`."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax import metrics
from tpflow_jax.eval import suites
from tpflow_jax.eval import support as sup
from tpflow_jax.model import api
from tpflow_jax.model.layers import masked_mean
from tpflow_jax.model.tpflow import TPFlowModel
from tpflow_jax.sampling import generate

GATE_TIMES = (0.0, 0.5)  # flow times at which the gates are read
PROBE_BATCH = 8  # support sets per call of the represent probe


def has_gates(cfg: Config) -> bool:
    return cfg.model.context == "prototypes" and cfg.model.modulation == "gated_adaln"


def make_represent(cfg: Config):
    """jit(params, support (E, K_max, T, ...)) -> (E, 1, d): the masked mean support token (the task
    representation of In-Context Flow; TP-Flow variants and Pooled-Demo CFM read theirs from the
    support cache). None for configs without support."""
    if not cfg.model.uses_support:
        return None

    def represent(params, support):
        z, mask = api.make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.support_tokens)
        return masked_mean(z, mask, axis=-2)[..., None, :]

    return jax.jit(represent)


def make_gate_probe(cfg: Config):
    """jit(params, caches (E, ...), obs (E, F, ...) normalised) -> (E,) mean gate alpha over blocks,
    channels, the F observations and GATE_TIMES, at x = the prior mean mu. None without gates."""
    if not has_gates(cfg):
        return None

    def one(params, cache, obs):
        h = api.encode_obs(cfg, params, obs)
        f = h.shape[0]
        c = api.broadcast_cache(cache, f)
        gates = [api.velocity(cfg, params, c["prior_mu"], jnp.full((f,), s), h, c["context"])[1]["gates"].mean()
                 for s in GATE_TIMES]
        return jnp.mean(jnp.stack(gates))

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def make_roughness_probe(cfg: Config, stats: dict, ode_steps: int | None = None):
    """jit(params, caches (E, ...), obs (E, F, ...) normalised, eps (E, F, D)) -> {"chunk", "chunk_eps0"
    (E, F, H, d_a): the chunks from x_0 = mu + sigma * eps and from x_0 = mu; "prior_mean" (E, H, d_a): mu;
    "sigma" (E,): the mean prior sigma}. Actions scaled by the action std, so second differences (smoothness)
    are in the environment's units (the mean offset cancels in them). ode_steps: the rollout's (default the
    config's)."""
    m = cfg.model
    a_std = jnp.asarray(stats["action_std"])

    def one(params, cache, obs, eps):
        h = api.encode_obs(cfg, params, obs)
        noisy, _ = generate(cfg, params, cache, h, eps, steps=ode_steps)
        zero, _ = generate(cfg, params, cache, h, jnp.zeros_like(eps), steps=ode_steps)
        mu = cache["prior_mu"].reshape(m.horizon, m.action_dim)
        return {"chunk": noisy * a_std, "chunk_eps0": zero * a_std, "prior_mean": mu * a_std,
                "sigma": jnp.mean(cache["prior_sigma"])}

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def run_probes(cfg, params, encoder, pools, names, seeds, kq, ode_steps: int | None = None) -> dict:
    """Prototype stability (cosines of disjoint support subsets), gate activation vs support noise, and
    the smoothness of chunks with and without the prior's noise (per target task and seed, K = kq, sampled
    with the rollout's ode_steps)."""
    represent, gate = make_represent(cfg), make_gate_probe(cfg)
    out = {"stability": [], "gates": [], "roughness": []}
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
    clean = []  # (task, seed, clean support set at K = kq, probe observations)
    for name in targets:
        demos = pools[name]
        for seed in range(seeds):
            idx = sup.permutation(seed, name, len(demos["lengths"]))[:kq]
            clean.append((name, seed, encoder.arrays(sup.select(demos, idx), name),
                          _probe_obs(cfg, encoder, sup.select(demos, idx[:1]), name)))
    if gate is not None:
        sets, frames, meta = [], [], []
        for name, seed, support, obs in clean:
            rng = np.random.default_rng([seed, 23])
            for std in sup.GAUSSIAN_NOISE:
                sets.append(sup.add_noise(support, std, rng) if std else support)
                frames.append(obs)
                meta.append({"task": name, "seed": seed, "noise": std})
        values = np.asarray(gate(params, encoder.encode(sets), _stack(frames)))
        out["gates"] = [m | {"gate": float(v)} for m, v in zip(meta, values)]
    out["roughness"] = _roughness(cfg, params, encoder, clean, ode_steps)
    return out


def _roughness(cfg, params, encoder, clean: list, ode_steps: int | None) -> list[dict]:
    """Per (task, seed): smoothness of the chunks with the prior's noise and without (eps = 0), averaged over
    the probe observations, of the prior mean itself, and the mean prior sigma."""
    if not clean:
        return []
    frames = _stack([obs for *_, obs in clean])
    f = frames["state"].shape[1]
    eps = np.stack([np.random.default_rng([seed, 29]).standard_normal((f, cfg.model.action_flat_dim))
                    for _, seed, *_ in clean]).astype(np.float32)
    caches = encoder.encode([support for _, _, support, _ in clean])
    r = jax.tree.map(np.asarray, make_roughness_probe(cfg, encoder.stats, ode_steps)(params, caches, frames, eps))
    chunk, zero = metrics.smoothness(r["chunk"]).mean(-1), metrics.smoothness(r["chunk_eps0"]).mean(-1)
    mean = metrics.smoothness(r["prior_mean"])
    return [{"task": name, "seed": seed, "chunk": float(chunk[i]), "chunk_eps0": float(zero[i]),
             "prior_mean": float(mean[i]), "sigma": float(r["sigma"][i])}
            for i, (name, seed, *_) in enumerate(clean)]


def _stack(frames: list[dict]) -> dict:
    return {k: jnp.asarray(np.stack([f[k] for f in frames])) for k in frames[0]}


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
    for i in range(0, len(sets), PROBE_BATCH):
        part = sets[i:i + PROBE_BATCH]
        n = len(part)
        part = part + [part[0]] * (PROBE_BATCH - n)
        out.append(np.asarray(fn({k: np.stack([s[k] for s in part]) for k in part[0]}))[:n])
    return np.concatenate(out) if out else np.zeros((0,))
