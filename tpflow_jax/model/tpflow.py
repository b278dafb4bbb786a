"""TP-Flow and its baselines as one Flax module with pure entry points.

    encode_obs(obs)          -> h_t (..., d)                      (Eq. 3)
    encode_support(support)  -> cache: prior (mu, sigma), context  (Eqs. 4-17), once per support set
    encode_support_pair(a, b) -> (cache of a, prototypes of b)     training's two contrastive views, one pass
    fold_support(cache)      -> cache + context["folded"]           inference: cheaper ODE steps, same velocity
    velocity(x, s, h, ctx)   -> v (..., D), {"gates": ...}          (Eqs. 18-23)
    time_features(s)         -> MLP_s(PE(s)); velocity_from_time_features takes it for s (fixed step grids)

Call them with `model.apply(params, ..., method=TPFlowModel.encode_support)` or through the
wrappers in `tpflow_jax.model.api`. Support dicts hold per-frame `state` (..., K, T, d_q),
`actions` (..., K, T, d_a), optional `image` (..., K, T, S, S, 3), `lengths` (..., K) (0 = padded
demo) and the task instruction `text_tokens` (..., Lt) / `text_embedding` (..., d_text).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from configs.schema import ModelConfig
from tpflow_jax.model.encoders import ObservationEncoder
from tpflow_jax.model.layers import masked_mean
from tpflow_jax.model.prior import PrototypePrior
from tpflow_jax.model.prototype import PrototypeEncoder
from tpflow_jax.model.support import SupportTokenizer, subsample_support, token_mask
from tpflow_jax.model.velocity import VelocityNet

TEXT_KEYS = ("text_tokens", "text_embedding")


def velocity_mode(cfg: ModelConfig) -> str:
    """Block type of the velocity net implied by the config's context/modulation switches."""
    return "plain" if cfg.context == "none" else cfg.modulation


