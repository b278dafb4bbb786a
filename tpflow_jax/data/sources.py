"""Batch sources for the trainer: a stream of normalised episodic batches with a resumable state.

Each source has `next() -> batch` (numpy, `Config.fake_batch` layout), `state_dict()` /
`load_state_dict()` (JSON-able, saved in checkpoints so a resumed run sees the same batches),
`normalizer` (statistics stored with the run, or None) and `data_meta` (what the data is: for
simulated demos the dataset's action mode, state fields, image size and training tasks; stored in
checkpoints so an evaluation can check that it runs the environment the policy was trained on).
"""
from __future__ import annotations

import numpy as np

from configs.schema import Config


class FakeSource:
    """Fresh `cfg.fake_batch` per step, seeded by the step counter (for tests and benchmarks)."""

    def __init__(self, cfg: Config):
        self.cfg, self.count, self.normalizer = cfg, 0, None
        self.data_meta = {"source": "fake"}

    def next(self) -> dict:
        self.count += 1
        return self.cfg.fake_batch(seed=self.cfg.data.seed * 1_000_003 + self.count)

    def state_dict(self) -> dict:
        return {"count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.count = int(state["count"])


class DemoSource:
    """Episodic batches from demonstrations grouped by task, normalised with stats of those demos."""

    def __init__(self, cfg: Config, tasks: dict, data_meta: dict | None = None):
        from tpflow_jax.data.episodic import EpisodicSampler, compute_normalizer
        from tpflow_jax.text import tokenize

        m, t = cfg.model, cfg.train
        for name, demos in tasks.items():
            for key, dim, field in (("state", m.obs.state_dim, "model.obs.state_dim"),
                                    ("actions", m.action_dim, "model.action_dim")):
                if demos[key].shape[-1] != dim:
                    raise ValueError(f"task {name!r}: demo {key} has dimension {demos[key].shape[-1]}; config "
                                     f"{cfg.name!r} expects {field}={dim}")
        self.normalizer = compute_normalizer(tasks)
        self.data_meta = dict(data_meta or {}, tasks=sorted(tasks))
        self.sampler = EpisodicSampler(
            tasks, num_tasks=t.num_tasks, queries_per_task=t.queries_per_task, max_shots=m.max_shots,
            horizon=m.horizon, tokenize=lambda s: tokenize(s, m.obs.text_max_len), seed=cfg.data.seed + t.seed,
            tokens_per_demo=m.tokens_per_demo)

    def next(self) -> dict:
        from tpflow_jax.data.episodic import normalize_batch

        return normalize_batch(self.sampler.sample(), self.normalizer)

    def state_dict(self) -> dict:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.sampler.load_state_dict(state)


def toy_demos(cfg: Config, split: str | None = None) -> dict:
    from envs import toy

    return toy.make_toy_dataset(cfg.data.seed, split or cfg.data.suite, cfg.data.demos_per_task)


def make_source(cfg: Config):
    """The batch source named by cfg.data.source."""
    src = cfg.data.source
    if src == "fake":
        return FakeSource(cfg)
    if src == "toy":
        return DemoSource(cfg, toy_demos(cfg), {"source": "toy"})
    if src == "sim":
        from envs.dataset import SPLITS, load_demos, read_meta

        d, obs = cfg.data, cfg.model.obs
        if not d.root:
            raise ValueError(f"config field data.root={d.root!r}: data.source='sim' needs the directory of a "
                             "simulated demo dataset; write one with `tpflow-jax gen-demos` and set data.root to it")
        meta = read_meta(d.root)["meta"]
        stored = meta["image_size"]
        if obs.use_image and stored != obs.image_size:
            have = "stores no images" if stored is None else f"stores {stored}x{stored} images"
            raise ValueError(f"config field model.obs.image_size={obs.image_size}: the dataset at data.root="
                             f"{d.root!r} {have}; expected model.obs.image_size equal to the stored size, or "
                             "model.obs.use_image=false")
        split = d.suite if d.suite in SPLITS else None  # data.suite names a split, else: every task
        tasks = load_demos(d.root, split=split, max_episodes_per_task=d.demos_per_task, with_images=obs.use_image)
        return DemoSource(cfg, tasks, {"source": "sim", "root": str(d.root), "suite": meta["suite"],
                                       "action_mode": meta["action_mode"], "state_fields": meta["state_fields"],
                                       "image_size": meta["image_size"]})
    if src == "lerobot":
        return DemoSource(cfg, lerobot_demos(cfg), {"source": "lerobot", "root": str(cfg.data.root)})
    raise ValueError(f"config field data.source={src!r}: expected 'toy', 'fake', 'sim' or 'lerobot'")


def lerobot_demos(cfg: Config) -> dict:
    """Demos grouped by task from the LeRobotDatasets in data.root (docs/LEROBOT.md)."""
    from tpflow_jax.data.lerobot import load_lerobot

    d, m = cfg.data, cfg.model
    if not d.root:
        raise ValueError(f"config field data.root={d.root!r}: data.source='lerobot' needs one or more LeRobotDataset "
                         "roots separated by commas (convert simulated demos with `tpflow-jax convert`)")
    return load_lerobot(d.root, camera=d.camera, image_size=m.obs.image_size if m.obs.use_image else None,
                        joint_units=d.joint_units, calibration=d.calibration, cache_dir=d.cache_dir,
                        max_episodes_per_task=d.demos_per_task, min_length=m.horizon)


def normalizer_to_json(stats: dict | None):
    return None if stats is None else {k: np.asarray(v).tolist() for k, v in stats.items()}


def normalizer_from_json(data) -> dict | None:
    return None if data is None else {k: np.asarray(v, np.float32) for k, v in data.items()}
