"""Where a compiled call's device time goes: run it under `jax.profiler.trace` and summarise the trace.

    summary = profile_call(run, calls, log_dir)   # run(): one call, returning its output

From the Perfetto trace the profiler writes: the events on the device's streams (GPU: the "Stream" lines
of the processes "/device:GPU:N"; CPU: XLA's compute threads), per call: how many kernels ran, their summed time,
the busy time (the union of their intervals), the window from the first kernel's start to the
last one's end, the busy fraction of that window (launch gaps and host waits are the rest), and
the kernels with the most time, and the matmul / convolution kernels' share (cuBLAS, cuDNN, CUTLASS and
XLA's Triton GEMM fusions, by name). A launch-bound call has many short kernels and a low busy fraction;
a compute-bound one a few long matmuls and a busy fraction near 1.

While a profiler session is active, XLA's GPU runtime runs its command buffers (CUDA graphs) op by op, unless
XLA_FLAGS has --xla_enable_command_buffers_during_profiling=true (XLA's command_buffer_thunk.cc; upstream
documents the flag, a jaxlib may predate it). So a traced call's gaps and busy fraction describe op-by-op
launches, which an untraced call may not pay; its kernels' own times carry over. Each summary says which
(`command_buffers_traced`).
"""
from __future__ import annotations

import collections
import gzip
import json
import os
import re
from pathlib import Path

import jax

TOP = 12  # kernels listed by total time
_CPU_COMPUTE_THREADS = ("XLAPjRtCpuClient", "XLAEigen")
# GPU kernel names of matrix products and convolutions: library kernels and XLA's GEMM fusions
MATMUL_KERNEL = re.compile(r"gemm|xmma|cutlass|cublas|cudnn|wgrad|dgrad|fprop", re.IGNORECASE)


def profile_call(run, calls: int, log_dir: str | Path) -> dict:
    """Trace `calls` calls of run() into log_dir, blocking on the last one's result (so dispatch may run
    ahead, as in a training loop), and summarise them (`summarise`)."""
    with jax.profiler.trace(str(log_dir), create_perfetto_trace=True):
        for _ in range(calls):
            out = run()
        jax.block_until_ready(out)
    traces = sorted(Path(log_dir).glob("plugins/profile/*/perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not traces:
        raise FileNotFoundError(f"log_dir={log_dir}: the profiler wrote no perfetto_trace.json.gz")
    with gzip.open(traces[-1], "rt") as f:
        return summarise(json.load(f), calls) | {"trace": str(traces[-1]),
                                                 "command_buffers_traced": command_buffers_traced()}


def command_buffers_traced() -> bool:
    """Whether XLA keeps its command buffers (CUDA graphs) while tracing: the flag is in XLA_FLAGS and true."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    return any(f in ("--xla_enable_command_buffers_during_profiling", "--xla_enable_command_buffers_during_profiling=true")
               for f in flags)


def profile_or_error(run, calls: int, log_dir: str | Path) -> dict:
    """`profile_call`, or {"error": ...} when tracing fails, so that a bench's record keeps its timing."""
    from tpflow_jax.benchmarks.common import error_text

    try:
        return profile_call(run, calls, log_dir)
    except Exception as e:  # noqa: BLE001
        return {"error": error_text(e)}


def device_events(trace: dict) -> tuple[list[dict], list[str]]:
    """(the complete ("X") events of the device's streams, the names of the lines they come from).
    GPU: the "Stream ..." lines of the "/device:GPU:N" processes (the kernels; the profiler's derived lines
    such as "XLA Modules" or "XLA Ops" span the same time again), every line of those processes if none is
    named so. CPU: XLA's compute threads (there the events are thunks, not kernels)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    complete = [e for e in events if e.get("ph") == "X" and "dur" in e]
    gpus = {pid for pid, name in procs.items() if name.startswith("/device:GPU")}
    if gpus:
        on_gpu = [e for e in complete if e["pid"] in gpus]
        streams = [e for e in on_gpu if threads.get((e["pid"], e["tid"]), "").startswith("Stream")]
        chosen = streams or on_gpu
    else:
        chosen = [e for e in complete if any(t in threads.get((e["pid"], e["tid"]), "") for t in _CPU_COMPUTE_THREADS)]
    lines = sorted({f"{procs.get(e['pid'], e['pid'])}/{threads.get((e['pid'], e['tid']), e['tid'])}" for e in chosen})
    return chosen, lines


def summarise(trace: dict, calls: int) -> dict:
    """Per call: kernels, kernel_ms (summed), busy_ms (union), window_ms, busy_fraction, the matmul kernels
    (MATMUL_KERNEL) and their summed ms; top kernels by time."""
    events, lines = device_events(trace)
    if not events:
        return {"kernels_per_call": 0, "kernel_ms_per_call": 0.0, "busy_ms_per_call": 0.0, "window_ms_per_call": 0.0,
                "busy_fraction": None, "matmul_kernels_per_call": 0, "matmul_ms_per_call": 0.0, "top": [], "lines": []}
    spans = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in events)  # microseconds
    busy, end = 0.0, spans[0][0]
    for start, stop in spans:
        busy += max(0.0, stop - max(start, end))
        end = max(end, stop)
    window = end - spans[0][0]
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += float(e["dur"])
    top = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:TOP]
    matmul = [(c, t) for n, (c, t) in by_name.items() if MATMUL_KERNEL.search(n)]
    return {"kernels_per_call": len(events) / calls,
            "kernel_ms_per_call": sum(float(e["dur"]) for e in events) / calls / 1e3,
            "busy_ms_per_call": busy / calls / 1e3, "window_ms_per_call": window / calls / 1e3,
            "busy_fraction": busy / window if window else None,
            "matmul_kernels_per_call": sum(c for c, _ in matmul) / calls,
            "matmul_ms_per_call": sum(t for _, t in matmul) / calls / 1e3,
            "top": [{"name": n, "count_per_call": c / calls, "ms_per_call": t / calls / 1e3} for n, (c, t) in top],
            "lines": lines}
