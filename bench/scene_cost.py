"""What a smaller scene saves per MJX physics step: the task-suite scene against `Scene(keep=...)`.

    python bench/scene_cost.py [--keep cube_a,cube_b,...] [--batch 128] [--out FILE]

The copy is the simulator's own (envs/scene.py, what `EnvConfig(scene_tasks=...)` runs): the objects and fixtures
not kept lose their geoms, joints and contact pairs. For both models: nv, contact pairs, MJX's contact slots and
constraint rows, XLA's cost analysis (flops, bytes) of one `jit(vmap(mjx.step))` over `batch` episodes
from the models' default state, and its wall time on this device (median of 5 warm calls on that state). XLA counts a
loop body (the solver's iterations) once, so the flops and bytes compare the two scenes, not absolute cost.
The default keeps the two cubes, the trays and the marks: the pick-and-place family.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from envs.mjx_import import mjx  # noqa: E402
from envs.scene import SCENE, Scene  # noqa: E402
from tpflow_jax.benchmarks import common  # noqa: E402

PICK_AND_PLACE = "cube_a,cube_b,tray_a,tray_b,mark_a,mark_b"


def step_cost(model: mujoco.MjModel, batch: int) -> dict:
    """Sizes, XLA cost and wall time of one batched mjx.step of the model."""
    mx, data = mjx.put_model(model), mjx.make_data(model)
    impl = getattr(data, "_impl", data)
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), data)
    compiled = jax.jit(jax.vmap(lambda d: mjx.step(mx, d))).lower(batched).compile()
    times = common.wall_times(compiled, (batched,), 5)
    return {"nv": int(model.nv), "pairs": int(model.npair), "contact_slots": int(impl.contact.dist.shape[0]),
            "constraint_rows": int(impl.efc_J.shape[0]), **common.cost_of(compiled),
            "median_ms": 1e3 * statistics.median(times)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keep", default=PICK_AND_PLACE, help="objects and fixtures to keep, separated by commas")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    names = {n.strip() for n in args.keep.split(",") if n.strip()}
    try:
        small = Scene(SCENE.xml_path, keep=frozenset(names))
    except ValueError as e:
        ap.error(f"--keep: {e}")
    records = {"scene": step_cost(SCENE.model, args.batch), "kept": step_cost(small.model, args.batch)}
    print("| model | nv | pairs | contact slots | constraint rows | MFLOP / episode | MB / episode | median ms |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in records.items():
        print(f"| {name} | {r['nv']} | {r['pairs']} | {r['contact_slots']} | {r['constraint_rows']} | "
              f"{r['flops'] / args.batch / 1e6:.2f} | {r['bytes_accessed'] / args.batch / 1e6:.2f} | {r['median_ms']:.1f} |")
    if args.out:
        common.write_result(args.out, common.run_header("scene_cost", keep=sorted(names), batch=args.batch) | records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
