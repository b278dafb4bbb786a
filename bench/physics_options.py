"""Scripted-expert success with the scene's physics options changed: which cheaper settings keep the grasps.

    python bench/physics_options.py --option timestep=0.01 [--option cone=elliptic ...] [--tasks LIST]
                                    [--episodes 16] [--backend host] [--out FILE]

Each `--option KEY=VALUE` sets that attribute of the `<option>` element of envs/so101/tabletop.xml in a
copy of envs/so101/ (a temporary directory; the repository's scene is not touched). The control rate
stays 10 Hz, so the physics substeps per control step follow the time step (20 at 5 ms, 10 at 10 ms).
The full expert, and one language-only episode per task, then run through `envs.demos.check_experts`
on the chosen backend. A physics step's cost on MJX scales with the substeps, the solver iterations
and the constraint rows (elliptic cones: 3 rows per condim-3 contact against 4 pyramidal), so a
setting that keeps every expert at its success rate is a throughput lever (bench/RESULTS.md).
One variant per process: the scene's model is loaded once per process.
"""
from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# grasp, insertion, compound-object, pour, press and hinge tasks: the contacts a cheaper step must keep
DEFAULT_TASKS = ("lift_red_cube_left,tray_red_cube_a,marker_into_holder_a,cover_canister_00,headphones_into_box_left,"
                 "pour_bottle_into_cup_left,press_stapler_06cm,close_book_left")


def parse_options(items: list[str]) -> dict[str, str]:
    """["timestep=0.01", ...] -> {"timestep": "0.01"}; ValueError naming a malformed item."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not re.fullmatch(r"[a-z_]+", key) or not value or '"' in value:
            raise ValueError(f"--option: {item!r}; expected KEY=VALUE with KEY an <option> attribute (e.g. timestep=0.01)")
        options[key] = value
    return options


def with_options(xml: str, options: dict[str, str]) -> str:
    """tabletop.xml's text with the given attributes of its <option> element set (replaced or added)."""
    match = re.search(r"<option\b([^>]*?)/>", xml)
    if match is None:
        raise ValueError("envs/so101/tabletop.xml: no <option .../> element")
    attrs = dict(re.findall(r'(\w+)="([^"]*)"', match.group(1))) | options
    element = "<option " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"
    return xml[:match.start()] + element + xml[match.end():]


def variant_scene(options: dict[str, str], directory: Path) -> Path:
    """A copy of envs/so101/ under directory with tabletop.xml's <option> changed -> its tabletop.xml."""
    scene_dir = directory / "so101"
    shutil.copytree(REPO / "envs" / "so101", scene_dir)
    xml_path = scene_dir / "tabletop.xml"
    xml_path.write_text(with_options(xml_path.read_text(), options))
    return xml_path


def use_scene(xml_path: Path) -> None:
    """Point envs.scene.SCENE at another scene file; only before anything has loaded its model."""
    from envs import scene

    if "model" in vars(scene.SCENE):
        raise RuntimeError("envs.scene.SCENE's model is already loaded: the variant must be set first")
    object.__setattr__(scene.SCENE, "xml_path", str(xml_path))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--option", action="append", default=[], help="KEY=VALUE of the scene's <option> (repeatable)")
    ap.add_argument("--tasks", default=DEFAULT_TASKS, help="a suite name or task names separated by commas")
    ap.add_argument("--episodes", type=int, default=16, help="full-expert episodes per task")
    ap.add_argument("--backend", choices=("host", "mjx"), default="host")
    ap.add_argument("--out", type=Path, help="results JSON (written atomically)")
    args = ap.parse_args(argv)
    try:
        options = parse_options(args.option)
    except ValueError as e:
        ap.error(str(e))

    from tpflow_jax.benchmarks import common

    with tempfile.TemporaryDirectory(prefix="tpflow_physics_") as tmp:
        xml_path = variant_scene(options, Path(tmp))
        use_scene(xml_path)
        from envs.demos import check_experts
        from envs.scene import SCENE
        from envs.sim import EnvConfig

        opt, substeps = SCENE.model.opt, EnvConfig().substeps
        element = re.search(r"<option\b[^>]*/>", xml_path.read_text()).group(0)
        print(f"{element}  ({substeps} substeps per control step)", flush=True)
        start = time.perf_counter()
        result = check_experts(args.tasks, episodes=args.episodes, backend=args.backend, language_only_episodes=1,
                               progress=False)
        wall = time.perf_counter() - start
    rows = {name: {"expert_sr": r["expert_sr"], "expert_faults": r["expert_faults"], "episodes": r["episodes"]}
            for name, r in result["tasks"].items()}
    print("| task | expert SR | episodes with a fault |\n| --- | ---: | ---: |")
    for name, r in rows.items():
        print(f"| {name} | {100 * r['expert_sr']:.1f} % | {r['expert_faults']} of {r['episodes']} |")
    print(f"{args.backend} backend, {wall:.0f} s")
    if args.out:
        header = common.run_header("physics_options", options=options, option_element=element, substeps=substeps,
                                   timestep=float(opt.timestep), backend=args.backend, episodes=args.episodes)
        common.write_result(args.out, header | {"wall_s": wall, "tasks": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
