"""Compile time and program size of configs' training step (what each GPU allowance pays per run).

    python bench/compile_time.py [--configs sim_tpflow,sim_cfm]

For each config: trace + lower seconds, XLA compile seconds and the lowered StableHLO's size in
characters of `train.train_step` at the config's fake batch (abstract state: no step is run). One JSON line per config on stdout.
"""
from __future__ import annotations

import argparse
import json
import time

import jax

from configs import get_config
from tpflow_jax import train


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default="sim_tpflow,sim_cfm", help="comma-separated named configs")
    args = p.parse_args(argv)
    for name in args.configs.split(","):
        cfg = get_config(name)
        start = time.perf_counter()
        lowered = jax.jit(lambda s, b, cfg=cfg: train.train_step(cfg, s, b)).lower(train.abstract_state(cfg),
                                                                                   cfg.fake_batch(seed=0))
        lowered_s = time.perf_counter() - start
        lowered.compile()
        print(json.dumps({"bench": "compile_time", "config": name, "device": jax.devices()[0].device_kind,
                          "jax": jax.__version__, "lower_s": round(lowered_s, 1),
                          "compile_s": round(time.perf_counter() - start - lowered_s, 1),
                          "hlo_chars": len(lowered.as_text())}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
