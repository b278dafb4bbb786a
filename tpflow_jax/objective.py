"""compute_loss: the full episodic objective of Eq. 23 on one batch (Algorithm 1, lines 3-9)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from configs.schema import Config
from tpflow_jax import losses
from tpflow_jax.flow import interpolate, target_velocity
from tpflow_jax.model import api
from tpflow_jax.model.prior import sample_prior
from tpflow_jax.model.tpflow import TEXT_KEYS
from tpflow_jax.mixed_precision import in_compute_dtype


def _repeat(tree, q: int):
    """Repeat every leaf's leading axis q times: (B, ...) -> (B*q, ...), task-major."""
    return jax.tree.map(lambda x: jnp.repeat(x, q, axis=0), tree)


def _flatten_queries(query: dict) -> dict:
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), query)


def encode_queries(cfg: Config, params, query: dict) -> jax.Array:
    """h_t (B*Q, d) of the query chunks (B, Q, ...), task-major. The instruction is one per task (the
    sampler broadcasts it over the Q chunks), so it is encoded once per task from the first chunk's
    copy and repeated, not Q times."""
    obs = {k: v for k, v in query.items() if k != "actions"}
    q = query["actions"].shape[1]
    text = {k: obs.pop(k)[:, 0] for k in TEXT_KEYS if k in obs}
    flat = _flatten_queries(obs)
    if text and cfg.model.obs.text_mode != "none":
        flat["text_features"] = jnp.repeat(api.encode_text(cfg, params, text), q, axis=0)
    return api.encode_obs(cfg, params, flat)


def compute_loss(cfg: Config, params, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict]:
    """Episodic loss. batch from `Config.fake_batch` / the episodic sampler (normalised).

    Returns (total loss, metrics) with every term and probes (mean gate, mean prior sigma). The model runs
    in train.compute_dtype (its params and inputs cast, the flow times kept float32); the losses in float32.
    """
    m, w = cfg.model, cfg.loss
    query = batch["query"]
    b, q = query["actions"].shape[:2]
    n = b * q
    k_eps, k_s, k_delta = jax.random.split(rng, 3)

    model = in_compute_dtype(cfg.train.compute_dtype, params)  # the model's calls; losses stay float32
    contrast = m.context == "prototypes" and w.proto > 0
    if contrast:  # the second view's prototypes in the same encoder pass as the first's
        cache, prototypes_b = model(functools.partial(api.encode_support_pair, cfg), batch["support_a"], batch["support_b"])
    else:
        cache = model(functools.partial(api.encode_support, cfg), batch["support_a"] if m.uses_support else None)
    if not m.uses_support:
        cache = api.broadcast_cache(cache, b)
    h = model(functools.partial(encode_queries, cfg), query)

    x1 = query["actions"].reshape(n, m.action_flat_dim)
    mu_q, sigma_q = _repeat((cache["prior_mu"], cache["prior_sigma"]), q)
    if w.prior_grad == "fit":
        mu_q, sigma_q = jax.lax.stop_gradient(mu_q), jax.lax.stop_gradient(sigma_q)
    x0 = sample_prior(mu_q, sigma_q, jax.random.normal(k_eps, (n, m.action_flat_dim)))
    s = jax.random.uniform(k_s, (n,))
    xs, u = interpolate(x0, x1, s), target_velocity(x0, x1)
    # the velocity takes each task's rows (B, R, ...) against that task's one context (B, 1, ...): the
    # attention contracts all R queries with the task's keys, which are never copied per row
    per_task = lambda x: x.reshape((b, -1) + x.shape[1:])  # noqa: E731 - (N, ...) task-major -> (B, Q, ...)
    context = jax.tree.map(lambda x: x[:, None], cache["context"])
    rows, h_rows, times = per_task(xs), per_task(h), per_task(s)
    if w.smooth > 0:  # v(x_s, s) and v(x_s, s + delta) in one velocity pass over 2Q rows per task
        delta = jax.random.uniform(k_delta, (n,), minval=-w.smooth_delta, maxval=w.smooth_delta)
        rows, h_rows = (jnp.concatenate([a, a], axis=1) for a in (rows, h_rows))
        times = jnp.concatenate([times, per_task(jnp.clip(s + delta, 0.0, 1.0))], axis=1)
    v_rows, aux = model(lambda p, x, hh, ctx: api.velocity(cfg, p, x, times, hh, ctx), rows, h_rows, context)
    v, aux = v_rows[:, :q].reshape(n, -1), {"gates": aux["gates"][:, :, :q]}

    terms = {"fm": losses.flow_matching_loss(v, u)}
    if w.smooth > 0:
        terms["smooth"] = losses.velocity_smoothness(v_rows[:, q:].reshape(n, -1), v)
    if m.prior == "adaptive":
        terms["prior"] = losses.prior_kl(cache["prior_mu"], cache["prior_sigma"])
        if w.prior_grad == "fit":
            terms["prior_fit"] = losses.prior_nll(x1.reshape(b, q, -1), cache["prior_mu"], cache["prior_sigma"])
    if "prototypes" in cache:
        pooled_a = jnp.mean(cache["prototypes"], axis=-2)
        if contrast:
            terms["proto"] = losses.prototype_infonce(pooled_a, jnp.mean(prototypes_b, axis=-2), w.temperature)
        if w.loc > 0:
            terms["loc"] = losses.local_consistency(pooled_a, query["actions"].reshape(b, q, -1))
    weights = {"fm": 1.0, "smooth": w.smooth, "prior": w.prior, "prior_fit": w.prior_fit, "proto": w.proto, "loc": w.loc}
    total = sum(weights[k] * v for k, v in terms.items())
    metrics = {f"loss_{k}": v for k, v in terms.items()}
    metrics["loss"] = total
    metrics["prior_sigma_mean"] = jnp.mean(cache["prior_sigma"])
    if aux["gates"].shape[0]:
        metrics["gate_mean"] = jnp.mean(aux["gates"])
    return total, metrics
