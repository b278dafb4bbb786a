"""Shared observation encoder f_obs(o_t, q_t, l) -> h_t in R^d (Section 3.3, Eq. 3)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import flax.linen as nn

from configs.schema import ObsConfig
from tpflow_jax.model.layers import MultiHeadAttention, Mlp, masked_mean
from tpflow_jax.model_constants import IMAGENET_MEAN, IMAGENET_STD
from tpflow_jax.text import VOCAB_SIZE


class BasicBlock(nn.Module):
    """ResNet basic block with GroupNorm (no batch statistics: stays pure-functional)."""

    channels: int
    stride: int
    groups: int

    @nn.compact
    def __call__(self, x):
        residual = x
        y = nn.Conv(self.channels, (3, 3), self.stride, padding=1, use_bias=False)(x)
        y = nn.relu(nn.GroupNorm(self.groups)(y))
        y = nn.Conv(self.channels, (3, 3), 1, padding=1, use_bias=False)(y)
        y = nn.GroupNorm(self.groups, scale_init=nn.initializers.zeros)(y)
        if residual.shape != y.shape:
            residual = nn.Conv(self.channels, (1, 1), self.stride, use_bias=False, name="downsample")(x)
            residual = nn.GroupNorm(self.groups)(residual)
        return nn.relu(residual + y)


def max_pool_3x3_stride2(x: jax.Array) -> jax.Array:
    """nn.max_pool(x, (3, 3), (2, 2), padding=1) of x (N, H, W, C) -> (N, ceil(H/2), ceil(W/2), C), as the
    elementwise max of its nine strided taps: the gradient is then elementwise selects, not reduce_window's
    scatter-add (12.7 ms of the 96 px batch-256 bf16 training step on an H100, bench/RESULTS.md)."""
    h, w = x.shape[-3:-1]
    ho, wo = (h + 1) // 2, (w + 1) // 2
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    taps = [xp[:, i:i + 2 * ho - 1:2, j:j + 2 * wo - 1:2] for i in range(3) for j in range(3)]
    return functools.reduce(jnp.maximum, taps)


class ResNet18(nn.Module):
    """ResNet-18 topology (2-2-2-2 basic blocks, stride 32), width-configurable. (..., S, S, 3) uint8 -> (..., d).

    chunk > 0: more than `chunk` images go through the network `chunk` at a time, in a loop whose passes
    are recomputed in the backward pass (`nn.remat`), so the activations of one pass are live at a time.
    The parameters and outputs are the same (to float rounding in the summed gradients)."""

    width: int
    groups: int
    out_dim: int
    chunk: int = 0

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        lead = image.shape[:-3]
        x = image.reshape((-1,) + image.shape[-3:])
        n = x.shape[0]
        if not self.chunk or n <= self.chunk:
            return self.features(x).reshape(lead + (self.out_dim,))
        x = jnp.pad(x, ((0, -n % self.chunk),) + ((0, 0),) * 3).reshape((-1, self.chunk) + x.shape[1:])
        one_pass = nn.remat(lambda mdl, carry, xs: (carry, mdl.features(xs)))
        _, out = nn.scan(one_pass, variable_broadcast="params", split_rngs={"params": False})(self, None, x)
        return out.reshape((-1, self.out_dim))[:n].reshape(lead + (self.out_dim,))

    def features(self, image: jax.Array) -> jax.Array:
        """(N, S, S, 3) uint8 -> (N, d)."""
        # the arithmetic follows the weights (bf16 weights: bf16 convolutions); float32 while initialising
        stem = self.variables.get("params", {}).get("stem")
        dtype = stem["kernel"].dtype if stem is not None else jnp.float32
        x = ((image.astype(jnp.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).astype(dtype)
        x = nn.Conv(self.width, (7, 7), 2, padding=3, use_bias=False, name="stem")(x)
        x = nn.relu(nn.GroupNorm(self.groups)(x))
        x = max_pool_3x3_stride2(x)
        for stage, mult in enumerate((1, 2, 4, 8)):
            for block in range(2):
                stride = 2 if (stage > 0 and block == 0) else 1
                x = BasicBlock(self.width * mult, stride, self.groups, name=f"stage{stage}_block{block}")(x)
        return nn.Dense(self.out_dim, name="proj")(jnp.mean(x, axis=(1, 2)))


class TextTransformer(nn.Module):
    """Small pre-LN transformer over byte tokens, masked mean pool. (..., Lt) int32 -> (..., d)."""

    dim: int
    num_heads: int
    layers: int
    max_len: int

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        mask = tokens > 0
        pos = self.param("pos", nn.initializers.normal(0.02), (self.max_len, self.dim))
        # the lookup in the table's dtype, then the other weights' (mixed precision keeps the table float32)
        x = nn.Embed(VOCAB_SIZE, self.dim, name="embed")(tokens).astype(pos.dtype) + pos
        for i in range(self.layers):
            y = nn.LayerNorm(name=f"ln_attn{i}")(x)
            x = x + MultiHeadAttention(self.dim, self.num_heads, name=f"attn{i}")(y, y, mask)
            x = x + Mlp(4 * self.dim, self.dim, name=f"mlp{i}")(nn.LayerNorm(name=f"ln_mlp{i}")(x))
        return nn.Dense(self.dim, name="proj")(masked_mean(nn.LayerNorm(name="ln_out")(x), mask, axis=-2))


class StateBranch(nn.Module):
    """Robot-state MLP s_t; with text features, its hidden layer is FiLM-modulated by the
    instruction (h * (1 + W_g l) + W_b l), so the instruction can select state entries
    (which object, which target) multiplicatively. (..., d_q), (..., d) | None -> (..., d)."""

    dim: int

    @nn.compact
    def __call__(self, state: jax.Array, text: jax.Array | None) -> jax.Array:
        x = nn.Dense(self.dim, name="fc1")(state)
        if text is not None:
            film = nn.Dense(2 * self.dim, kernel_init=nn.initializers.zeros, name="text_film")(text)
            gamma, beta = jnp.split(jnp.broadcast_to(film, x.shape[:-1] + film.shape[-1:]), 2, axis=-1)
            x = x * (1.0 + gamma) + beta
        return nn.Dense(self.dim, name="fc2")(nn.gelu(x))


class ObservationEncoder(nn.Module):
    """f_obs: RGB branch v_t, state branch s_t, text branch l, fused by a learnable query.

    Text is encoded once per instruction (`encode_text`) and fused per frame (`fuse`), so a
    support set of K*T' frames pays for one text encoding.
    """

    cfg: ObsConfig
    dim: int
    num_heads: int

    def setup(self):
        c = self.cfg
        if c.use_image:
            self.rgb = ResNet18(c.resnet_width, c.resnet_groups, self.dim, c.image_chunk)
        self.state_branch = StateBranch(self.dim)
        if c.text_mode == "bytes":
            self.text = TextTransformer(self.dim, self.num_heads, c.text_layers, c.text_max_len)
        elif c.text_mode == "embedding":
            self.text = nn.Dense(self.dim)
        n_tokens = 1 + int(c.use_image) + int(c.text_mode != "none")
        self.type_embed = self.param("type_embed", nn.initializers.normal(0.02), (n_tokens, self.dim))
        self.query = self.param("fusion_query", nn.initializers.normal(0.02), (1, self.dim))
        self.fusion_attn = MultiHeadAttention(self.dim, self.num_heads)
        self.fusion_ln = nn.LayerNorm()
        self.fusion_mlp = Mlp(4 * self.dim, self.dim)
        self.out_ln = nn.LayerNorm()

    def encode_text(self, obs: dict) -> jax.Array | None:
        """l: (..., d) from `text_tokens` (..., Lt) or `text_embedding` (..., d_text); None if text is off."""
        mode = self.cfg.text_mode
        if mode == "none":
            return None
        return self.text(obs["text_tokens"] if mode == "bytes" else obs["text_embedding"])

    def fuse(self, obs: dict, text: jax.Array | None) -> jax.Array:
        """h_t (..., d) from state (..., d_q), image (..., S, S, 3) and text features broadcast to (..., d)."""
        tokens = [self.state_branch(obs["state"], text)]
        if self.cfg.use_image:
            tokens.append(self.rgb(obs["image"]))
        if text is not None:
            tokens.append(jnp.broadcast_to(text, tokens[0].shape))
        tokens = jnp.stack(tokens, axis=-2) + self.type_embed
        q = jnp.broadcast_to(self.query, tokens.shape[:-2] + self.query.shape)
        h = q + self.fusion_attn(q, tokens)
        h = h + self.fusion_mlp(self.fusion_ln(h))
        return self.out_ln(h[..., 0, :])

    def __call__(self, obs: dict) -> jax.Array:
        """h_t (..., d); obs["text_features"] (..., d), the instruction already encoded (`encode_text`
        once per episode), skips the text encoder."""
        return self.fuse(obs, obs["text_features"] if "text_features" in obs else self.encode_text(obs))
