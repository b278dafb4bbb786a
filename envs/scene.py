"""Static layout of the task-suite scene (envs/so101/tabletop.xml): names, ids and addresses.

Objects are free bodies (pose = qpos[7]), fixtures are mocap bodies (pose = mocap_pos/quat),
hinges are the one-dof parts of fixtures (book cover, stapler arm), carried to their fixture by
two slide joints set at reset. Anything a task does not
use is parked at ``park_pos`` (|y| >= 0.8 m: out of reach and out of the front camera's view).

`Scene(keep=...)` is a smaller copy for a few tasks: the objects and fixtures not kept lose their geoms,
joints and contact pairs (their bodies stay, static at the park pose), so a physics step carries only the
dofs and contacts those tasks use. Body, mocap and site ids are the full scene's; geom ids and qpos / dof
addresses are the copy's own (-1 where an item has none).
"""
from __future__ import annotations

import dataclasses
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np

TABLETOP_XML_PATH = Path(__file__).with_name("so101") / "tabletop.xml"

OBJECTS: tuple[str, ...] = ("cube_a", "cube_b", "bottle", "marker", "lid", "headphones")
FIXTURES: tuple[str, ...] = ("tray_a", "tray_b", "cup", "holder_a", "holder_b", "canister", "paper_box",
                             "book", "stapler", "mark_a", "mark_b")
HINGES: tuple[str, ...] = ("book_cover", "stapler_arm")
HINGE_FIXTURES: tuple[str, ...] = ("book", "stapler")
PADS: tuple[str, ...] = ("fixed_pad", "moving_pad")
OBJECT_HALF_HEIGHT = {"cube_a": 0.015, "cube_b": 0.015, "bottle": 0.05, "marker": 0.045, "lid": 0.008,
                      "headphones": 0.02}
"""Height of each object's origin above the table when it rests upright [m]."""
FOOTPRINT = {"cube_a": 0.025, "cube_b": 0.025, "bottle": 0.03, "marker": 0.02, "lid": 0.03, "headphones": 0.05,
             "tray_a": 0.055, "tray_b": 0.055, "cup": 0.03, "holder_a": 0.028, "holder_b": 0.028, "canister": 0.03,
             "paper_box": 0.07, "book": 0.08, "stapler": 0.08, "mark_a": 0.025, "mark_b": 0.025}
"""Radius [m] kept free around each object / fixture when a layout is drawn (centres >= r_i + r_j apart)."""


