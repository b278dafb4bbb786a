"""Chunk latency of the exported torch policy at batch 1 (what the arm computer pays per replan).

    python bench/export_latency.py [--config tpflow] [--set model.obs.image_size=96] [--policy DIR]
                                   [--device cpu|cuda] [--modes eager,compile] [--compile-mode default]
                                   [--repeats 50] [--warmup 5] [--threads N] [--out FILE]

--policy DIR times an exported folder (its weights and support set); otherwise --config NAME with
--set overrides builds the torch model with random weights (timings do not depend on the values)
and encodes a fake support set once. Modes, one JSON record each on stdout (and in --out):
  eager    `predict_action_chunk` of a fake LeRobot batch of 1: batch checks, normalisation,
           observation encoder, flow.ode_steps velocity evaluations with the cached prototypes
           (the instruction's features are cached too: its text encoder runs on the first chunk only).
           `obs_ms` / `ode_ms` split the same call into observation encoding and the ODE;
           `text_encoder_ms` is the instruction's text encoder alone (what the cache saves per chunk).
  compile  the same `predict_action_chunk` from a second policy on the same weights built with
           `compile_mode=--compile-mode` (its sampler through `torch.compile`; on CUDA "reduce-overhead"
           replays CUDA graphs), i.e. what `run-arm --compile MODE` runs; compile time (the first
           call, plus the rest of `warmup`'s graph-recording calls) reported separately. Until
           2026-12-20 this mode timed `torch.compile(model.sample)` on a prepared observation instead.
  jax      the same chunk from the JAX policy (`tpflow_jax.policy.TPFlowPolicy`) on the torch model's
           weights, support set, batch and noise, on the same device in the same process:
           `predict_action_chunk` (numpy in and out, like eager's call) and `core_ms`, the jitted
           sampler alone on device arrays; `max_abs_diff_vs_torch` compares its chunk with eager's, and
           every torch record gets `vs_jax` = its median / the JAX policy call's median.
Latencies: median / p90 / min over --repeats timed calls after --warmup calls (CUDA synchronised).
Needs torch only, and jax for the jax mode.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from configs import get_config  # noqa: E402
from tpflow_jax import export_format as fmt  # noqa: E402
from tpflow_jax.benchmarks.provenance import git_commit  # noqa: E402
from tpflow_jax.io import atomic_write_text  # noqa: E402
from tpflow_jax.torch_policy import TPFlowTorch, TPFlowTorchPolicy  # noqa: E402
from tpflow_jax.torch_policy.weights import random_weights  # noqa: E402


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    times.sort()
    return {"median_ms": statistics.median(times), "p90_ms": times[int(0.9 * (len(times) - 1))],
            "min_ms": times[0], "repeats": repeats}


def make_policy(args, compile_mode: str | None = None) -> TPFlowTorchPolicy:
    """The policy to time: the same weights and support set on every call (random weights are seeded)."""
    if args.policy:
        policy = TPFlowTorchPolicy.from_pretrained(args.policy, device=args.device, compile_mode=compile_mode)
        if policy.cfg.model.uses_support and policy.support_task is None:
            policy.set_support(policy.fake_support(policy.cfg.model.max_shots))
        return policy
    cfg = get_config(args.config, args.set)
    model = TPFlowTorch(cfg)
    random_weights(model)
    policy = TPFlowTorchPolicy(model, device=args.device, compile_mode=compile_mode)
    if cfg.model.uses_support:
        policy.set_support(policy.fake_support(cfg.model.max_shots))
    return policy


def jax_record(policy: TPFlowTorchPolicy, noise, base: dict, args) -> dict:
    """The `jax` mode: the JAX policy on the torch policy's weights, support set, batch and noise."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # torch shares the card
    os.environ.setdefault("JAX_PLATFORMS", "cuda" if args.device.startswith("cuda") else "cpu")
    import jax
    import numpy as np

    from tpflow_jax.policy import TPFlowPolicy
    from tpflow_jax.torch_policy.weights import flax_weights

    params = jax.tree.map(jax.numpy.asarray, fmt.unflatten_params(flax_weights(policy.model)))
    jp = TPFlowPolicy(policy.cfg, params, {k: v.cpu().numpy() for k, v in policy.stats.items()})
    if policy.cfg.model.uses_support:
        jp.set_support(jp.fake_support(policy.cfg.model.max_shots))
    batch, eps = jp.fake_batch(1), noise.cpu().numpy()
    rec = dict(base, mode="jax", jax=jax.__version__, jax_device=str(jax.devices()[0]),
               **timed(lambda: jp.predict_action_chunk(batch, eps), None, args.repeats, args.warmup))
    obs = jp.model_observation(batch)
    obs_dev, eps_dev = jax.device_put(obs), jax.device_put(eps)
    core = lambda: jp.sampler.sample_actions_with_noise(jp.params, jp.support_cache, obs_dev, eps_dev).block_until_ready()
    rec["core_ms"] = timed(core, None, args.repeats, args.warmup)["median_ms"]
    with torch.inference_mode():
        torch_chunk = policy.predict_action_chunk(policy.fake_batch(1), noise).cpu().numpy()
    rec["max_abs_diff_vs_torch"] = float(np.abs(jp.predict_action_chunk(batch, eps) - torch_chunk).max())
    return rec


