"""What every benchmark shares: the run header (device, versions, commit, command), warm timing of a
compiled call with median / p90, XLA's cost and memory analysis, the card's measured ceilings, and
the results file (rewritten after every record, so a run cut short by its timeout keeps what finished).

Timing: compile (trace + lower + compile) is measured separately; then `warmup` calls; then `calls`
timed calls, each `block_until_ready` with a host clock around it, rotating over the argument sets
given (so repeated calls do not just re-read one cached buffer). Median and p90 in ms.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tpflow_jax.benchmarks.provenance import REPO, git_commit  # noqa: F401 (re-exported)


def package_version(pkg: str) -> str | None:
    try:
        return version(pkg)
    except PackageNotFoundError:
        return None


def run_header(bench: str, **extra) -> dict:
    """Device, versions, git commit and command line of this process."""
    dev = jax.devices()[0]
    return {"bench": bench, "device": dev.device_kind, "platform": dev.platform, "device_count": jax.device_count(),
            "jax": jax.__version__, "jaxlib": package_version("jaxlib"), "flax": package_version("flax"),
            "python": sys.version.split()[0], "cpu_count": os.cpu_count(),
            "cpu_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "git_commit": git_commit(),
            "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]), **extra}


def default_out(bench: str, device: str) -> Path:
    """bench/results/<bench>_<device>.json: a bench's results file when --out is not given."""
    return REPO / "bench" / "results" / f"{bench}_{re.sub(r'[^A-Za-z0-9.]+', '_', device)}.json"


def write_result(path: Path, result: dict, complete: bool = True) -> None:
    """Atomically (re)write a bench's JSON with `"complete": complete`. Benches call it with
    complete=False after every record and once more at the end, so a run stopped by its timeout leaves
    the records that finished, marked incomplete."""
    from tpflow_jax.io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(result | {"complete": complete}, indent=2) + "\n")


def error_text(e: Exception) -> str:
    """"Type: first line of the message" (at most 200 characters): what a bench records for a configuration
    that failed (an empty message gives just the type)."""
    return f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:200]}"


def compile_fn(fn, args, **jit_options) -> tuple[object, float]:
    """(compiled executable of jit(fn, **jit_options) at args, compile seconds)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn, **jit_options).lower(*args).compile()
    return compiled, time.perf_counter() - t0


@contextlib.contextmanager
def stage(times: dict, name: str):
    """Adds the wall seconds of the `with` block to times[name] (end the block on a result it waited for)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        times[name] = times.get(name, 0.0) + time.perf_counter() - t0


def time_compiled(compiled, arg_sets: list, calls: int, warmup: int = 10) -> dict:
    """Warm timing of `compiled` rotating over arg_sets: {"median_ms", "p90_ms", "min_ms", "calls"}."""
    return time_interleaved([(compiled, arg_sets)], calls, warmup)[0]


def time_interleaved(variants: list, calls: int, warmup: int = 10) -> list[dict]:
    """time_compiled of several (compiled, arg_sets) variants whose calls alternate (A B A B ...), so a
    drift of the machine during the run weighs on every variant alike: one dict per variant."""
    for i in range(warmup):
        for compiled, arg_sets in variants:
            jax.block_until_ready(compiled(*arg_sets[i % len(arg_sets)]))
    times = np.zeros((len(variants), calls))
    for i in range(calls):
        for v, (compiled, arg_sets) in enumerate(variants):
            args = arg_sets[i % len(arg_sets)]
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times[v, i] = time.perf_counter() - t0
    return [{"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "min_ms": float(ms.min()),
             "calls": calls} for ms in times * 1e3]


def wall_times(compiled, args, repeats: int) -> list[float]:
    """Seconds of `repeats` warm calls after one warm-up call (long-running calls)."""
    jax.block_until_ready(compiled(*args))
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t0)
    return walls


