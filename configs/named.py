"""The named configs: the paper's TP-Flow, its baselines and ablations, `tiny`, the toy family, the
SO-101 simulator family `sim_*` (GPU budget) and the CPU quickstart family `qs_*`."""
from __future__ import annotations

import dataclasses

from configs.schema import Config, DataConfig, EvalConfig, ModelConfig, ObsConfig, TrainConfig

# Baselines and ablations are switches on the TP-Flow path: (description, model changes, loss changes).
VARIANTS: dict[str, tuple[str, dict, dict]] = {
    "tpflow": ("TP-Flow: structured prototypes, adaptive prior, gated AdaLN", {}, {}),
    "cfm": ("CFM: no support, N(0,I) prior", dict(context="none", prior="standard"), dict(proto=0.0, loc=0.0)),
    "pooled": ("Pooled-Demo CFM: mean support token concatenated to the condition",
               dict(context="pooled_support", modulation="concat", prior="standard"), dict(proto=0.0, loc=0.0)),
    "incontext": ("In-Context Flow: velocity blocks cross-attend to the raw support tokens online",
                  dict(context="support_tokens", modulation="additive", prior="standard"), dict(proto=0.0, loc=0.0)),
    "no_structured": ("TP-Flow w/o structured prototype (M=1 pooled)", dict(num_prototypes=1), {}),
    "no_reverse": ("TP-Flow w/o reverse (demo<-query) attention", dict(reverse_attention=False), {}),
    "no_prior": ("TP-Flow w/o adaptive prior (N(0,I))", dict(prior="standard"), {}),
    "no_gate": ("TP-Flow w/o gated AdaLN (additive prototype context)", dict(modulation="additive"), {}),
    "no_contrastive": ("TP-Flow w/o prototype contrastive loss", {}, dict(proto=0.0)),
    "concat": ("TP-Flow with direct prototype concatenation", dict(modulation="concat"), {}),
    # not in the paper: a diagnostic of the adaptive prior's rough chunks (results/REPRODUCTION.md section 2d)
    "narrow_prior": ("TP-Flow with a fixed narrow prior N(0, 0.5^2 I) instead of the adaptive one (diagnostic)",
                     dict(prior="standard", prior_scale=0.5), {}),
}


def make_variant(base: Config, variant: str, name: str) -> Config:
    """base with the model/loss switches of `variant` applied, renamed."""
    desc, model_changes, loss_changes = VARIANTS[variant]
    return dataclasses.replace(
        base, name=name, description=desc,
        model=dataclasses.replace(base.model, **model_changes),
        loss=dataclasses.replace(base.loss, **loss_changes))


PAPER = Config(name="tpflow", description=VARIANTS["tpflow"][0])

TINY = Config(
    name="tiny",
    description="TP-Flow at toy sizes, full code path (RGB + state + byte text), for tests",
    model=ModelConfig(hidden_dim=32, num_heads=2, num_prototypes=3, prototype_layers=1, velocity_blocks=2,
                      horizon=8, max_shots=3, tokens_per_demo=4, max_demo_len=64,
                      obs=ObsConfig(image_size=32, resnet_width=8, resnet_groups=4, text_max_len=16,
                                    text_layers=1, text_embed_dim=16)),
    train=TrainConfig(steps=20, num_tasks=4, queries_per_task=2, learning_rate=1e-3, warmup_steps=2,
                      log_every=5, checkpoint_every=10, keep_checkpoints=2),
    data=DataConfig(source="fake"),
    eval=EvalConfig(shots=(1, 2, 3), queries=8, seeds=1),
)

TOY = Config(
    name="toy_tpflow",
    description="TP-Flow on the 2-D few-shot reaching family (state + byte text, no image)",
    model=ModelConfig(hidden_dim=64, num_heads=4, num_prototypes=4, prototype_layers=1, velocity_blocks=3,
                      action_dim=2, horizon=16, max_shots=6, tokens_per_demo=8, max_demo_len=64,
                      obs=ObsConfig(state_dim=11, use_image=False, text_max_len=32, text_layers=1)),
    train=TrainConfig(steps=1500, num_tasks=8, queries_per_task=8, learning_rate=1e-3, weight_decay=1e-4,
                      warmup_steps=100, log_every=50, checkpoint_every=500, keep_checkpoints=2),
    data=DataConfig(source="toy", suite="source", demos_per_task=24),
    eval=EvalConfig(shots=(1, 2, 4, 6), queries=64, seeds=3, exec_steps=4),
)


