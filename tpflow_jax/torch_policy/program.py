"""torch.export of the online path: observation encoder + velocity ODE with the support cache baked in.

    export_program(policy, "online.pt2")            # policy: TPFlowTorchPolicy with a support set
    program = load_program("online.pt2")            # torch.export.load(...).module()
    actions = program(inputs, noise)                # inputs: program_inputs(policy, batch)

The program maps raw inputs {"state" (B, d_q) in data units, ["image" (B, S, S, 3) uint8],
["text_tokens" (B, Lt) int32 | "text_embedding" (B, d_text)]} and noise (B, H, d_a) to actions
(B, H, d_a) in data units; the batch size B is dynamic. Tokenising the instruction (UTF-8 bytes + 1,
tpflow_jax/text.py) stays outside.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from tpflow_jax.export_format import cache_from_tensors


class OnlinePolicy(nn.Module):
    def __init__(self, policy):
        super().__init__()
        flat = policy.support_tensors()
        self.model = policy.model
        self._cache_names = sorted(flat)
        for i, name in enumerate(self._cache_names):
            self.register_buffer(f"cache_{i}", torch.as_tensor(flat[name], device=policy.device))
        for key, value in policy.stats.items():
            self.register_buffer(key, value.clone())

    def forward(self, inputs: dict, noise):
        cache = cache_from_tensors({n: getattr(self, f"cache_{i}") for i, n in enumerate(self._cache_names)})
        obs = dict(inputs, state=(inputs["state"] - self.state_mean) / self.state_std)
        actions = self.model.sample(cache, obs, noise)
        return actions * self.action_std + self.action_mean


def program_inputs(policy, batch: dict) -> dict:
    """The program's raw inputs for a LeRobot batch (state back in data units, text tokenised)."""
    obs = policy.observation(batch)
    return dict(obs, state=obs["state"] * policy.stats["state_std"] + policy.stats["state_mean"])


def export_program(policy, path: str | Path, example_batch: int = 2) -> None:
    """Trace the online path with torch.export (dynamic batch) and save it as a .pt2 archive."""
    online = OnlinePolicy(policy).eval()
    inputs = program_inputs(policy, policy.fake_batch(example_batch))
    m = policy.cfg.model
    noise = torch.zeros((example_batch, m.horizon, m.action_dim), device=policy.device)
    batch = torch.export.Dim("batch", min=1, max=4096)
    dynamic = ({k: {0: batch} for k in inputs}, {0: batch})
    with torch.inference_mode():
        program = torch.export.export(online, (inputs, noise), dynamic_shapes=dynamic)
    torch.export.save(program, str(path))


def load_program(path: str | Path):
    return torch.export.load(str(path)).module()
