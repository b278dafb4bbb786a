"""Velocity blocks at small batch: XLA's program of the Flax block against five fused Pallas kernels per block.

    python bench/fused_block.py [--batch 1] [--dtypes float32,bfloat16] [--blocks 6] [--steps 8] [--calls 200]
                                [--block-n 8,16,32,64] [--profile DIR] [--out FILE]

The chain of one chunk's velocity blocks (`--blocks` blocks x `--steps` ODE steps, in a fori_loop over the steps)
of TP-Flow's gated block with a folded one-task context (`VelocityBlock.fold_kv`), at the paper's sizes by default
(d = 512, 8 heads, M = 6 keys, MLP ratio 4), random weights. Variants: `xla` (the Flax block, what the sampler runs)
and `fused` (`tpflow_jax.model.fused_block`: each product one Pallas kernel with its LayerNorm / AdaLN before
and its bias / GELU / gated residual after). Per dtype: each output's largest difference from the `xla` one, all
compiled once and timed in alternation (median and p90 of `--calls` warm calls; one fused record per `--block-n`),
and with --profile each traced (kernels per call, device busy fraction). Only the GPU runs the Pallas kernels
compiled; elsewhere they run in Pallas' interpreter (`"interpret": true`), which checks the numbers, not the speed.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from tpflow_jax.benchmarks import common  # noqa: E402
from tpflow_jax.benchmarks.trace_summary import profile_or_error  # noqa: E402
from tpflow_jax.model.fused_block import fused_block, pack_block  # noqa: E402
from tpflow_jax.model.velocity import VelocityBlock  # noqa: E402


def random_blocks(dim: int, heads: int, keys: int, mlp_ratio: int, blocks: int, seed: int = 0) -> tuple:
    """(module, [(params, folded)] per block): Flax-initialised weights plus N(0, 0.05^2) noise on every leaf
    (so the zero-initialised modulation output is exercised too), each block with its own random keys/values."""
    module = VelocityBlock(dim, heads, mlp_ratio, "gated_adaln")
    y = jnp.zeros((1, dim))
    out = []
    for key in jax.random.split(jax.random.PRNGKey(seed), blocks):
        k_init, k_noise, k_kv = jax.random.split(key, 3)
        kv = tuple(jax.random.normal(k, (keys, heads, dim // heads)) for k in jax.random.split(k_kv))
        params = module.init(k_init, y, kv, None)["params"]
        leaves, tree = jax.tree.flatten(params)
        noise = jax.random.split(k_noise, len(leaves))
        params = jax.tree.unflatten(tree, [x + 0.05 * jax.random.normal(k, x.shape) for k, x in zip(noise, leaves)])
        out.append((params, module.apply({"params": params}, kv, method=VelocityBlock.fold_kv)))
    return module, out


def measure(args, dtype: str, interpret: bool) -> list[dict]:
    module, blocks = random_blocks(args.dim, args.heads, args.keys, args.mlp_ratio, args.blocks)
    cast = lambda tree: jax.tree.map(lambda x: x.astype(dtype), tree)  # noqa: E731
    y = cast(jax.random.normal(jax.random.PRNGKey(1), (args.batch, args.dim)))
    weights = {"xla": [cast(b) for b in blocks],
               "fused": [(params, pack_block(folded)) for params, folded in map(cast, blocks)]}
    variants = [("xla", None)] + [("fused", n) for n in args.block_n]
    compiled, outs, records = [], [], []
    failed = []
    for v, block_n in variants:
        rec = {"bench": "fused_block", "variant": v, "block_n": block_n, "dtype": dtype, "batch": args.batch,
               "dim": args.dim, "heads": args.heads, "keys": args.keys, "blocks": args.blocks, "steps": args.steps,
               "interpret": interpret and v == "fused"}
        try:
            exe, compile_s = common.compile_fn(_chain(v, module, args.steps, block_n, interpret), (weights[v], y))
            out = jax.block_until_ready(exe(weights[v], y)).astype(jnp.float32)
        except Exception as e:  # noqa: BLE001 - a variant that does not compile is a result, not the end of the run
            if v == "xla":
                raise
            failed.append(rec | {"error": common.error_text(e)})
            print(f"  {v} block_n={block_n} {dtype}: {failed[-1]['error']}", file=sys.stderr)
            continue
        compiled.append((exe, [(weights[v], y)]))
        outs.append(out)
        records.append(rec | {"compile_s": round(compile_s, 3)})
    scale = float(jnp.abs(outs[0]).max())
    for rec, t, out, (exe, arg_sets) in zip(records, common.time_interleaved(compiled, args.calls), outs, compiled):
        rec.update(t, max_abs_diff=float(jnp.abs(out - outs[0]).max()), output_max_abs=scale)
        if args.profile:
            rec["profile"] = profile_or_error(lambda exe=exe, a=arg_sets[0]: exe(*a), 20, Path(args.profile) /
                                              f"{rec['variant']}_bn{rec['block_n']}_{dtype}_b{args.batch}")
    return records + failed


def _chain(variant: str, module, steps: int, block_n: int | None, interpret: bool):
    """run(weights, y): `steps` passes of y (B, d) through every block's weights (a fori_loop over the steps)."""
    def one(w, y):
        if variant == "xla":
            return module.apply({"params": w[0]}, y, w[1], None)[0]
        return fused_block(*w, y, None, block_n=block_n, interpret=interpret)[0]

    def run(weights, y):
        def step(_, y):
            for w in weights:
                y = one(w, y)
            return y
        return jax.lax.fori_loop(0, steps, step, y)

    return run


