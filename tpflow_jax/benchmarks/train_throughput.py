"""Training throughput of the paper config: steps/s, chunks/s and model FLOPs utilisation.

    tpflow-jax bench train [--config tpflow] [--set train.flat_update=true ...] [--batches 64,256]
                           [--obs state,rgb96,rgb224] [--steps 20] [--devices 1,2,4,8] [--profile DIR] [--out FILE]
                           (or python bench/train_throughput.py)

One record per (devices, batch, obs): the jitted, state-donating `train_step` of tpflow_jax/train.py
on one device-resident fake episodic batch of the config's shapes (batch = num_tasks x
queries_per_task chunks per device, 4 queries per task; each task carries two support views of
K_max = 6 demos of T' = 16 frames, so an RGB step encodes num_tasks x 2 x 96 support frames besides
the queries). With N devices the step is the trainer's data-parallel one (tpflow_jax/sharding.py:
batch split over the mesh, params as train.param_sharding) at N x batch chunks, and the record's
scaling efficiency is its chunks/s / (N x the 1-device record's chunks/s) at the same per-device
batch (when --devices includes 1). On GPUs keep NCCL_NVLS_ENABLE=0. Compile is
timed separately, and its part of the record (compile s, flops, peak memory, marked incomplete) is written and
printed before any step is timed, so a process stopped by a timeout still leaves it; then --repeats timed runs of --steps steps each (state threaded through, one
`block_until_ready` per run); the median run gives steps/s. MFU = the step's model flops (every dot and
convolution of its jaxpr, on all devices: tpflow_jax/benchmarks/jaxpr_flops.py; with model.obs.image_chunk
the unchunked step's, so the image passes recomputed in the backward are not counted: `flops_executed` has them) / devices / step time /
the card's measured float32 matmul rate (default precision, as the model runs) as `mfu_fp32`, and against
its bfloat16 rate as `mfu_bf16` (the one to read for `--set train.compute_dtype=bfloat16`). `compiled_flops` is the
compiled program's own count (per device; on GPUs it misses library calls such as cuDNN convolutions).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from configs import get_config
from configs.schema import Config
from tpflow_jax import sharding as shd
from tpflow_jax.benchmarks import common, jaxpr_flops, trace_summary
from tpflow_jax.train import _programs

OBS = {"state": 0, "rgb64": 64, "rgb96": 96, "rgb224": 224}


def config_for(batch: int, obs: str, config: str = "tpflow", overrides: tuple[str, ...] = ()) -> Config:
    """The named config with `overrides` at `batch` chunks per step (num_tasks = batch / queries_per_task)
    and image size."""
    base = get_config(config, overrides)
    queries = base.train.queries_per_task
    if batch % queries:
        raise ValueError(f"batch={batch}: expected a multiple of train.queries_per_task={queries}")
    size = OBS[obs]
    o = dataclasses.replace(base.model.obs, use_image=size > 0, image_size=size or base.model.obs.image_size)
    return dataclasses.replace(base, model=dataclasses.replace(base.model, obs=o),
                               train=dataclasses.replace(base.train, num_tasks=batch // queries))


def fake_batch(cfg: Config) -> dict:
    """cfg.fake_batch with every support demo cut to T' frames (what the model keeps after subsampling)."""
    t = cfg.model.tokens_per_demo
    b = cfg.fake_batch(k=cfg.model.max_shots)
    for view in ("support_a", "support_b"):
        sup = b[view]
        for key in ("state", "actions", "image"):
            if key in sup:
                sup[key] = np.ascontiguousarray(sup[key][:, :, :t])
        sup["lengths"] = np.minimum(sup["lengths"], t).astype(np.int32)
    return b


def record_key(config: str, overrides, devices: int, batch: int, obs: str) -> dict:
    """The fields naming a record's configuration (`batch` chunks per device), in timed and failed records alike."""
    return {"bench": "train", "config": config, "overrides": list(overrides), "devices": devices,
            "per_device_batch": batch, "batch": batch * devices, "obs": obs}


def model_flops(cfg: Config, mesh, state, data) -> float:
    """The dots' and convolutions' flops of cfg's training step on (state, data), traced, not compiled."""
    return jaxpr_flops.matmul_flops(_programs(cfg, mesh)[3].trace(state, data).jaxpr)["flops"]


