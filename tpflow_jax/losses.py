"""The TP-Flow objective terms (Eqs. 19, 20, 21, 22 and the local consistency term of Eq. 23).

All terms are means over the batch, so the paper's weights apply at any batch size.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def flow_matching_loss(v_pred: jax.Array, u: jax.Array) -> jax.Array:
    """L_FM: mean over chunks and elements of (v - u)^2. v_pred, u: (N, D).

    (The paper writes ||.||_2^2; we average over the D elements instead of summing so the
    auxiliary weights keep the same meaning for any chunk size.)
    """
    return jnp.mean(jnp.square(v_pred - u))


def cosine_similarity_matrix(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """(B, d), (B, d) -> (B, B) cosine similarities."""
    a = a / jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), eps)
    b = b / jnp.maximum(jnp.linalg.norm(b, axis=-1, keepdims=True), eps)
    return a @ b.T


def prototype_infonce(pooled_a: jax.Array, pooled_b: jax.Array, temperature: float) -> jax.Array:
    """L_proto (Eq. 20): -log softmax_j(sim(p_i^a, p_j^b) / gamma)[i], mean over tasks i. (B, d) each."""
    logits = cosine_similarity_matrix(pooled_a, pooled_b) / temperature
    return -jnp.mean(jnp.diagonal(jax.nn.log_softmax(logits, axis=-1)))


def prior_kl(mu: jax.Array, sigma: jax.Array) -> jax.Array:
    """L_prior (Eq. 21): KL(N(mu, diag sigma^2) || N(0, I)), summed over D, mean over tasks. (B, D) each."""
    kl = 0.5 * (jnp.square(sigma) + jnp.square(mu) - 1.0) - jnp.log(sigma)
    return jnp.mean(jnp.sum(kl, axis=-1))


def prior_nll(x1: jax.Array, mu: jax.Array, sigma: jax.Array) -> jax.Array:
    """Gaussian NLL of query chunks x1 (B, Q, D) under the task prior N(mu, sigma^2) (B, D), mean
    over elements (constant dropped): fits mu/sigma to the task's chunk distribution."""
    z = (x1 - mu[:, None]) / sigma[:, None]
    return jnp.mean(0.5 * jnp.square(z) + jnp.log(sigma)[:, None])


def velocity_smoothness(v_shifted: jax.Array, v: jax.Array) -> jax.Array:
    """L_smooth (Eq. 22): mean (v(x_s, s + Delta) - v(x_s, s))^2. (N, D) each."""
    return jnp.mean(jnp.square(v_shifted - v))


def _offdiag_mean(d: jax.Array) -> jax.Array:
    n = d.shape[0]
    return jnp.sum(d * (1.0 - jnp.eye(n))) / max(n * (n - 1), 1)


def action_distribution_distance(query_actions: jax.Array) -> jax.Array:
    """d_A (B, B) between tasks from their query chunks (B, Q, D).

    Each task's empirical chunk distribution is summarised by its per-element mean m_i and
    standard deviation s_i over its Q chunks; d_A(i, j) = mean((m_i - m_j)^2) + mean((s_i - s_j)^2)
    (the squared 2-Wasserstein distance between the diagonal-Gaussian fits, per element).
    """
    m, s = jnp.mean(query_actions, axis=1), jnp.std(query_actions, axis=1)
    dm = jnp.mean(jnp.square(m[:, None] - m[None]), axis=-1)
    ds = jnp.mean(jnp.square(s[:, None] - s[None]), axis=-1)
    return dm + ds


def local_consistency(pooled: jax.Array, query_actions: jax.Array, eps: float = 1e-6) -> jax.Array:
    """L_loc: prototype distances follow action-distribution distances, locally.

    pooled (B, d): Pool(P_i) per task; query_actions (B, Q, D).
      d_P(i, j) = 1 - cos(p_i, p_j);  d_A(i, j) from `action_distribution_distance` (no gradient).
      Both are scale-normalised by their off-diagonal batch means: d~ = d / mean_{i != j} d.
      w_ij = exp(-d~_A(i, j)) weights near pairs (the local neighbourhood) more.
      L_loc = sum_{i != j} w_ij (d~_P - d~_A)^2 / sum_{i != j} w_ij.
    A batch of one task has no pairs: the loss is 0.
    """
    n = pooled.shape[0]
    if n < 2:
        return jnp.zeros(())
    d_p = 1.0 - cosine_similarity_matrix(pooled, pooled)
    d_a = jax.lax.stop_gradient(action_distribution_distance(query_actions))
    d_p = d_p / (_offdiag_mean(d_p) + eps)
    d_a = d_a / (_offdiag_mean(d_a) + eps)
    w = jnp.exp(-d_a) * (1.0 - jnp.eye(n))
    return jnp.sum(w * jnp.square(d_p - d_a)) / jnp.sum(w)
