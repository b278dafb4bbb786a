"""Frozen dataclass schema of every tpflow-jax configuration.

A `Config` is the single source of truth of one run: shapes, architecture variant, flow
solver, loss weights, optimiser and data source. It also makes valid fake inputs of its own
shapes (`fake_obs`, `fake_support`, `fake_batch`) so tests and benchmarks need no data.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

CONTEXTS = ("none", "pooled_support", "support_tokens", "prototypes")
MODULATIONS = ("gated_adaln", "additive", "concat")
PRIORS = ("adaptive", "standard")
SOLVERS = ("euler", "midpoint", "heun")
TEXT_MODES = ("bytes", "embedding", "none")
FAKE_INSTRUCTION = "pick up the red cube and place it in the tray"  # the instruction of every fake input


@dataclasses.dataclass(frozen=True)
class ObsConfig:
    """Shared observation encoder f_obs(o_t, q_t, l) -> h_t."""

    state_dim: int = 10  # d_q
    use_image: bool = True  # False: state-only mode (no RGB branch)
    image_size: int = 224  # square RGB input, uint8 (S, S, 3)
    resnet_width: int = 64  # channels of the first ResNet-18 stage (64 = standard)
    resnet_groups: int = 32  # GroupNorm groups
    text_mode: Literal["bytes", "embedding", "none"] = "bytes"
    text_max_len: int = 64  # byte tokens per instruction
    text_layers: int = 2
    text_embed_dim: int = 512  # size of precomputed embeddings (text_mode="embedding")
    # at most this many images per ResNet pass, the passes in a loop recomputed in the backward pass (0: all
    # in one pass): activation memory for about 1.3x the ResNet's training compute; same params and outputs
    image_chunk: int = 0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """TP-Flow and every baseline/ablation, as switches on one code path.

    context: what the velocity net is conditioned on beyond h_t.
      "prototypes" (TP-Flow), "support_tokens" (In-Context Flow, O(L) online),
      "pooled_support" (Pooled-Demo CFM), "none" (CFM).
    modulation: how context enters the velocity blocks.
      "gated_adaln" (Eqs. 15-18), "additive" (cross-attention added to the residual stream),
      "concat" (pooled context concatenated into the input embedding, plain blocks).
    """

    hidden_dim: int = 512  # d
    num_heads: int = 8
    mlp_ratio: int = 4
    num_prototypes: int = 6  # M
    prototype_layers: int = 2  # L_P
    velocity_blocks: int = 6  # L_v
    action_dim: int = 7  # d_a
    horizon: int = 16  # H
    max_shots: int = 6  # K_max
    tokens_per_demo: int = 16  # T'
    max_demo_len: int = 512  # T_max accepted in a support set
    context: Literal["none", "pooled_support", "support_tokens", "prototypes"] = "prototypes"
    modulation: Literal["gated_adaln", "additive", "concat"] = "gated_adaln"
    reverse_attention: bool = True
    prior: Literal["adaptive", "standard"] = "adaptive"
    sigma_min: float = 0.05
    sigma_max: float = 1.0
    # the standard prior's scale: N(0, prior_scale^2 I); 1.0 is the paper's N(0, I). Another value is a
    # diagnostic (config *_narrow_prior): a fixed narrow prior, to tell the adaptive prior's narrowness from
    # its task-dependence
    prior_scale: float = 1.0
    obs: ObsConfig = ObsConfig()

    @property
    def action_flat_dim(self) -> int:
        """D = H * d_a, the flattened chunk the flow lives in."""
        return self.horizon * self.action_dim

    @property
    def uses_support(self) -> bool:
        return self.context != "none"


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    ode_steps: int = 8  # N_ode
    solver: Literal["euler", "midpoint", "heun"] = "euler"


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of Eq. 23. lambda_smooth is not given in the paper; 0.01 is our choice.

    prior_grad: how the adaptive prior is trained.
      "fit" (default): x_0 is drawn from stop_gradient(mu, sigma) for L_FM, and the prior is
        fitted to the task's query chunks by a Gaussian NLL (weight `prior_fit`) plus the KL.
      "flow": the paper's Algorithm 1 read literally: L_FM's gradient flows into mu and sigma
        through x_0. In our runs this collapses sigma to sigma_min and makes the target
        velocity predictable from x_s alone, so sampling fails (see docs/DESIGN.md).
    """

    proto: float = 0.05
    loc: float = 0.02
    prior: float = 1e-4
    smooth: float = 0.01
    temperature: float = 0.1  # gamma of the InfoNCE prototype loss
    smooth_delta: float = 0.02  # |Delta| bound of the flow-time perturbation in L_smooth
    prior_grad: Literal["fit", "flow"] = "fit"
    prior_fit: float = 0.1  # weight of the Gaussian NLL prior fit (prior_grad="fit")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 100_000
    num_tasks: int = 16  # tasks per episodic batch
    queries_per_task: int = 4  # chunks per task: batch = num_tasks * queries_per_task = 64
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    grad_clip: float = 1.0
    ema_decay: float = 0.0  # 0 disables the EMA copy of the params
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    param_sharding: Literal["replicated", "fsdp"] = "replicated"
    # clip + AdamW over one raveled vector of every parameter (optax.flatten): fewer kernels and step
    # arguments (2.0x the steps/s of the per-leaf update at batch 64 on an H100); replicated params only
    flat_update: bool = True
    # dtype the model computes in; params, optimizer state and losses stay float32 (mixed precision)
    compute_dtype: Literal["float32", "bfloat16"] = "float32"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """root: the dataset directory (sim), or LeRobotDataset roots separated by commas (lerobot).

    LeRobot only (docs/LEROBOT.md): camera is the video feature fed as the model image ("" = the
    dataset's only one); joint_units is what the recordings store ("auto" detects it, "raw" takes
    the vectors unchanged); calibration is a LeRobot calibration JSON used to turn range_m100_100
    into degrees ("" = the SO-101 MJCF joint ranges); cache_dir holds decoded, resized frames
    ("" = $TPFLOW_CACHE or ~/.cache/tpflow-jax).
    """

    source: Literal["toy", "fake", "sim", "lerobot"] = "sim"
    suite: str = "source"
    demos_per_task: int = 32
    root: str = ""
    seed: int = 0
    camera: str = ""
    joint_units: Literal["auto", "degrees", "range_m100_100", "raw"] = "auto"
    calibration: str = ""
    cache_dir: str = ""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    shots: tuple[int, ...] = (1, 2, 4, 6)
    queries: int = 128
    seeds: int = 3
    exec_steps: int = 8  # actions executed per chunk before replanning


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    description: str = ""
    model: ModelConfig = ModelConfig()
    flow: FlowConfig = FlowConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    data: DataConfig = DataConfig()
    eval: EvalConfig = EvalConfig()

    def __post_init__(self):
        from configs.validation import validate_config

        validate_config(self)

    # ---- fake inputs of this config's shapes (tests and benchmarks need no data) ----
    def fake_obs(self, n: int, seed: int = 0) -> dict[str, np.ndarray]:
        """Observation batch of n queries: state (n, d_q), image (n, S, S, 3) uint8, text."""
        rng = np.random.default_rng(seed)
        return _fake_frames(self.model.obs, (n,), rng)

    def fake_support(self, k: int, demo_len: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
        """One task's support set with k real demos padded to max_shots (lengths 0 = padding)."""
        m = self.model
        if not 1 <= k <= m.max_shots:
            raise ValueError(f"fake_support: k={k}, expected 1 <= k <= model.max_shots={m.max_shots}")
        t = demo_len or max(m.horizon, m.tokens_per_demo) * 2
        rng = np.random.default_rng(seed)
        sup = _fake_frames(m.obs, (m.max_shots, t), rng, text_shape=())
        sup["actions"] = rng.standard_normal((m.max_shots, t, m.action_dim)).astype(np.float32)
        sup["lengths"] = np.where(np.arange(m.max_shots) < k, t, 0).astype(np.int32)
        return sup

    def fake_batch(self, num_tasks: int | None = None, k: int = 2, seed: int = 0) -> dict:
        """Episodic training batch: support views a/b (B, K_max, T, ...), query (B, Q, ...)."""
        m, b = self.model, num_tasks or self.train.num_tasks
        q = self.train.queries_per_task
        rng = np.random.default_rng(seed)

        def stack(views):
            return {key: np.stack([v[key] for v in views]) for key in views[0]}

        sup_a = stack([self.fake_support(k, seed=seed * 1000 + 2 * i) for i in range(b)])
        sup_b = stack([self.fake_support(k, seed=seed * 1000 + 2 * i + 1) for i in range(b)])
        for key in ("text_tokens", "text_embedding"):
            if key in sup_a:
                sup_b[key] = sup_a[key]
        query = _fake_frames(m.obs, (b, q), rng, text_shape=None)
        for key in ("text_tokens", "text_embedding"):
            if key in sup_a:
                query[key] = np.repeat(sup_a[key][:, None], q, axis=1)
        query["actions"] = rng.standard_normal((b, q, m.horizon, m.action_dim)).astype(np.float32)
        return {"support_a": sup_a, "support_b": sup_b, "query": query,
                "task_index": np.arange(b, dtype=np.int32)}


def _fake_frames(obs: ObsConfig, lead: tuple, rng, text_shape=None) -> dict[str, np.ndarray]:
    """state/image per frame; text per leading batch (text_shape=None) or once (text_shape=())."""
    out = {"state": rng.standard_normal((*lead, obs.state_dim)).astype(np.float32)}
    if obs.use_image:
        out["image"] = rng.integers(0, 256, (*lead, obs.image_size, obs.image_size, 3), dtype=np.uint8)
    text_lead = lead if text_shape is None else text_shape
    if obs.text_mode == "bytes":
        from tpflow_jax.text import tokenize

        out["text_tokens"] = np.broadcast_to(tokenize(FAKE_INSTRUCTION, obs.text_max_len), (*text_lead, obs.text_max_len)).copy()
    elif obs.text_mode == "embedding":
        out["text_embedding"] = rng.standard_normal((*text_lead, obs.text_embed_dim)).astype(np.float32)
    return out