def measure(batch: int, obs: str, steps: int, repeats: int, ceilings: dict, config: str = "tpflow",
            devices: int = 1, profile_dir: Path | None = None, overrides: tuple[str, ...] = (),
            on_compiled=None) -> dict:
    """One record: `batch` chunks per device on the first `devices` devices; with profile_dir, `steps`
    more steps traced there and summarised under "profile" (trace_summary.py). on_compiled(record) gets
    the compile's part of the record (compile time, flops, peak memory; "error" says it is incomplete)
    before the timed steps, so a process stopped while timing still leaves those."""
    cfg = config_for(batch * devices, obs, config, overrides)
    mesh = shd.make_mesh(jax.devices()[:devices])
    _, _, init_fn, step_fn = _programs(cfg, mesh)
    state = init_fn()
    data = shd.put_batch(fake_batch(cfg), mesh)
    t0 = time.perf_counter()
    traced = step_fn.trace(state, data)
    compiled = traced.lower().compile()
    compile_s = time.perf_counter() - t0
    cost = common.cost_of(compiled)
    flops = jaxpr_flops.matmul_flops(traced.jaxpr)["flops"]  # the whole step's, over all devices
    executed = None
    if cfg.model.obs.image_chunk:  # the model's flops are the unchunked step's: recomputed passes are extra work
        whole = dataclasses.replace(cfg.model.obs, image_chunk=0)
        executed = flops
        flops = model_flops(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, obs=whole)), mesh, state, data)
    record = record_key(cfg.name, overrides, devices, batch, obs) | {
        "image_size": OBS[obs], "num_tasks": cfg.train.num_tasks, "compute_dtype": cfg.train.compute_dtype,
        "compile_s": compile_s, "flops": flops, **({"flops_executed": executed} if executed else {}),
        "compiled_flops": cost["flops"], "bytes_accessed": cost["bytes_accessed"],
        "peak_mem_bytes": cost["peak_mem_bytes"]}
    if on_compiled is not None:
        on_compiled(record | {"error": "incomplete: compiled, the timed steps did not finish"})
    state, metrics = compiled(state, data)
    jax.block_until_ready(metrics)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            state, metrics = compiled(state, data)
        jax.block_until_ready((state.params, metrics))
        walls.append(time.perf_counter() - t0)
    step_s = float(np.median(walls)) / steps
    profile = None
    if profile_dir is not None:
        carry = {"state": state}

        def one_step():
            carry["state"], out = compiled(carry["state"], data)
            return out

        profile = trace_summary.profile_or_error(one_step, steps, profile_dir / f"{cfg.name}_d{devices}_b{batch}_{obs}")
    loss = float(metrics["loss"])
    mfu = {dt: flops / devices / step_s / ceilings[f"matmul_{dt}_flops_per_s"] if flops else None
           for dt in ("float32", "bfloat16")}
    return record | {"steps_per_s": 1.0 / step_s, "chunks_per_s": batch * devices / step_s, "step_ms": step_s * 1e3,
                     "steps": steps, "repeats": repeats, "wall_s": walls, "loss_finite": bool(np.isfinite(loss)),
                     "mfu_fp32": mfu["float32"], "mfu_bf16": mfu["bfloat16"], **({"profile": profile} if profile else {})}


def add_scaling(records: list[dict]) -> None:
    """scaling_efficiency = chunks/s / (devices x chunks/s of the 1-device record of the same config,
    obs and per-device batch); None where that record is missing or failed."""
    key = lambda r: (r["config"], tuple(r.get("overrides", ())), r["obs"], r["per_device_batch"])
    one = {key(r): r["chunks_per_s"] for r in records if r.get("devices") == 1 and "error" not in r}
    for r in records:
        if "error" not in r:
            base = one.get(key(r))
            r["scaling_efficiency"] = r["chunks_per_s"] / (r["devices"] * base) if base else None


