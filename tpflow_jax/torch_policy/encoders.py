"""Torch mirror of tpflow_jax/model/encoders.py: GroupNorm ResNet-18, byte-text transformer,
FiLM state branch and the query fusion of f_obs. Images arrive channels last (..., S, S, 3)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from configs.schema import ObsConfig
from tpflow_jax.model_constants import IMAGENET_MEAN, IMAGENET_STD
from tpflow_jax.text import VOCAB_SIZE
from tpflow_jax.torch_policy.layers import Dense, Embed, LayerNorm, Mlp, MultiHeadAttention, masked_mean, normalize


class Conv(nn.Module):
    """flax nn.Conv without bias on NCHW input. The kernel is held in torch layout (out, in, kh, kw);
    `flax_layout` tells the weight loader how to permute flax's (kh, kw, in, out) into it."""

    flax_layout = {"kernel": (3, 2, 0, 1)}

    def __init__(self, c_in: int, c_out: int, size: int, stride: int, padding: int):
        super().__init__()
        self.stride, self.padding = stride, padding
        self.kernel = nn.Parameter(torch.empty(c_out, c_in, size, size))

    def forward(self, x):
        return F.conv2d(x, self.kernel, stride=self.stride, padding=self.padding)


class GroupNorm(nn.Module):
    """flax nn.GroupNorm on NCHW input: statistics per (sample, group) over (C/G, H, W)."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.groups = groups
        self.scale = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x):
        b, c, h, w = x.shape
        g = self.groups
        centred, mul = normalize(x.reshape(b, g, c // g, h, w), (2, 3, 4))
        y = centred * (mul * self.scale.reshape(1, g, c // g, 1, 1)) + self.bias.reshape(1, g, c // g, 1, 1)
        return y.reshape(b, c, h, w)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, channels: int, stride: int, groups: int):
        super().__init__()
        self.Conv_0 = Conv(c_in, channels, 3, stride, 1)
        self.GroupNorm_0 = GroupNorm(channels, groups)
        self.Conv_1 = Conv(channels, channels, 3, 1, 1)
        self.GroupNorm_1 = GroupNorm(channels, groups)
        self.has_downsample = stride != 1 or c_in != channels
        if self.has_downsample:
            self.downsample = Conv(c_in, channels, 1, stride, 0)
            self.GroupNorm_2 = GroupNorm(channels, groups)

    def forward(self, x):
        y = F.relu(self.GroupNorm_0(self.Conv_0(x)))
        y = self.GroupNorm_1(self.Conv_1(y))
        residual = self.GroupNorm_2(self.downsample(x)) if self.has_downsample else x
        return F.relu(residual + y)


class ResNet18(nn.Module):
    """(..., S, S, 3) uint8 or float in [0, 255] -> (..., out_dim)."""

    def __init__(self, width: int, groups: int, out_dim: int):
        super().__init__()
        self.stem = Conv(3, width, 7, 2, 3)
        self.GroupNorm_0 = GroupNorm(width, groups)
        c_in = width
        for stage, mult in enumerate((1, 2, 4, 8)):
            for block in range(2):
                stride = 2 if (stage > 0 and block == 0) else 1
                setattr(self, f"stage{stage}_block{block}", BasicBlock(c_in, width * mult, stride, groups))
                c_in = width * mult
        self.proj = Dense(c_in, out_dim)
        self.register_buffer("mean", torch.from_numpy(IMAGENET_MEAN), persistent=False)
        self.register_buffer("std", torch.from_numpy(IMAGENET_STD), persistent=False)

    def forward(self, image):
        lead = image.shape[:-3]
        x = image.reshape((-1,) + tuple(image.shape[-3:])).to(torch.float32) / 255.0
        x = ((x - self.mean) / self.std).permute(0, 3, 1, 2)
        x = F.relu(self.GroupNorm_0(self.stem(x)))
        x = F.max_pool2d(x, 3, 2, padding=1)
        for stage in range(4):
            for block in range(2):
                x = getattr(self, f"stage{stage}_block{block}")(x)
        return self.proj(x.mean((2, 3))).reshape(lead + (-1,))


class TextTransformer(nn.Module):
    """Pre-LN transformer over byte tokens (..., Lt) int -> masked mean pool -> (..., d)."""

    def __init__(self, dim: int, heads: int, layers: int, max_len: int):
        super().__init__()
        self.layers = layers
        self.embed = Embed(VOCAB_SIZE, dim)
        self.pos = nn.Parameter(torch.empty(max_len, dim))
        for i in range(layers):
            setattr(self, f"ln_attn{i}", LayerNorm(dim))
            setattr(self, f"attn{i}", MultiHeadAttention(dim, heads))
            setattr(self, f"ln_mlp{i}", LayerNorm(dim))
            setattr(self, f"mlp{i}", Mlp(dim, 4 * dim, dim))
        self.ln_out = LayerNorm(dim)
        self.proj = Dense(dim, dim)

    def forward(self, tokens):
        mask = tokens > 0
        x = self.embed(tokens.long()) + self.pos
        for i in range(self.layers):
            y = getattr(self, f"ln_attn{i}")(x)
            x = x + getattr(self, f"attn{i}")(y, y, mask)
            x = x + getattr(self, f"mlp{i}")(getattr(self, f"ln_mlp{i}")(x))
        return self.proj(masked_mean(self.ln_out(x), mask, dim=-2))


class StateBranch(nn.Module):
    """State MLP whose hidden layer is FiLM-modulated by the text features: (..., d_q), (..., d) | None -> (..., d)."""

    def __init__(self, state_dim: int, dim: int, with_text: bool):
        super().__init__()
        self.fc1 = Dense(state_dim, dim)
        if with_text:
            self.text_film = Dense(dim, 2 * dim)
        self.fc2 = Dense(dim, dim)

    def forward(self, state, text):
        x = self.fc1(state)
        if text is not None:
            film = self.text_film(text)
            gamma, beta = film.expand(x.shape[:-1] + film.shape[-1:]).chunk(2, dim=-1)
            x = x * (1.0 + gamma) + beta
        return self.fc2(F.gelu(x, approximate="tanh"))


class ObservationEncoder(nn.Module):
    """f_obs: state, RGB and text tokens fused by one learnable query; `encode_text` once per instruction."""

    def __init__(self, cfg: ObsConfig, dim: int, heads: int):
        super().__init__()
        self.cfg = cfg
        if cfg.use_image:
            self.rgb = ResNet18(cfg.resnet_width, cfg.resnet_groups, dim)
        self.state_branch = StateBranch(cfg.state_dim, dim, cfg.text_mode != "none")
        if cfg.text_mode == "bytes":
            self.text = TextTransformer(dim, heads, cfg.text_layers, cfg.text_max_len)
        elif cfg.text_mode == "embedding":
            self.text = Dense(cfg.text_embed_dim, dim)
        n_tokens = 1 + int(cfg.use_image) + int(cfg.text_mode != "none")
        self.type_embed = nn.Parameter(torch.empty(n_tokens, dim))
        self.fusion_query = nn.Parameter(torch.empty(1, dim))
        self.fusion_attn = MultiHeadAttention(dim, heads)
        self.fusion_ln = LayerNorm(dim)
        self.fusion_mlp = Mlp(dim, 4 * dim, dim)
        self.out_ln = LayerNorm(dim)

    def encode_text(self, obs: dict):
        mode = self.cfg.text_mode
        if mode == "none":
            return None
        return self.text(obs["text_tokens"] if mode == "bytes" else obs["text_embedding"])

    def fuse(self, obs: dict, text):
        tokens = [self.state_branch(obs["state"], text)]
        if self.cfg.use_image:
            tokens.append(self.rgb(obs["image"]))
        if text is not None:
            tokens.append(text.expand(tokens[0].shape))
        tokens = torch.stack(tokens, dim=-2) + self.type_embed
        q = self.fusion_query.expand(tokens.shape[:-2] + self.fusion_query.shape)
        h = q + self.fusion_attn(q, tokens)
        h = h + self.fusion_mlp(self.fusion_ln(h))
        return self.out_ln(h[..., 0, :])

    def forward(self, obs: dict):
        """h_t (..., d); obs["text_features"] (..., d), the instruction already encoded, skips the text encoder."""
        return self.fuse(obs, obs["text_features"] if "text_features" in obs else self.encode_text(obs))
