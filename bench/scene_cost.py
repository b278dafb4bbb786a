"""What a smaller scene would save per MJX physics step: the task-suite scene against a copy without some bodies.

    python bench/scene_cost.py [--drop bottle,marker,...] [--batch 128] [--out FILE]

The copy is built with MuJoCo's MjSpec: the named bodies (with their children) are deleted, and so is every
contact pair that names one of their geoms. For both models: nv, contact pairs, MJX's contact slots and
constraint rows, XLA's cost analysis (flops, bytes) of one `jit(vmap(mjx.step))` over `batch` episodes
from the models' default state, and its wall time on this device (median of 5 warm calls on that state). XLA counts a
loop body (the solver's iterations) once, so the flops and bytes compare the two scenes, not absolute cost.
The default drop list leaves the arm, the two cubes, the trays and the marks: the pick-and-place family.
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
from envs.scene import SCENE  # noqa: E402
from tpflow_jax.benchmarks import common  # noqa: E402

OTHER_FAMILIES = "bottle,marker,lid,headphones,cup,holder_a,holder_b,canister,paper_box,book,book_cover,stapler,stapler_arm"


def without_bodies(xml_path: str, names: set[str]) -> mujoco.MjModel:
    """The scene compiled without the named bodies and the contact pairs of their geoms (KeyError on an unknown name)."""
    spec = mujoco.MjSpec.from_file(xml_path)
    bodies = {b.name: b for b in spec.bodies}
    unknown = names - bodies.keys()
    if unknown:
        raise KeyError(f"--drop: no body {sorted(unknown)} in {xml_path}; bodies: {sorted(bodies)}")
    geoms: set[str] = set()

    def collect(body):
        geoms.update(g.name for g in body.geoms)
        for child in body.bodies:
            collect(child)

    for name in names:
        collect(bodies[name])
        spec.delete(bodies[name])
    for pair in list(spec.pairs):
        if pair.geomname1 in geoms or pair.geomname2 in geoms:
            spec.delete(pair)
    return spec.compile()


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
    ap.add_argument("--drop", default=OTHER_FAMILIES, help="bodies to delete, separated by commas")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    names = {n.strip() for n in args.drop.split(",") if n.strip()}
    try:
        small = without_bodies(SCENE.xml_path, names)
    except KeyError as e:
        ap.error(str(e.args[0]))
    records = {"scene": step_cost(SCENE.model, args.batch), "without": step_cost(small, args.batch)}
    print("| model | nv | pairs | contact slots | constraint rows | MFLOP / episode | MB / episode | median ms |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in records.items():
        print(f"| {name} | {r['nv']} | {r['pairs']} | {r['contact_slots']} | {r['constraint_rows']} | "
              f"{r['flops'] / args.batch / 1e6:.2f} | {r['bytes_accessed'] / args.batch / 1e6:.2f} | {r['median_ms']:.1f} |")
    if args.out:
        common.write_result(args.out, common.run_header("scene_cost", drop=sorted(names), batch=args.batch) | records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