def markdown(result: dict) -> str:
    c = result["ceilings"]
    rows = [f"Device: {result['device']} ({result['platform']}), jax {result['jax']}, commit {result['git_commit'][:12]}; "
            f"fp32 matmul {c['matmul_float32_flops_per_s'] / 1e12:.1f} TFLOP/s, bf16 "
            f"{c['matmul_bfloat16_flops_per_s'] / 1e12:.1f} TFLOP/s (measured)", "",
            "| config | devices | batch | obs | steps/s | chunks/s | scaling | step ms | TFLOP/step | MFU (fp32 / bf16 rate) "
            "| peak GiB | compile s | kernels / step | device busy | matmul share |",
            "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in result["records"]:
        name = " ".join([r["config"], *r.get("overrides", ())])
        if "error" in r:
            rows.append(f"| {name} | {r['devices']} | {r['batch']} | {r['obs']} | {r['error'][:80]} |" + " |" * 10)
            continue
        eff = f"{100 * r['scaling_efficiency']:.0f} %" if r.get("scaling_efficiency") else "-"
        tf = f"{r['flops'] / 1e12:.2f}" if r["flops"] else "-"
        mfu = f"{100 * r['mfu_fp32']:.1f} % / {100 * r['mfu_bf16']:.1f} %" if r["mfu_fp32"] else "-"
        mem = f"{r['peak_mem_bytes'] / 2**30:.1f}" if r["peak_mem_bytes"] else "-"
        prof = r.get("profile") or {}
        kernels = f"{prof['kernels_per_call']:,.0f}" if "kernels_per_call" in prof else "-"
        busy = f"{100 * prof['busy_fraction']:.0f} %" if prof.get("busy_fraction") else "-"
        share = (f"{100 * prof['matmul_ms_per_call'] / prof['kernel_ms_per_call']:.0f} %"
                 if prof.get("kernel_ms_per_call") and "matmul_ms_per_call" in prof else "-")
        rows.append(f"| {name} | {r['devices']} | {r['batch']} | {r['obs']} | {r['steps_per_s']:.2f} | "
                    f"{r['chunks_per_s']:,.0f} | {eff} | {r['step_ms']:.1f} | {tf} | {mfu} | {mem} | {r['compile_s']:.0f} | "
                    f"{kernels} | {busy} | {share} |")
    return "\n".join(rows)


def _list(text: str, kind):
    return [kind(t) for t in text.split(",") if t.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tpflow-jax bench train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="tpflow", help="named config to time (default: the paper's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override (repeatable), e.g. train.flat_update=true")
    p.add_argument("--batches", default="64,256",
                   help="chunks per step and device (multiples of the config's queries_per_task)")
    p.add_argument("--devices", default="1", help="device counts to run on, e.g. 1,2,4,8 (data-parallel)")
    p.add_argument("--obs", default="state,rgb96,rgb224", help="comma-separated subset of " + ",".join(OBS))
    p.add_argument("--steps", type=int, default=20, help="steps per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="also trace --steps steps per configuration under DIR; each record gets a \"profile\" "
                        "summary (kernels per step, device busy time and fraction, the top kernels)")
    args = p.parse_args(argv)
    try:
        batches = _list(args.batches, int)
    except ValueError:
        p.error(f"--batches={args.batches!r}: expected comma-separated integers")
    try:
        device_counts = _list(args.devices, int)
    except ValueError:
        p.error(f"--devices={args.devices!r}: expected comma-separated integers")
    bad = [n for n in device_counts if not 1 <= n <= jax.device_count()]
    if bad or not device_counts:
        p.error(f"--devices={args.devices!r}: expected counts in 1..{jax.device_count()} (the devices jax sees)")
    observations = _list(args.obs, str)
    bad = [o for o in observations if o not in OBS]
    if bad:
        p.error(f"--obs: unknown {bad}; expected a subset of {list(OBS)}")
    try:
        get_config(args.config, args.overrides)
    except (KeyError, ValueError) as e:
        p.error(str(e))
    if args.steps < 1 or args.repeats < 1:
        p.error(f"--steps={args.steps} --repeats={args.repeats}: expected >= 1")
    ceilings = common.measure_ceilings()
    header = common.run_header("train", ceilings=ceilings)
    out = args.out or common.default_out("train", header["device"])
    records = []
    for obs in observations:
        for batch in batches:
            for n in device_counts:
                def compiled(rec):
                    common.write_result(out, header | {"records": records + [rec]}, complete=False)
                    print(json.dumps({k: rec[k] for k in ("devices", "batch", "obs", "compile_s", "peak_mem_bytes")}),
                          flush=True)

                try:
                    rec = measure(batch, obs, args.steps, args.repeats, ceilings, args.config, n, args.profile,
                                  tuple(args.overrides), on_compiled=compiled)
                except Exception as e:  # noqa: BLE001 - e.g. out of memory: record it and go on
                    rec = record_key(get_config(args.config).name, args.overrides, n, batch, obs) | {
                        "error": common.error_text(e)}
                records.append(rec)
                common.write_result(out, header | {"records": records}, complete=False)
                print(json.dumps({k: rec.get(k) for k in ("devices", "batch", "obs", "steps_per_s", "mfu_fp32", "mfu_bf16", "error")}),
                      flush=True)
    add_scaling(records)
    result = header | {"records": records}
    common.write_result(out, result)
    print(markdown(result))
    print(f"\nwrote {out}")
    return 0
