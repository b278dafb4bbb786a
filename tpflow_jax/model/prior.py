"""Prototype-guided flow prior (Section 3.5, Eqs. 14-17)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn


def bound_sigma(raw: jax.Array, sigma_min: float, sigma_max: float) -> jax.Array:
    """sigma = sigma_min + (sigma_max - sigma_min) * sigmoid(raw)  (Eq. 16), always inside the bounds."""
    return sigma_min + (sigma_max - sigma_min) * jax.nn.sigmoid(raw)


def sample_prior(mu: jax.Array, sigma: jax.Array, eps: jax.Array) -> jax.Array:
    """x_0 = mu + sigma * eps (Eq. 17)."""
    return mu + sigma * eps


class PrototypePrior(nn.Module):
    """f_prior(Pool(P)): prototypes (..., M, d) -> (mu (..., D), sigma (..., D)).

    Pool is the mean over the M tokens. The last layer starts at zero weights with a sigma bias
    that puts sigma at 0.95 * sigma_max, so training starts near the N(0, I) prior.
    """

    flat_dim: int
    hidden: int
    sigma_min: float
    sigma_max: float

    @nn.compact
    def __call__(self, prototypes: jax.Array) -> tuple[jax.Array, jax.Array]:
        pooled = jnp.mean(prototypes, axis=-2)
        x = nn.silu(nn.Dense(self.hidden, name="fc1")(pooled))
        raw_bias = jnp.log(0.9 / 0.1)
        bias = jnp.concatenate([jnp.zeros(self.flat_dim), jnp.full(self.flat_dim, raw_bias)])
        out = nn.Dense(2 * self.flat_dim, kernel_init=nn.initializers.zeros,
                       bias_init=lambda *_: bias, name="fc2")(x)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, bound_sigma(raw, self.sigma_min, self.sigma_max)
