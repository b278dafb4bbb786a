"""Host-side episodic sampler speed at a config's shapes (what feeds the GPU each training step).

    python bench/sampler_throughput.py [--config sim_tpflow] [--tasks 24] [--demos 64] [--batches 30]

Synthetic demonstrations of the config's sizes (state, actions, RGB frames at model.obs.image_size,
model.max_demo_len frames, random lengths); times `EpisodicSampler.sample()` (16 tasks x 4 queries,
K <= max_shots support demos cut to T' frames for sim_tpflow) in ms per batch.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from configs import get_config
from tpflow_jax.data.episodic import EpisodicSampler
from tpflow_jax.text import tokenize


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="sim_tpflow")
    p.add_argument("--tasks", type=int, default=24)
    p.add_argument("--demos", type=int, default=64, help="demonstrations per task")
    p.add_argument("--batches", type=int, default=30)
    args = p.parse_args(argv)
    cfg = get_config(args.config)
    m, t = cfg.model, cfg.train
    rng = np.random.default_rng(0)
    length, size = m.max_demo_len, m.obs.image_size
    tasks = {}
    for i in range(args.tasks):
        task = {"state": rng.standard_normal((args.demos, length, m.obs.state_dim)).astype(np.float32),
                "actions": rng.standard_normal((args.demos, length, m.action_dim)).astype(np.float32),
                "lengths": rng.integers(length // 3, length + 1, args.demos).astype(np.int32),
                "instruction": f"task {i}"}
        if m.obs.use_image:
            task["image"] = rng.integers(0, 255, (args.demos, length, size, size, 3), dtype=np.uint8)
        tasks[f"task_{i}"] = task
    sampler = EpisodicSampler(tasks, num_tasks=t.num_tasks, queries_per_task=t.queries_per_task,
                              max_shots=m.max_shots, horizon=m.horizon, seed=0, tokens_per_demo=m.tokens_per_demo,
                              tokenize=lambda s: tokenize(s, m.obs.text_max_len))
    sampler.sample()
    start = time.perf_counter()
    for _ in range(args.batches):
        sampler.sample()
    ms = 1e3 * (time.perf_counter() - start) / args.batches
    print(json.dumps({"bench": "sampler", "config": cfg.name, "ms_per_batch": round(ms, 2),
                      "chunks_per_batch": t.num_tasks * t.queries_per_task, "batches": args.batches}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