def markdown(result: dict) -> str:
    rows = ["| variant | block_n | dtype | batch | median ms | p90 ms | kernels / call | busy | max abs diff (of max abs) | compile s |",
            "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in result["records"]:
        if "error" in r:
            rows.append(f"| {r['variant']} | {r['block_n'] or '-'} | {r['dtype']} | {r['batch']} | {r['error'][:80]} |"
                        + " |" * 5)
            continue
        prof = r.get("profile") or {}
        kernels = f"{prof['kernels_per_call']:.0f}" if "kernels_per_call" in prof else "-"
        busy = f"{prof['busy_fraction']:.2f}" if "busy_fraction" in prof else "-"
        rows.append(f"| {r['variant']}{' (interpreted)' if r['interpret'] else ''} | {r['block_n'] or '-'} | "
                    f"{r['dtype']} | {r['batch']} | "
                    f"{r['median_ms']:.3f} | {r['p90_ms']:.3f} | {kernels} | {busy} | {r['max_abs_diff']:.2e} "
                    f"({r['output_max_abs']:.3g}) | "
                    f"{r['compile_s']:.1f} |")
    return "\n".join(rows)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--dtypes", type=lambda s: s.split(","), default=["float32", "bfloat16"])
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--keys", type=int, default=6, help="context tokens (M prototypes)")
    p.add_argument("--mlp-ratio", type=int, default=4)
    p.add_argument("--blocks", type=int, default=6)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--block-n", type=lambda t: [int(x) for x in t.split(",")], default=[32],
                   help="output columns per kernel program of the fused variant, one record each (powers of two)")
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--profile", default=None, help="trace each variant into this directory")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    for name in ("batch", "dim", "heads", "keys", "mlp_ratio", "blocks", "steps", "calls"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: expected an int >= 1")
    if any(n < 8 or n & (n - 1) for n in args.block_n):
        p.error(f"--block-n={','.join(map(str, args.block_n))}: expected powers of two >= 8")
    bad = [d for d in args.dtypes if d not in ("float32", "bfloat16")]
    if bad:
        p.error(f"--dtypes={','.join(args.dtypes)}: expected float32 and/or bfloat16, got {bad}")
    if args.dim % args.heads:
        p.error(f"--dim={args.dim} must be a multiple of --heads={args.heads}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    interpret = jax.devices()[0].platform != "gpu"
    header = common.run_header("fused_block")
    out = args.out or common.default_out("fused_block", header["device"])
    result = header | {"records": []}
    for dtype in args.dtypes:
        result["records"] += measure(args, dtype, interpret)
        common.write_result(out, result, complete=False)
    common.write_result(out, result)
    print(f"Device: {header['device']} ({header['platform']}), jax {header['jax']}, commit {header['git_commit'][:12]}"
          f"{'; Pallas kernels interpreted: their times mean nothing' if interpret else ''}")
    print(markdown(result))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