def cost_of(compiled) -> dict:
    """XLA's estimate for one call: flops, bytes accessed, and memory (arguments + outputs + temporaries)."""
    out = {"flops": None, "bytes_accessed": None, "peak_mem_bytes": None}
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        out["flops"] = float(cost.get("flops", 0.0)) or None
        out["bytes_accessed"] = float(cost.get("bytes accessed", 0.0)) or None
    except Exception:  # noqa: BLE001 - cost analysis is optional on some backends
        pass
    try:
        mem = compiled.memory_analysis()
        out["peak_mem_bytes"] = int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
                                    - getattr(mem, "alias_size_in_bytes", 0))
    except Exception:  # noqa: BLE001
        pass
    return out


_TRIVIAL_OPS = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
_INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%?[\w.\-]+ = .*?\s([a-z][\w\-]*)\(")


def _hlo_computations(text: str) -> dict[str, list[str]]:
    """Instruction lines of each computation of an HLO module's text, the entry computation as "ENTRY"."""
    comps, lines = {}, None
    for line in text.splitlines():
        head = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line) if lines is None else None
        if head:
            lines = comps.setdefault("ENTRY" if head.group(1) else head.group(2), [])
        elif line.startswith("}"):
            lines = None
        elif lines is not None:
            lines.append(line)
    return comps


def launch_ops(compiled) -> dict:
    """Non-trivial instructions of a compiled call's optimised HLO: {"entry_ops": of the entry computation,
    "loop_ops": of the body of the first while loop found in any computation (None without one),
    "loop_trips": its known trip count}. On a GPU each is about one kernel launch."""
    out = {"entry_ops": None, "loop_ops": None, "loop_trips": None}
    try:
        comps = _hlo_computations(compiled.as_text())
    except Exception:  # noqa: BLE001 - optional, like the cost analysis
        return out

    def count(lines):
        return sum(1 for m in map(_INSTRUCTION.match, lines) if m and m.group(1) not in _TRIVIAL_OPS)

    out["entry_ops"] = count(comps.get("ENTRY", []))
    for line in (line for lines in comps.values() for line in lines):
        body = re.search(r"\swhile\(.*\bbody=%?([\w.\-]+)", line)
        if body and body.group(1) in comps:
            trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            out["loop_ops"], out["loop_trips"] = count(comps[body.group(1)]), int(trips.group(1)) if trips else None
            break
    return out


def measure_ceilings(matmul_n: int = 8192, copy_mib: int = 1024, calls: int = 20) -> dict:
    """The card's measured float32 / bfloat16 matmul rates (default precision, as the model runs) [FLOP/s]
    and device copy bandwidth (bytes read + written) [B/s]; smaller sizes on a CPU."""
    if jax.devices()[0].platform == "cpu":
        matmul_n, copy_mib, calls = 1024, 64, 5
    out = {}
    for dtype in ("float32", "bfloat16"):
        keys = jax.random.split(jax.random.PRNGKey(0), 4)
        mats = [jax.random.normal(k, (matmul_n, matmul_n), dtype) for k in keys]
        compiled, _ = compile_fn(lambda a, b: a @ b, (mats[0], mats[1]))
        t = time_compiled(compiled, [(mats[0], mats[1]), (mats[2], mats[3])], calls, warmup=3)
        out[f"matmul_{dtype}_flops_per_s"] = 2.0 * matmul_n**3 / (t["median_ms"] * 1e-3)
    n = copy_mib * 2**20 // 4
    xs = [jax.random.normal(k, (n,), jnp.float32) for k in jax.random.split(jax.random.PRNGKey(1), 2)]
    compiled, _ = compile_fn(lambda x: x * 1.000001, (xs[0],))
    t = time_compiled(compiled, [(xs[0],), (xs[1],)], calls, warmup=3)
    out["copy_bytes_per_s"] = 2.0 * n * 4 / (t["median_ms"] * 1e-3)
    out["matmul_n"], out["copy_mib"] = matmul_n, copy_mib
    return out


def floor_ms(flops: float | None, bytes_accessed: float | None, ceilings: dict, dtype: str = "float32") -> float | None:
    """max(flops / matmul rate, bytes / copy bandwidth) in ms: no version of the call runs much faster."""
    if not flops or not bytes_accessed:
        return None
    return 1e3 * max(flops / ceilings[f"matmul_{dtype}_flops_per_s"], bytes_accessed / ceilings["copy_bytes_per_s"])