class TPFlowModel(nn.Module):
    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        self.obs_encoder = ObservationEncoder(c.obs, c.hidden_dim, c.num_heads)
        if c.uses_support:
            self.support_tokenizer = SupportTokenizer(c.hidden_dim, c.max_shots, c.tokens_per_demo)
        if c.context == "prototypes":
            self.prototype_encoder = PrototypeEncoder(c.hidden_dim, c.num_heads, c.num_prototypes,
                                                      c.prototype_layers, c.reverse_attention)
        if c.prior == "adaptive":
            self.prior = PrototypePrior(c.action_flat_dim, c.hidden_dim, c.sigma_min, c.sigma_max)
        self.velocity_net = VelocityNet(c.hidden_dim, c.num_heads, c.mlp_ratio, c.velocity_blocks,
                                        c.action_flat_dim, velocity_mode(c))

    # ---- observation ----
    def encode_obs(self, obs: dict) -> jax.Array:
        """obs: state (..., d_q), image (..., S, S, 3), text (..., Lt) or text_features (..., d) -> h_t (..., d)."""
        return self.obs_encoder(obs)

    def encode_text(self, obs: dict) -> jax.Array | None:
        """The instruction's features l (..., d) from text_tokens / text_embedding (None without text)."""
        return self.obs_encoder.encode_text(obs)

    # ---- support ----
    def support_tokens(self, support: dict) -> tuple[jax.Array, jax.Array]:
        """Z (..., L = K*T', d) and its mask (..., L)."""
        c = self.cfg
        frames = subsample_support(support, c.tokens_per_demo)
        text = self.obs_encoder.encode_text({k: v for k, v in support.items() if k in TEXT_KEYS})
        if text is not None:
            text = text[..., None, None, :]
        h = self.obs_encoder.fuse(frames, text)  # h^S_{k,j} (..., K, T', d)
        z = self.support_tokenizer(h, frames["actions"])
        return z, token_mask(support["lengths"], c.tokens_per_demo)

    def prototypes(self, support: dict) -> jax.Array:
        """P (..., M, d)."""
        z, mask = self.support_tokens(support)
        return self.prototype_encoder(z, mask)

    def encode_support(self, support: dict | None) -> dict:
        """Everything that depends only on the support set, computed once and reused for every query.

        Returns {"prior_mu" (..., D), "prior_sigma" (..., D), "context": {...}} and, for TP-Flow
        variants, "prototypes" (..., M, d). The context holds the velocity blocks' key/value
        projections of P (or of Z for In-Context Flow), never recomputed per ODE step.
        """
        lead = () if support is None else support["lengths"].shape[:-1]
        if self.cfg.context == "none":
            return self._support_cache(None, None, None, lead)
        z, mask = self.support_tokens(support)
        p = self.prototype_encoder(z, mask) if self.cfg.context == "prototypes" else None
        return self._support_cache(z, mask, p, lead)

    def encode_support_pair(self, support_a: dict, support_b: dict) -> tuple[dict, jax.Array]:
        """(encode_support(support_a), prototypes(support_b) (B, M, d)) for two task batches of one shape
        (B, K, T, ...), in one batched pass of the encoders over 2B support sets: the training step's
        contrastive views share one copy of the image, tokenizer and prototype programs."""
        both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), support_a, support_b)
        z, mask = self.support_tokens(both)
        p = self.prototype_encoder(z, mask)
        n = support_a["lengths"].shape[0]
        return self._support_cache(z[:n], mask[:n], p[:n], (n,)), p[n:]

    def _support_cache(self, z, mask, p, lead: tuple) -> dict:
        """The cache of encode_support from the support tokens Z (..., L, d), their mask (..., L) and,
        for TP-Flow variants, P (..., M, d); all None without a support set."""
        c = self.cfg
        out, context = {}, {}
        if c.context == "prototypes":
            out["prototypes"] = p
            if c.modulation == "concat":
                context["vector"] = p.reshape(lead + (-1,))
            else:
                context["kv"] = self.velocity_net.project_context(p)
                context["mask"] = jnp.ones(lead + (c.num_prototypes,), bool)
        elif c.context == "pooled_support":
            context["vector"] = masked_mean(z, mask, axis=-2)
        elif c.context != "none":  # support_tokens: In-Context Flow attends to all L tokens at every step
            context["kv"] = self.velocity_net.project_context(z)
            context["mask"] = mask
        if c.prior == "adaptive":
            out["prior_mu"], out["prior_sigma"] = self.prior(out["prototypes"])
        else:
            out["prior_mu"] = jnp.zeros(lead + (c.action_flat_dim,))
            out["prior_sigma"] = jnp.full(lead + (c.action_flat_dim,), c.prior_scale)
        out["context"] = context
        return out

    def fold_support(self, cache: dict) -> dict:
        """encode_support's cache plus context["folded"] (VelocityNet.fold_context) for TP-Flow's gated
        blocks over the M prototypes: each ODE step then multiplies by two (d, h*M) matrices instead of
        W_q, W_o and MLP_gate's fc1 (d, d), with the same velocity. In-Context Flow (N = L tokens) and the
        other variants get their cache back unchanged. context["kv"] stays: it is what the export writes."""
        c = self.cfg
        if c.context != "prototypes" or c.modulation != "gated_adaln":
            return cache
        context = cache["context"]
        return cache | {"context": context | {"folded": self.velocity_net.fold_context(context["kv"])}}

    # ---- velocity ----
    def velocity(self, x: jax.Array, s: jax.Array, h: jax.Array, context: dict):
        """x (B, D), s (B,), h (B, d), context with leading B -> (v (B, D), {"gates": (L_v, B, d)}).
        Rows may carry more leading axes, e.g. (B, R, ...) with a context of leading (B, 1) (training: the
        R rows of a task against its one context)."""
        return self.velocity_net(x, s, h, context)

    def time_features(self, s: jax.Array) -> jax.Array:
        """MLP_s(PE(s)) (..., d) of flow times s (...,): what `velocity_from_time_features` takes for s."""
        return self.velocity_net.time_features(s)

    def velocity_from_time_features(self, x: jax.Array, time_features: jax.Array, h: jax.Array, context: dict):
        """velocity with s given as time_features (B, d) or (d,)."""
        return self.velocity_net.from_time_features(x, time_features, h, context)

    def __call__(self, obs: dict, support: dict | None, x: jax.Array, s: jax.Array):
        """Initialisation path: obs/x/s with leading (B,), support with leading (B,)."""
        cache = self.encode_support(support)
        return self.velocity(x, s, self.encode_obs(obs), cache["context"])
