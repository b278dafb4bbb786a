"""Per-chunk inference latency of TP-Flow and its baselines, with the paper's breakdown.

    tpflow-jax bench latency [--grid full|quick|headline | --points JSON] [--calls 200] [--profile DIR] [--out FILE]
                             (or python bench/latency.py)

One record per configuration (method, M, support context L, ODE steps, batch, obs, unroll):
  median_ms / p90_ms   one action chunk, `sample_chunk` end to end (observation encoding + prior +
                       N_ode velocity evaluations), warm, `block_until_ready`, >= --calls calls
                       rotating over 4 observation sets and noises, handed only the parameter and cache
                       leaves it reads, as `Sampler.sample_actions` does (tpflow_jax/pruning.py).
  full_args_ms         the same chunk handed every parameter and cache leaf (what median_ms measured
                       before 2026-12-22), timed call by call alternating with median_ms's chunk;
                       arg_leaves / read_leaves: the chunk's argument leaves, all and read.
  dtype                "float32", or "bfloat16": weights, support cache, observation features and noise
                       cast to bf16 (the model's arithmetic follows its inputs); `bf16_max_abs_diff` is
                       the chunk's largest deviation from the float32 chunk of the same inputs.
  text                 "cached": the instruction's features are encoded once per episode and passed as
                       obs["text_features"] (how the closed loop and the policy run); "per_chunk": the
                       byte-level text transformer runs inside every chunk call.
  obs_ms, flow_ms      the same call split: `encode_obs` alone and the flow (`generate`) alone;
  overhead_ms          median_ms - obs_ms - flow_ms (dispatch, the prior).
  call_ms              a jitted call that takes the chunk's exact arguments (parameters, cache, observation,
                       noise; none pruned) and returns the noise: what handing over the argument buffers,
                       launching and waiting cost before any arithmetic (the floor no fusion can remove).
  call_pruned_ms       the same call with every argument but the noise pruned from its program: what
                       flattening and checking the argument tree alone costs on the host (passing fewer
                       leaves saves this part; call_ms - call_pruned_ms is the executable's per-buffer cost).
  call_read_ms         call_ms's no-op over only the leaves the chunk reads (median_ms's arguments).
  profile              with --profile: 20 blocking chunk calls traced (trace_summary.py): kernels per
                       chunk, their summed and union (busy) device time, the call's window and busy fraction
                       (low: launch gaps), the kernels with the most time.
  support_ms           `encode_support` once per support set (prototypes, prior, cached K/V; folded too
                       with fold).
  fold                 true: the cache carries `api.fold_support`'s folded velocity context, as
                       `make_sampler` makes it by default (TP-Flow's gated blocks only: the K/V of the M
                       prototypes multiplied into W_q and into W_o and MLP_gate's fc1; other methods are
                       unchanged by it); false: the plain K/V.
  entry_ops, loop_ops, loop_trips   non-trivial instructions (fusions, library calls, copies, ...) of the
                       compiled chunk outside loops and in its ODE loop's body, and that loop's trip
                       count: on a GPU each is about one kernel launch, the length of the chain a batch-1
                       chunk waits on.
  context_len          tokens the velocity blocks attend to at every step (M, L, 1 pooled, 0).
  peak_mem_bytes       XLA's memory analysis of the compiled chunk call (arguments + outputs + temps).
  flops, bytes_accessed, floor_ms, vs_floor   XLA's cost analysis of the unrolled chunk (XLA counts a loop
                       body once); a looped point of N > 4 steps takes it from the 1- and 2-step unrolled
                       chunks, c1 + (N - 1)(c2 - c1) (the cost is linear in the steps: the paper default's
                       8-step estimate is within 0.004 % of its program on the CPU); floor = max(flops / measured matmul
                       rate, bytes / measured copy bandwidth); vs_floor = median_ms / floor_ms.
  compile_s, init_s, point_wall_s   compiling the chunk, getting the parameters (init compile included;
                       ~0 when reused), and the whole record (every compile and timing of the point).
  params_reused        true when an earlier point of the process had the same model config (method, M, L,
                       obs; steps, batch, unroll, text and dtype leave the parameters alone): its PRNGKey(0)
                       parameters, identical to a fresh init, and its jitted text and support encoders
                       (compiled once per fold setting) are reused (the last 4 model configs are kept).
  stage_s              the record's wall seconds by stage: init; support (time encode_support, its compile
                       included where this model and fold setting had none yet);
                       inputs (observation sets, the cached text by the model's jitted encode_text); reference
                       (bfloat16 only: the float32 chunk, its compile, and the deviation); chunk_compile;
                       chunk_time; call; obs and flow (compile + time each); cost (the cost-analysis compiles).
Support context L = K x T' tokens (T' = 16, K = L / 16 demonstrations of 16 frames each).
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import itertools
import json
import os
import time
from pathlib import Path

import jax

from configs import get_config
from configs.schema import Config
from tpflow_jax import pruning
from tpflow_jax.benchmarks import common, trace_summary
from tpflow_jax.model import api
from tpflow_jax.mixed_precision import cast_floats
from tpflow_jax.sampling import generate, sample_chunk

METHODS = ("tpflow", "incontext", "pooled", "cfm")
DEFAULT = {"method": "tpflow", "num_prototypes": 6, "context_len": 64, "ode_steps": 8, "batch": 1, "obs": "state",
           "unroll": False, "text": "cached", "dtype": "float32", "fold": True}
# cfg.model -> (its PRNGKey(0) parameters, its jitted programs), least recently used first (model_for)
_MODELS: collections.OrderedDict = collections.OrderedDict()
_MAX_MODELS = 4


def grid(name: str) -> list[dict]:
    """The configurations of a grid: one-factor sweeps around DEFAULT (duplicates removed)."""
    points = []

    def add(**change):
        p = DEFAULT | change
        if p not in points:
            points.append(p)

    if name == "headline":  # the targets only (for comparing compiler flags)
        for change in ({}, {"fold": False}, {"unroll": True}, {"obs": "rgb"}, {"obs": "rgb", "unroll": True}, {"batch": 1024},
                       {"batch": 1024, "unroll": True}, {"dtype": "bfloat16"}, {"obs": "rgb", "dtype": "bfloat16"},
                       {"batch": 1024, "dtype": "bfloat16"}):
            add(**change)
        return points
    if name == "quick":  # CPU: the comparisons that matter, small
        add()
        add(fold=False)
        for method in METHODS:
            for length in (16, 64):
                if method != "cfm" or length == 64:
                    add(method=method, context_len=length)
        add(batch=64)
        add(unroll=True)
        add(text="per_chunk")
        add(batch=64, text="per_chunk")
        add(dtype="bfloat16")
        return points
    add()
    add(fold=False)
    for method in METHODS:
        for length in (16, 64, 256, 1024):
            if method != "cfm" or length == 64:
                add(method=method, context_len=length)
    for method in METHODS:
        for batch in (1, 64, 1024):
            for obs in ("state", "rgb"):
                add(method=method, batch=batch, obs=obs)
    for steps in (1, 2, 4, 8, 16):
        add(ode_steps=steps)
        add(ode_steps=steps, unroll=True)
    for batch in (64, 1024):
        add(batch=batch, unroll=True)
    add(obs="rgb", unroll=True)
    for m in (1, 2, 4, 6, 8):
        add(num_prototypes=m)
    for batch in (1, 64, 1024):
        add(batch=batch, text="per_chunk")
    for batch in (1, 1024):
        add(batch=batch, dtype="bfloat16")
    return points


def config_for(point: dict) -> Config:
    """The paper config of `point`'s method with its M, L (max_shots = L / T'), steps and observation."""
    base = get_config(point["method"])
    m = base.model
    if point["context_len"] % m.tokens_per_demo:
        raise ValueError(f"context_len={point['context_len']}: expected a multiple of T'={m.tokens_per_demo}")
    obs = m.obs if point["obs"] == "rgb" else dataclasses.replace(m.obs, use_image=False)
    model = dataclasses.replace(m, num_prototypes=point["num_prototypes"], obs=obs,
                                max_shots=point["context_len"] // m.tokens_per_demo)
    return dataclasses.replace(base, model=model, flow=dataclasses.replace(base.flow, ode_steps=point["ode_steps"]),
                               eval=dataclasses.replace(base.eval, shots=(model.max_shots,)))


def online_context_len(cfg: Config) -> int:
    m = cfg.model
    return {"prototypes": m.num_prototypes, "support_tokens": m.max_shots * m.tokens_per_demo,
            "pooled_support": 1, "none": 0}[m.context]


def model_for(cfg: Config) -> tuple[dict, dict, bool]:
    """(PRNGKey(0) parameters of cfg.model, its jitted programs {"text": encode_text(p, obs), "support":
    encode_support(p, support, fold)}, whether an earlier point's were reused). They read only cfg.model,
    so one model config means identical parameters and programs; L (max_shots: the demo embeddings) and
    M (the prototype queries) change the parameters' shapes."""
    entry = _MODELS.pop(cfg.model, None)
    reused = entry is not None
    if not reused:
        entry = (jax.block_until_ready(api.init_params(cfg, jax.random.PRNGKey(0))),
                 {"text": jax.jit(lambda p, o: api.encode_text(cfg, p, o)),
                  "support": jax.jit(lambda p, s, fold: api.encode_support(cfg, p, s, fold), static_argnums=2)})
    _MODELS[cfg.model] = entry
    while len(_MODELS) > _MAX_MODELS:
        _MODELS.popitem(last=False)
    return *entry, reused


def input_sets(cfg: Config, params, encode_text, point: dict) -> list[tuple[dict, jax.Array]]:
    """4 (obs, noise) sets of the point's batch; with text "cached" the instruction is encoded once (the
    closed loop's way), by encode_text (jitted), into obs["text_features"]."""
    m, b = cfg.model, point["batch"]
    obs_sets = [jax.device_put(cfg.fake_obs(b, seed=i)) for i in range(4)]
    if point["text"] == "cached":
        obs_sets = [{k: v for k, v in o.items() if not k.startswith("text")} | {"text_features": encode_text(params, o)}
                    for o in obs_sets]
    noises = [jax.random.normal(jax.random.PRNGKey(i), (b, m.horizon, m.action_dim)) for i in range(4)]
    return jax.block_until_ready(list(zip(obs_sets, noises)))


def unrolled_cost(compile_at, steps: int) -> dict:
    """flops / bytes_accessed of the chunk with its `steps` ODE steps unrolled; compile_at(k): the chunk
    compiled with k steps unrolled. Up to 4 steps, that program's; beyond, c1 + (steps - 1)(c2 - c1) from
    the 1- and 2-step programs (two small compiles instead of one of every step: faster from about 5 steps)."""
    keys = ("flops", "bytes_accessed")
    if steps <= 4:
        cost = common.cost_of(compile_at(steps))
        return {k: cost[k] for k in keys}
    one, two = (common.cost_of(compile_at(k)) for k in (1, 2))
    return {k: one[k] + (steps - 1) * (two[k] - one[k]) if one[k] and two[k] else None for k in keys}


def measure(point: dict, calls: int, ceilings: dict, profile_dir: Path | None = None) -> dict:
    """One latency record; with profile_dir, 20 more blocking calls of the chunk traced there and
    summarised under "profile" (trace_summary.py: kernels per chunk, device busy time and fraction)."""
    cfg = config_for(point)
    m, b, steps, unroll = cfg.model, point["batch"], point["ode_steps"], point["unroll"]
    start, stage_s = time.perf_counter(), {}
    with common.stage(stage_s, "init"):
        params, programs, reused = model_for(cfg)
    with common.stage(stage_s, "support"):
        support = cfg.fake_support(m.max_shots, demo_len=m.tokens_per_demo) if m.uses_support else None
        support_args = (params, support, point["fold"])
        support_t = common.time_compiled(programs["support"], [support_args], max(calls // 10, 5), warmup=2)
        cache = jax.block_until_ready(programs["support"](*support_args))  # one task's cache: leading ()
    with common.stage(stage_s, "inputs"):
        sets = input_sets(cfg, params, programs["text"], point)

    def chunk(p, c, obs, noise, steps=steps, unroll=unroll):
        return sample_chunk(cfg, p, c, obs, None, noise=noise, steps=steps, unroll=unroll)

    reference, extra = None, {}
    if point["dtype"] != "float32":  # the float32 chunk of the same inputs, then everything cast
        with common.stage(stage_s, "reference"):
            reference = common.compile_fn(chunk, (params, cache, *sets[0]))[0](params, cache, *sets[0])
            params, cache, sets = jax.block_until_ready([cast_floats(t, point["dtype"]) for t in (params, cache, sets)])
    with common.stage(stage_s, "chunk_compile"):
        chunk_fn, compile_s = common.compile_fn(chunk, (params, cache, *sets[0]))
        handle = pruning.ReadLeavesJit(chunk).prune((params, cache), sets[0])  # what Sampler.sample_actions runs
        read_fn = handle.program.lower(handle.kept, *sets[0]).compile()
    if reference is not None:
        with common.stage(stage_s, "reference"):
            low = chunk_fn(params, cache, *sets[0]).astype(reference.dtype)
            extra["bf16_max_abs_diff"] = float(jax.numpy.max(jax.numpy.abs(low - reference)))
    chunk_args = [(params, cache, o, n) for o, n in sets]
    read_args = [(handle.kept, o, n) for o, n in sets]
    with common.stage(stage_s, "chunk_time"):
        total, full_t = common.time_interleaved([(read_fn, read_args), (chunk_fn, chunk_args)], calls)
    with common.stage(stage_s, "call"):
        call_t, pruned_t, read_t = (common.time_compiled(common.compile_fn(lambda *a: a[-1], args[0], **jit)[0], args, calls)
                                    for args, jit in ((chunk_args, {"keep_unused": True}),  # every leaf handed over
                                                      (chunk_args, {}),  # every leaf but the noise pruned
                                                      (read_args, {"keep_unused": True})))  # only the read leaves
    with common.stage(stage_s, "obs"):
        obs_fn, _ = common.compile_fn(lambda p, o: api.encode_obs(cfg, p, o), (params, sets[0][0]))
        obs_t = common.time_compiled(obs_fn, [(params, o) for o, _ in sets], calls)
        hs = jax.block_until_ready([obs_fn(params, o) for o, _ in sets])

    def flow(p, c, h, noise):
        return generate(cfg, p, c, h, noise.reshape(b, -1), steps=steps, unroll=unroll)[0]

    with common.stage(stage_s, "flow"):
        flow_fn, _ = common.compile_fn(flow, (params, cache, hs[0], sets[0][1]))
        flow_t = common.time_compiled(flow_fn, [(params, cache, h, n) for h, (_, n) in zip(hs, sets)], calls)
    if profile_dir is not None:
        with common.stage(stage_s, "profile"):
            extra["profile"] = _profile(read_fn, read_args, profile_dir / _point_name(point))  # median_ms's program
    with common.stage(stage_s, "cost"):
        cost = common.cost_of(chunk_fn) | common.launch_ops(chunk_fn)
        if not unroll:  # XLA's cost analysis counts a loop body once
            cost |= unrolled_cost(lambda k: common.compile_fn(functools.partial(chunk, steps=k, unroll=True),
                                                              (params, cache, *sets[0]))[0], steps)
    floor = common.floor_ms(cost["flops"], cost["bytes_accessed"], ceilings, point["dtype"])
    return {"bench": "latency", **point, "context_len": point["context_len"] if m.uses_support else 0,
            "online_context_len": online_context_len(cfg), "params": api.count_params(params),
            "median_ms": total["median_ms"], "p90_ms": total["p90_ms"], "min_ms": total["min_ms"], "calls": calls,
            "obs_ms": obs_t["median_ms"], "flow_ms": flow_t["median_ms"],
            "overhead_ms": total["median_ms"] - obs_t["median_ms"] - flow_t["median_ms"], "call_ms": call_t["median_ms"],
            "call_pruned_ms": pruned_t["median_ms"], "call_read_ms": read_t["median_ms"],
            "full_args_ms": full_t["median_ms"], "arg_leaves": len(jax.tree.leaves(chunk_args[0])),
            "read_leaves": len(jax.tree.leaves(read_args[0])),
            "support_ms": support_t["median_ms"], "compile_s": compile_s, "init_s": stage_s["init"],
            "params_reused": reused, "point_wall_s": time.perf_counter() - start, "stage_s": stage_s, **cost,
            "floor_ms": floor, "vs_floor": total["median_ms"] / floor if floor else None,
            "chunks_per_s": b / (total["median_ms"] * 1e-3), **extra}


def _profile(chunk_fn, chunk_args: list, log_dir: Path) -> dict:
    """trace_summary of 20 blocking chunk calls over the rotating argument sets ({"error": ...} if the
    trace fails)."""
    calls = itertools.count()

    def run():
        return jax.block_until_ready(chunk_fn(*chunk_args[next(calls) % len(chunk_args)]))

    return trace_summary.profile_or_error(run, 20, log_dir)


def _point_name(point: dict) -> str:
    return "_".join(f"{k}-{point[k]}" for k in sorted(point))


def markdown(result: dict) -> str:
    rows = ["| method | M | L | online | steps | unroll | fold | text | dtype | batch | obs | median ms | all-leaves ms | p90 ms | obs ms | "
            "flow ms | overhead ms | call ms | support ms | chunks/s | peak MiB | vs floor | loop ops |",
            "| --- | ---: | ---: | ---: | ---: | --- | --- | --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
            "---: | ---: | ---: | ---: | ---: |"]
    for r in result["records"]:
        if "error" in r:
            rows.append(f"| {r['method']} | {r['num_prototypes']} | {r['context_len']} | - | {r['ode_steps']} | "
                        f"{r['unroll']} | {r['fold']} | {r['text']} | {r['dtype']} | {r['batch']} | {r['obs']} | "
                        f"{r['error'][:60]} |" + " |" * 11)
            continue
        mem = f"{r['peak_mem_bytes'] / 2**20:.0f}" if r["peak_mem_bytes"] else "-"
        vs = f"{r['vs_floor']:.1f}" if r["vs_floor"] else "-"
        loop = "-" if r["loop_ops"] is None else f"{r['loop_ops']} x {r['loop_trips']}"
        rows.append(f"| {r['method']} | {r['num_prototypes']} | {r['context_len']} | {r['online_context_len']} | "
                    f"{r['ode_steps']} | {r['unroll']} | {r['fold']} | {r['text']} | {r['dtype']} | {r['batch']} | "
                    f"{r['obs']} | {r['median_ms']:.3f} | {r['full_args_ms']:.3f} | "
                    f"{r['p90_ms']:.3f} | {r['obs_ms']:.3f} | {r['flow_ms']:.3f} | {r['overhead_ms']:.3f} | {r['call_ms']:.3f} | "
                    f"{r['support_ms']:.2f} | {r['chunks_per_s']:,.0f} | {mem} | {vs} | {loop} |")
    c = result["ceilings"]
    head = (f"Device: {result['device']} ({result['platform']}), jax {result['jax']}, commit "
            f"{result['git_commit'][:12]}; measured ceilings: fp32 matmul {c['matmul_float32_flops_per_s'] / 1e12:.1f} "
            f"TFLOP/s, bf16 {c['matmul_bfloat16_flops_per_s'] / 1e12:.1f} TFLOP/s, copy "
            f"{c['copy_bytes_per_s'] / 1e9:.0f} GB/s")
    return head + "\n\n" + "\n".join(rows)


def parse_points(text: str) -> list[dict]:
    """--points: a JSON list of changes to DEFAULT, e.g. '[{}, {"dtype": "bfloat16"}]'."""
    try:
        changes = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--points={text!r}: not JSON ({e}); expected a list of objects") from None
    if not isinstance(changes, list) or not all(isinstance(c, dict) for c in changes):
        raise ValueError(f"--points={text!r}: expected a JSON list of objects")
    for c in changes:
        unknown = sorted(set(c) - set(DEFAULT))
        if unknown:
            raise ValueError(f"--points: unknown field(s) {unknown}; expected some of {sorted(DEFAULT)}")
    return [DEFAULT | c for c in changes]


def run(grid_name: str, calls: int, methods=None, budget_s: float | None = None, points=None,
        emit=lambda result: None, profile_dir: Path | None = None) -> dict:
    """Measure the grid's points (or the given points) in order; with budget_s, stop starting new points
    after that many seconds (the grid is ordered by priority) and list the skipped ones.
    emit(result so far) after every record; profile_dir: each point's chunk traced there (`measure`)."""
    start = time.perf_counter()
    ceilings = common.measure_ceilings()
    header = common.run_header("latency", ceilings=ceilings, grid=grid_name if points is None else "points",
                               xla_flags=os.environ.get("XLA_FLAGS", ""))
    records, skipped = [], []
    for point in points if points is not None else grid(grid_name):
        if methods and point["method"] not in methods:
            continue
        if budget_s is not None and time.perf_counter() - start > budget_s:
            skipped.append(point)
            continue
        try:
            rec = measure(point, calls, ceilings, **({"profile_dir": profile_dir} if profile_dir else {}))
        except Exception as e:  # noqa: BLE001 - e.g. out of memory at one size: record it, go on
            rec = {"bench": "latency", **point, "error": common.error_text(e)}
        records.append(rec)
        emit(header | {"records": records, "skipped": skipped})
        print(json.dumps({k: rec[k] for k in rec if k in ("method", "num_prototypes", "context_len", "ode_steps",
                                                             "batch", "obs", "unroll", "text", "dtype", "median_ms",
                                                             "bf16_max_abs_diff", "error")}),
              flush=True)
    return header | {"records": records, "skipped": skipped}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tpflow-jax bench latency", description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", choices=("full", "quick", "headline"), default=None,
                   help="configurations (default: full on a GPU, quick on a CPU)")
    p.add_argument("--calls", type=int, default=None, help="timed calls per configuration (default 200 GPU, 30 CPU)")
    p.add_argument("--methods", default=None, help="comma-separated subset of " + ",".join(METHODS))
    p.add_argument("--points", default=None, help='instead of --grid: a JSON list of changes to the default point, '
                   'e.g. \'[{}, {"dtype": "bfloat16"}]\'')
    p.add_argument("--budget-s", type=float, default=None, help="start no new configuration after this many seconds")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="also trace 20 chunk calls per configuration under DIR; each record gets a \"profile\" "
                        "summary (kernels per chunk, device busy time and fraction, the top kernels)")
    args = p.parse_args(argv)
    gpu = jax.devices()[0].platform == "gpu"
    calls = args.calls or (200 if gpu else 30)
    if calls < 1:
        p.error(f"--calls={calls}: expected >= 1")
    methods = [m for m in (args.methods or "").split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        p.error(f"--methods: unknown {bad}; expected a subset of {list(METHODS)}")
    try:
        points = parse_points(args.points) if args.points is not None else None
    except ValueError as e:
        p.error(str(e))
    out = args.out or common.default_out("latency", jax.devices()[0].device_kind)
    result = run(args.grid or ("full" if gpu else "quick"), calls, methods, args.budget_s, points,
                 emit=lambda partial: common.write_result(out, partial, complete=False), profile_dir=args.profile)
    common.write_result(out, result)
    print(markdown(result))
    if result["skipped"]:
        print(f"\nskipped (over --budget-s): {len(result['skipped'])} configurations")
    print(f"\nwrote {out}")
    return 0
