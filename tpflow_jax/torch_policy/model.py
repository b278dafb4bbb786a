"""TPFlowTorch: the inference path of tpflow_jax/model/tpflow.py and tpflow_jax/sampling.py in torch.

    model = TPFlowTorch(cfg)                  # cfg: configs.schema.Config; load weights with weights.py
    cache = model.encode_support(support)     # once per support set (None for model.context="none")
    actions = model.sample(cache, obs, noise) # (B, H, d_a), the same fixed-step ODE as the JAX sampler

Inputs are torch tensors in the layouts of the JAX model (support: one task, leading ()).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from configs.schema import Config
from tpflow_jax.solvers import SOLVERS, check_solver, time_grid
from tpflow_jax.torch_policy.encoders import ObservationEncoder
from tpflow_jax.torch_policy.layers import masked_mean
from tpflow_jax.torch_policy.prior import PrototypePrior
from tpflow_jax.torch_policy.prototype import PrototypeEncoder
from tpflow_jax.torch_policy.support import SupportTokenizer, subsample_support, token_mask
from tpflow_jax.torch_policy.velocity import VelocityNet

TEXT_KEYS = ("text_tokens", "text_embedding")


def velocity_mode(m) -> str:
    return "plain" if m.context == "none" else m.modulation


def context_dim(m) -> int | None:
    if m.modulation != "concat" or m.context == "none":
        return None
    return m.num_prototypes * m.hidden_dim if m.context == "prototypes" else m.hidden_dim


class TPFlowTorch(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.steps, self.solver = cfg.flow.ode_steps, cfg.flow.solver
        check_solver(self.steps, self.solver)
        self.obs_encoder = ObservationEncoder(m.obs, m.hidden_dim, m.num_heads)
        if m.uses_support:
            self.support_tokenizer = SupportTokenizer(m.hidden_dim, m.action_dim, m.max_shots, m.tokens_per_demo)
        if m.context == "prototypes":
            self.prototype_encoder = PrototypeEncoder(m.hidden_dim, m.num_heads, m.num_prototypes,
                                                      m.prototype_layers, m.reverse_attention)
        if m.prior == "adaptive":
            self.prior = PrototypePrior(m.hidden_dim, m.action_flat_dim, m.sigma_min, m.sigma_max)
        self.velocity_net = VelocityNet(m.hidden_dim, m.num_heads, m.mlp_ratio, m.velocity_blocks, m.action_flat_dim,
                                        velocity_mode(m), context_dim(m))

    def encode_obs(self, obs: dict):
        return self.obs_encoder(obs)

    def support_tokens(self, support: dict):
        m = self.cfg.model
        frames = subsample_support(support, m.tokens_per_demo)
        text = self.obs_encoder.encode_text({k: v for k, v in support.items() if k in TEXT_KEYS})
        if text is not None:
            text = text[..., None, None, :]
        h = self.obs_encoder.fuse(frames, text)
        return self.support_tokenizer(h, frames["actions"]), token_mask(support["lengths"], m.tokens_per_demo)

    def encode_support(self, support: dict | None) -> dict:
        """{"prior_mu" (D,), "prior_sigma" (D,), ["prototypes" (M, d)], "context": {"kv" | "vector", "mask"}}."""
        m = self.cfg.model
        out, context = {}, {}
        device = self.velocity_net.head.bias.device
        if m.context != "none":
            z, mask = self.support_tokens(support)
            if m.context == "prototypes":
                p = self.prototype_encoder(z, mask)
                out["prototypes"] = p
                if m.modulation == "concat":
                    context["vector"] = p.reshape(p.shape[:-2] + (-1,))
                else:
                    context["kv"] = self.velocity_net.project_context(p)
                    context["mask"] = torch.ones(p.shape[:-1], dtype=torch.bool, device=device)
            elif m.context == "pooled_support":
                context["vector"] = masked_mean(z, mask, dim=-2)
            else:
                context["kv"] = self.velocity_net.project_context(z)
                context["mask"] = mask
        if m.prior == "adaptive":
            out["prior_mu"], out["prior_sigma"] = self.prior(out["prototypes"])
        else:
            out["prior_mu"] = torch.zeros(m.action_flat_dim, device=device)
            out["prior_sigma"] = torch.full((m.action_flat_dim,), m.prior_scale, device=device)
        out["context"] = context
        return out

    def sample(self, cache: dict, obs: dict, noise):
        """obs with leading (B,), cache of one task, noise eps (B, H, d_a) -> actions (B, H, d_a)."""
        m = self.cfg.model
        h = self.encode_obs(obs)
        batch = h.shape[0]
        ctx = broadcast_context(cache["context"], batch)
        x = cache["prior_mu"] + cache["prior_sigma"] * noise.reshape(batch, m.action_flat_dim)
        step_fn, ds = SOLVERS[self.solver], check_solver(self.steps, self.solver)
        # MLP_s(PE(s)) of the solver's 2 N + 1 flow times, once per chunk (as the JAX sampler)
        grid = time_grid(self.steps)
        table = self.velocity_net.time_features(torch.as_tensor(grid, dtype=x.dtype, device=x.device))

        def v(x, s):
            return self.velocity_net.from_time_features(x, table[int(round(float(s) * (len(grid) - 1)))], h, ctx)

        for i in range(self.steps):
            # s = i * ds in float32, as the JAX sampler's int32 * float32 loop counter
            x = step_fn(v, x, np.float32(i) * np.float32(ds), ds)
        return x.reshape(batch, m.horizon, m.action_dim)


def broadcast_context(context: dict, batch: int) -> dict:
    """A one-task context (leading ()) expanded to (batch, ...) without copies."""
    out = {}
    if "kv" in context:
        out["kv"] = tuple((k.expand((batch,) + k.shape), v.expand((batch,) + v.shape)) for k, v in context["kv"])
    for key in ("mask", "vector"):
        if key in context:
            out[key] = context[key].expand((batch,) + context[key].shape)
    return out