@dataclasses.dataclass(frozen=True)
class Scene:
    """Indices into the MuJoCo model of the task-suite scene (all numpy, static under jit).

    keep: names of the OBJECTS and FIXTURES in play (a hinged part goes with its fixture); None keeps all."""

    xml_path: str = str(TABLETOP_XML_PATH)
    keep: frozenset[str] | None = None

    def __post_init__(self):
        if self.keep is not None:
            unknown = set(self.keep) - set(OBJECTS + FIXTURES)
            if unknown:
                raise ValueError(f"Scene.keep: {sorted(unknown)} are not objects or fixtures of the scene; "
                                 f"expected names from {list(OBJECTS + FIXTURES)}")
            object.__setattr__(self, "keep", frozenset(self.keep))

    def compile(self) -> mujoco.MjModel:
        """A fresh MjModel of this scene (its fields may be changed without touching `model`)."""
        if self.keep is None:
            return mujoco.MjModel.from_xml_path(self.xml_path)
        spec = mujoco.MjSpec.from_file(self.xml_path)
        bodies = {b.name: b for b in spec.bodies}
        hinges = [h for h, f in zip(HINGES, HINGE_FIXTURES) if f not in self.keep]
        gone: set[str] = set()
        for name in [n for n in OBJECTS + FIXTURES if n not in self.keep] + hinges:
            for geom in list(bodies[name].geoms):
                gone.add(geom.name)
                spec.delete(geom)
            for joint in list(bodies[name].joints):
                spec.delete(joint)
        for pair in list(spec.pairs):
            if pair.geomname1 in gone or pair.geomname2 in gone:
                spec.delete(pair)
        return spec.compile()

    @cached_property
    def model(self) -> mujoco.MjModel:
        return self.compile()

    def _kept(self, names) -> np.ndarray:
        return np.array([self.keep is None or n in self.keep for n in names], bool)

    @cached_property
    def obj_present(self) -> np.ndarray:
        """(N_OBJ,) whether each object is in this scene (has its free joint and geoms)."""
        return self._kept(OBJECTS)

    @cached_property
    def fix_present(self) -> np.ndarray:
        """(N_FIX,) whether each fixture has its geoms in this scene."""
        return self._kept(FIXTURES)

    @cached_property
    def hinge_present(self) -> np.ndarray:
        """(N_HINGE,) whether each hinged part is in this scene (with its fixture)."""
        return self._kept(HINGE_FIXTURES)

    def numeric_id(self, name: str) -> int:
        """Id of the model's custom numeric `name` (e.g. MJX's "max_geom_pairs"); KeyError if absent."""
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
        if i < 0:
            raise KeyError(f"{self.xml_path}: no <numeric name={name!r}>")
        return i

    def _ids(self, kind, names) -> np.ndarray:
        return np.array([mujoco.mj_name2id(self.model, kind, n) for n in names], np.int32)

    def _joint_qpos(self, names) -> np.ndarray:
        """qpos address of each named joint, -1 where the joint is not in the scene."""
        ids = self._ids(mujoco.mjtObj.mjOBJ_JOINT, names)
        return np.where(ids >= 0, self.model.jnt_qposadr[np.maximum(ids, 0)], -1).astype(np.int32)

    @cached_property
    def obj_body(self) -> np.ndarray:
        """(N_OBJ,) body ids of the free objects."""
        return self._ids(mujoco.mjtObj.mjOBJ_BODY, OBJECTS)

    def _free_joint(self, address) -> np.ndarray:
        m = self.model
        return np.array([address[m.body_jntadr[b]] if m.body_jntnum[b] else -1 for b in self.obj_body], np.int32)

    @cached_property
    def obj_qpos(self) -> np.ndarray:
        """(N_OBJ,) qpos address of each object's free joint (pos 3 + quat 4); -1 if not in the scene."""
        return self._free_joint(self.model.jnt_qposadr)

    @cached_property
    def obj_dof(self) -> np.ndarray:
        """(N_OBJ,) dof address of each object's free joint (lin 3 + ang 3); -1 if not in the scene."""
        return self._free_joint(self.model.jnt_dofadr)

    @cached_property
    def fix_body(self) -> np.ndarray:
        return self._ids(mujoco.mjtObj.mjOBJ_BODY, FIXTURES)

    @cached_property
    def fix_mocap(self) -> np.ndarray:
        """(N_FIX,) mocap index of each fixture."""
        return np.array([self.model.body_mocapid[b] for b in self.fix_body], np.int32)

    @cached_property
    def hinge_qpos(self) -> np.ndarray:
        """(N_HINGE,) qpos address of each hinge; -1 if not in the scene."""
        return self._joint_qpos(HINGES)

    @cached_property
    def hinge_slide_qpos(self) -> np.ndarray:
        """(N_HINGE, 2) qpos addresses of the x/y slide joints that carry each hinged part to its fixture."""
        return np.stack([self._joint_qpos([f"{h}_x", f"{h}_y"]) for h in HINGES])

    @cached_property
    def hinge_fixture(self) -> np.ndarray:
        """(N_HINGE,) fixture index (into FIXTURES) of each hinged part's base."""
        return np.array([FIXTURES.index(f) for f in HINGE_FIXTURES], np.int32)

    @cached_property
    def hinge_body(self) -> np.ndarray:
        return self._ids(mujoco.mjtObj.mjOBJ_BODY, HINGES)

    @cached_property
    def hinge_default(self) -> np.ndarray:
        """(N_HINGE,) resting angle of each hinge at reset [rad]: book open 40 deg, stapler raised."""
        full = self.model if self.keep is None else Scene(self.xml_path).model  # the parts' joints live there
        return np.array([0.7, full.jnt_range[mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_JOINT, "stapler_arm")][0]],
                        np.float32)

    @cached_property
    def obj_geoms(self) -> tuple[np.ndarray, ...]:
        """Per object, the ids of its geoms."""
        return tuple(np.nonzero(self.model.geom_bodyid == b)[0].astype(np.int32) for b in self.obj_body)

    @cached_property
    def pad_geom(self) -> np.ndarray:
        return self._ids(mujoco.mjtObj.mjOBJ_GEOM, PADS)

    @cached_property
    def tool_site(self) -> int:
        return int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "gripperframe"))

    @cached_property
    def mouth_site(self) -> int:
        return int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "bottle_mouth"))

    @cached_property
    def obj_park(self) -> np.ndarray:
        """(N_OBJ, 3) park positions of the objects (their XML positions)."""
        return np.array(self.model.body_pos[self.obj_body], np.float32)

    @cached_property
    def fix_park(self) -> np.ndarray:
        """(N_FIX, 3) park positions of the fixtures (their XML positions)."""
        return np.array(self.model.body_pos[self.fix_body], np.float32)

    @cached_property
    def footprint(self) -> np.ndarray:
        """(N_OBJ + N_FIX,) layout radii, objects then fixtures."""
        return np.array([FOOTPRINT[n] for n in OBJECTS + FIXTURES], np.float32)

    @cached_property
    def obj_half_height(self) -> np.ndarray:
        return np.array([OBJECT_HALF_HEIGHT[n] for n in OBJECTS], np.float32)


SCENE = Scene()
N_OBJ, N_FIX, N_HINGE = len(OBJECTS), len(FIXTURES), len(HINGES)