LEROBOT = dataclasses.replace(
    PAPER, name="tpflow_lerobot",
    description="TP-Flow on LeRobot SO-101 recordings: 6 joints in degrees, one camera (set data.root)",
    model=dataclasses.replace(PAPER.model, action_dim=6, obs=dataclasses.replace(PAPER.model.obs, state_dim=6)),
    train=dataclasses.replace(PAPER.train, num_tasks=4, queries_per_task=16),
    data=DataConfig(source="lerobot", demos_per_task=50),
)


# The simulator family: every method trains on the source split with one shared budget. Sized for one
# H100 (well under 10 minutes per method): 64x64 RGB (ResNet-18 at half width) + the 10-d
# proprioception, d = 256, L_v = 4, batch 16 tasks x 4 chunks = 64 chunks as in the paper, 6000 steps.
SIM = Config(
    name="sim_tpflow",
    description=VARIANTS["tpflow"][0] + " (SO-101 sim, 64px RGB)",
    model=ModelConfig(hidden_dim=256, num_heads=4, num_prototypes=6, prototype_layers=2, velocity_blocks=4,
                      action_dim=7, horizon=16, max_shots=6, tokens_per_demo=16, max_demo_len=160,
                      obs=ObsConfig(state_dim=10, use_image=True, image_size=64, resnet_width=32, resnet_groups=8,
                                    text_max_len=64, text_layers=2)),
    train=TrainConfig(steps=6000, num_tasks=16, queries_per_task=4, learning_rate=3e-4, warmup_steps=300,
                      log_every=100, checkpoint_every=1000, keep_checkpoints=2),
    data=DataConfig(source="sim", suite="source", demos_per_task=64, root="data/sim_source_rgb64"),
    eval=EvalConfig(shots=(1, 2, 4, 6), queries=128, seeds=3, exec_steps=4),
)
SIM_VARIANTS = ("cfm", "pooled", "incontext", "no_structured", "no_reverse", "no_prior", "no_gate", "no_contrastive",
                "concat", "narrow_prior")
SIM_M_SWEEP = (2, 4, 8)  # M = 1 is sim_no_structured, M = 6 is sim_tpflow; ODE steps are an eval option
QS_M_SWEEP = (2, 6, 8)  # M = 1 is qs_no_structured, M = 4 is qs_tpflow

# The CPU quickstart: state-only with the scene state (object and fixture poses: without a camera the
# 10-d proprioception alone cannot see where the cube is), small enough to train in ~2 minutes on 2 cores.
QUICKSTART = Config(
    name="qs_tpflow",
    description=VARIANTS["tpflow"][0] + " (quickstart: SO-101 sim, scene state, CPU size)",
    model=ModelConfig(hidden_dim=64, num_heads=4, num_prototypes=4, prototype_layers=1, velocity_blocks=3,
                      action_dim=7, horizon=16, max_shots=4, tokens_per_demo=8, max_demo_len=128,
                      obs=ObsConfig(state_dim=92, use_image=False, text_max_len=32, text_layers=1)),
    train=TrainConfig(steps=2500, num_tasks=8, queries_per_task=8, learning_rate=1e-3, warmup_steps=100,
                      log_every=50, checkpoint_every=500, keep_checkpoints=1),
    data=DataConfig(source="sim", suite="source", demos_per_task=32, root="runs/quickstart/demos"),
    eval=EvalConfig(shots=(1, 2, 4), queries=24, seeds=2, exec_steps=4),
)


def _renamed(cfg: Config, name: str, description: str, **model) -> Config:
    return dataclasses.replace(cfg, name=name, description=description,
                               model=dataclasses.replace(cfg.model, **model))


def _all() -> list[Config]:
    configs = [PAPER, TINY, TOY, LEROBOT, SIM, QUICKSTART]
    configs += [make_variant(PAPER, v, v) for v in VARIANTS if v != "tpflow"]
    configs += [make_variant(TOY, v, f"toy_{v}") for v in ("cfm", "pooled", "incontext")]
    configs += [make_variant(SIM, v, f"sim_{v}") for v in SIM_VARIANTS]
    configs += [_renamed(SIM, f"sim_tpflow_m{m}", f"TP-Flow with M={m} prototypes (SO-101 sim, 64px RGB)",
                         num_prototypes=m) for m in SIM_M_SWEEP]
    configs += [make_variant(QUICKSTART, v, f"qs_{v}") for v in SIM_VARIANTS]  # baselines and ablations at CPU size
    configs += [_renamed(QUICKSTART, f"qs_tpflow_m{m}", f"TP-Flow with M={m} prototypes (quickstart: CPU size)",
                         num_prototypes=m) for m in QS_M_SWEEP]
    return configs


CONFIGS: dict[str, Config] = {c.name: c for c in _all()}