def bench(args, emit=lambda records: None) -> list[dict]:
    """The records of args.modes, in the order eager, jax, compile (the slow compile last);
    emit(records so far) after each, so a run stopped early keeps what finished."""
    device = torch.device(args.device)
    policy = make_policy(args)
    cfg, m = policy.cfg, policy.cfg.model
    batch = policy.fake_batch(1)
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn((1, m.horizon, m.action_dim), generator=gen).to(device)
    obs = policy.model_observation(batch)  # the instruction's features cached, as predict_action_chunk runs
    base = {"config": cfg.name, "policy": args.policy, "device": args.device, "device_name": device_name(device),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "batch": 1,
            "image_size": m.obs.image_size if m.obs.use_image else 0, "hidden_dim": m.hidden_dim,
            "velocity_blocks": m.velocity_blocks, "ode_steps": cfg.flow.ode_steps, "solver": cfg.flow.solver,
            "text": "cached",
            "params_m": sum(p.numel() for p in policy.model.parameters()) / 1e6,
            "load_avg_1min": os.getloadavg()[0]}  # other processes on the machine inflate CPU timings
    records = []

    def add(rec: dict) -> None:
        records.append(rec)
        jax_ms = [r["median_ms"] for r in records if r["mode"] == "jax"]
        if jax_ms:
            for r in records:
                if r["mode"] != "jax":
                    r["vs_jax"] = r["median_ms"] / jax_ms[0]
        emit(records)

    with torch.inference_mode():
        if "eager" in args.modes:
            rec = dict(base, mode="eager", **timed(lambda: policy.predict_action_chunk(batch, noise), device,
                                                    args.repeats, args.warmup))
            rec["obs_ms"] = timed(lambda: policy.model.encode_obs(obs), device, args.repeats, args.warmup)["median_ms"]
            rec["ode_ms"] = rec["median_ms"] - rec["obs_ms"]
            raw = policy.observation(batch)
            if "text_tokens" in raw:  # what caching the instruction saves per chunk
                rec["text_encoder_ms"] = timed(lambda: policy.model.obs_encoder.encode_text(raw), device,
                                               args.repeats, args.warmup)["median_ms"]
            add(rec)
    if "jax" in args.modes:
        add(jax_record(policy, noise, base, args))
    with torch.inference_mode():
        if "compile" in args.modes:
            compiled = make_policy(args, args.compile_mode)
            start = time.perf_counter()
            compiled.warmup(batch)
            _sync(device)
            compile_s = time.perf_counter() - start
            rec = dict(base, mode="compile", compile_mode=args.compile_mode, compile_s=compile_s,
                       **timed(lambda: compiled.predict_action_chunk(batch, noise), device, args.repeats, args.warmup))
            eager = policy.predict_action_chunk(batch, noise)
            rec["max_abs_diff_vs_eager"] = float((compiled.predict_action_chunk(batch, noise) - eager).abs().max())
            add(rec)
    return records


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tpflow")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--policy", default=None, help="an exported policy folder instead of --config")
    p.add_argument("--device", default="cpu")
    p.add_argument("--modes", default="eager,compile", help="comma-separated: eager, compile, jax")
    p.add_argument("--compile-mode", default="default", choices=fmt.TORCH_COMPILE_MODES)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--out", type=Path, default=None, help="also write the records (with the command) as JSON")
    args = p.parse_args(argv)
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(args.modes) - {"eager", "compile", "jax"})
    if unknown:
        p.error(f"--modes: unknown {unknown}; expected some of eager, compile, jax")
    if args.threads:
        torch.set_num_threads(args.threads)
    commit = git_commit()

    def emit(records):
        print(json.dumps(records[-1]), flush=True)
        if args.out:
            atomic_write_text(args.out, json.dumps({"command": " ".join(sys.argv), "commit": commit,
                                                    "records": records}, indent=2))

    bench(args, emit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
