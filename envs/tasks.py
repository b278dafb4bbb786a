"""The task suite: named tasks built from primitives, grouped into splits, and their registry.

Every task belongs to a family (one waypoint program with parameters) and carries hidden execution
parameters that its instruction does not state: which of two identical receptacles, a placement
offset from a landmark, a hold spot, a placement yaw, a press point, a pouring side. Demonstrations
reveal them. The language-only program is the same family built with a guess of the hidden
parameters (`_guess`): what an agent that knows only the instruction would do.

Splits: `source` (multi-task training), `target` (held out: spatial / object / goal transfer,
long-horizon, and the seven representative targets), `diagnostic` (robustness: base tasks whose
support demonstrations are degraded, see `SUPPORT_PERTURBATIONS`).
"""
from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Callable

import numpy as np

from envs.predicates import PREDICATE_ID
from envs.scene import FIXTURES, N_FIX, N_OBJ, OBJECTS, SCENE
from envs.task import (FIX0, HINGE0, MAX_GUESSES, NUM_AUX, NUM_HIDDEN, WORLD, YAW_ABSOLUTE, YAW_ANCHOR, Task,
                       make_program, stack)

COLOURS = {"red": (0.85, 0.15, 0.1), "blue": (0.1, 0.35, 0.9), "green": (0.15, 0.7, 0.25),
           "yellow": (0.95, 0.8, 0.1), "purple": (0.55, 0.2, 0.75), "orange": (0.95, 0.5, 0.1)}
SPLITS = ("source", "target", "diagnostic")
SUPPORT_PERTURBATIONS = ("none", "clutter", "subsample8", "pose_shift", "failed_demo", "shifted_press",
                         "occlusion")
OPEN, CLOSED = 0.5, 0.0  # gripper targets (0..1): 0.5 = ~45 deg, wide enough for 4 cm


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A registered task: its name, split, group, instruction and how to build its `Task` arrays."""

    name: str
    split: str
    group: str
    instruction: str
    build: Callable[[int], Task] = dataclasses.field(repr=False)
    perturbation: str = "none"


def _obj(name):
    return OBJECTS.index(name)


def _fix(name):
    return FIXTURES.index(name)


# ----------------------------------------------------------------------------------------------
# waypoint snippets (tool-point targets; cube origin 1.5 cm above the table)
def _pick(obj: int, half_width: float, grasp_dz: float, lift_z: float, open_=OPEN) -> list[dict]:
    back = -(half_width + 0.006)  # the fixed jaw sits behind the object; the moving jaw closes on it
    return [
        dict(anchor=obj, offset=(back - 0.01, 0, grasp_dz + 0.05), yaw_mode=YAW_ANCHOR, grip=open_, steps=14,
             label="approach", noise=0.004),
        dict(anchor=obj, offset=(back, 0, grasp_dz), yaw_mode=YAW_ANCHOR, grip=open_, steps=9, label="pre_grasp",
             noise=0.001),
        dict(anchor=obj, offset=(back, 0, grasp_dz), yaw_mode=YAW_ANCHOR, grip=CLOSED, steps=6, label="grasp"),
        dict(anchor=WORLD, offset=None, grip=CLOSED, steps=8, label="lift", noise=0.003, lift_z=lift_z),
    ]


def _resolve(waypoints: list[dict]) -> list[dict]:
    """Fill relative 'lift' waypoints (offset None: straight up from the previous target's anchor)."""
    out = []
    for w in waypoints:
        w = dict(w)
        if w.get("offset") is None:
            prev = out[-1]
            z = w.pop("lift_z")
            w.update(anchor=prev["anchor"], offset=(prev["offset"][0], prev["offset"][1], z),
                     yaw_mode=prev.get("yaw_mode", YAW_ABSOLUTE), yaw=prev.get("yaw", 0.0))
            # lifting relative to a moving anchor (the held object) would chase it: latch the grasp frame
        w.pop("lift_z", None)
        out.append(w)
    return out


def _place(anchor: int, offset, yaw_mode, yaw, release_z: float = 0.008, carry_z: float = 0.065,
           half_width: float = 0.015) -> list[dict]:
    """Carry the held object so that its centre lands at `offset` (anchor frame) and let go.

    The tool point is the fixed jaw, `half_width + 6 mm` behind the object's centre along the
    closing axis, so the tool target is the object target moved back along the gripper's yaw.
    """
    back = -(half_width + 0.006)
    x = offset[0] + back * math.cos(yaw)
    y = offset[1] + back * math.sin(yaw)
    return [
        dict(anchor=anchor, offset=(x, y, carry_z), yaw_mode=yaw_mode, yaw=yaw, grip=CLOSED, steps=14,
             label="transport", noise=0.004),
        dict(anchor=anchor, offset=(x, y, release_z), yaw_mode=yaw_mode, yaw=yaw, grip=CLOSED, steps=8,
             label="place", noise=0.001),
        dict(anchor=anchor, offset=(x, y, release_z), yaw_mode=yaw_mode, yaw=yaw, grip=OPEN, steps=5,
             label="release"),
        dict(anchor=anchor, offset=(x - 0.01 * math.cos(yaw), y - 0.01 * math.sin(yaw), carry_z),
             yaw_mode=yaw_mode, yaw=yaw, grip=OPEN, steps=6, label="retreat", noise=0.003),
    ]


# ----------------------------------------------------------------------------------------------
def _base(task_id: int, predicate: str, max_steps: int, hold_steps: int) -> dict:
    return dict(task_id=np.int32(task_id), predicate=np.int32(PREDICATE_ID[predicate]),
                max_steps=np.int32(max_steps), hold_steps=np.int32(hold_steps),
                obj_active=np.zeros(N_OBJ, bool), obj_lo=np.zeros((N_OBJ, 3), np.float32),
                obj_hi=np.zeros((N_OBJ, 3), np.float32), fix_active=np.zeros(N_FIX, bool),
                fix_lo=np.zeros((N_FIX, 3), np.float32), fix_hi=np.zeros((N_FIX, 3), np.float32),
                obj_rgba=np.ones((N_OBJ, 4), np.float32), target_obj=np.int32(0), goal_fix=np.int32(-1),
                goal_offset=np.zeros(3, np.float32), goal_yaw=np.float32(0), goal_tol=np.float32(0.02),
                hinge=np.int32(0), aux=np.zeros(NUM_AUX, np.float32), hidden=np.zeros(NUM_HIDDEN, np.float32),
                bump_step=np.int32(-1), bump_speed=np.float32(0))


def _put(d: dict, kind: str, name: str, lo, hi, rgba=None) -> None:
    i = _obj(name) if kind == "obj" else _fix(name)
    d[f"{kind}_active"][i] = True
    d[f"{kind}_lo"][i] = lo
    d[f"{kind}_hi"][i] = hi
    if rgba is not None:
        d["obj_rgba"][i, :3] = rgba


def _finish(d: dict, waypoints: list[dict], guesses: list) -> Task:
    """The Task from the arrays `d`, the expert's waypoints and the language-only guesses (a list of
    waypoint lists, one per hidden value of the family's prior; a single waypoint list is one guess)."""
    for i in SCENE.hinge_fixture:  # hinged parts follow their fixture's position only (envs/sim.py)
        if d["fix_active"][i] and (d["fix_lo"][i, 2] != 0 or d["fix_hi"][i, 2] != 0):
            raise ValueError(f"fixture {FIXTURES[i]!r}: a hinged fixture must start at yaw 0, got range "
                             f"[{d['fix_lo'][i, 2]}, {d['fix_hi'][i, 2]}]")
    if guesses and isinstance(guesses[0], dict):
        guesses = [guesses]
    if not 1 <= len(guesses) <= MAX_GUESSES:
        raise ValueError(f"guesses: expected 1..{MAX_GUESSES} alternatives, got {len(guesses)}")
    progs = [make_program(_resolve(g)) for g in guesses]
    progs += progs[: MAX_GUESSES - len(progs)] * MAX_GUESSES
    return Task(**d, program=make_program(_resolve(waypoints)), guesses=stack(progs[:MAX_GUESSES]),
                num_guesses=np.int32(len(guesses)))


CUBE_START = ((0.17, -0.05, -0.6), (0.23, 0.05, 0.6))
CUBE_GRASP_DZ = -0.01  # tool tip 1 cm below the cube's centre: the pads cover the cube's whole side


# --- families ---------------------------------------------------------------------------------
def lift(task_id, colour, side, obj="cube_a", start=CUBE_START):
    """Pick the object up and hold it at the hidden side (left/right) above the start region."""
    def prog(s):
        return _pick(_obj(obj), 0.015, CUBE_GRASP_DZ, 0.055) + [
            dict(anchor=WORLD, offset=(0.2, 0.07 * s, 0.07), yaw=0.0, grip=CLOSED, steps=14, label="transport",
                 noise=0.003),
            dict(anchor=WORLD, offset=(0.2, 0.07 * s, 0.07), yaw=0.0, grip=CLOSED, steps=10, label="transport")]

    d = _base(task_id, "hold_at", 90, 3)
    _put(d, "obj", obj, start[0], start[1], COLOURS[colour])
    d.update(target_obj=np.int32(_obj(obj)), goal_offset=np.array([0.2, 0.07 * side, 0.065], np.float32),
             goal_tol=np.float32(0.03))
    d["hidden"][0] = side
    return _finish(d, prog(side), [prog(1), prog(-1)])


def place_tray(task_id, colour, tray, tray_y=((-0.14, 0.11), (0.14, -0.11)), start=CUBE_START):
    """Put the cube into one of two identical trays (hidden: which)."""
    (ya, yb) = tray_y[0][0], tray_y[1][0]

    def prog(t):
        return _pick(_obj("cube_a"), 0.015, CUBE_GRASP_DZ, 0.055) + _place(FIX0 + _fix(("tray_a", "tray_b")[t]), (0, 0, 0),
                                                                   YAW_ANCHOR, 0.0)

    d = _base(task_id, "place_at", 110, 3)
    _put(d, "obj", "cube_a", start[0], start[1], COLOURS[colour])
    _put(d, "fix", "tray_a", (0.2, ya, -0.2), (0.24, ya + 0.02, 0.2))
    _put(d, "fix", "tray_b", (0.2, yb - 0.02, -0.2), (0.24, yb, 0.2))
    d.update(target_obj=np.int32(_obj("cube_a")), goal_fix=np.int32(_fix(("tray_a", "tray_b")[tray])),
             goal_tol=np.float32(0.035))
    d["aux"][0] = 0.03
    d["hidden"][0] = tray
    return _finish(d, prog(tray), [prog(0), prog(1)])


def push_mark(task_id, colour, mark):
    """Push the cube (gripper closed) onto one of two identical marks (hidden: which)."""
    def prog(m):
        tgt = FIX0 + _fix(("mark_a", "mark_b")[m])
        c = _obj("cube_a")
        line = dict(dir_from=c, dir_to=tgt, yaw_mode=YAW_ANCHOR, grip=CLOSED)
        behind = [dict(anchor=c, offset=(-0.05, 0, 0.03), steps=10, label="approach", noise=0.003, **line),
                  dict(anchor=c, offset=(-0.045, 0, 0.008), steps=5, label="pre_grasp", **line)]
        # three strokes: each later one re-aims along the line from wherever the last left the cube (the
        # third corrects a cube that veered past the mark; once the task succeeded it changes nothing)
        stroke = lambda reach: [dict(anchor=tgt, offset=(reach, 0, 0.008), steps=12, label="push", **line)]  # noqa: E731
        recover = [dict(anchor=c, offset=(-0.05, 0, 0.03), steps=5, label="recover", **line)] + behind[1:]
        return behind + stroke(-0.065) + recover + stroke(-0.032) + recover + stroke(-0.032) + [
            dict(anchor=tgt, offset=(-0.06, 0, 0.04), steps=6, label="retreat", **line)]

    d = _base(task_id, "push_to", 100, 2)
    _put(d, "obj", "cube_a", (0.15, -0.01, 0.0), (0.17, 0.01, 0.0), COLOURS[colour])
    _put(d, "fix", "mark_a", (0.25, 0.035, 0.0), (0.26, 0.05, 0.0))
    _put(d, "fix", "mark_b", (0.25, -0.05, 0.0), (0.26, -0.035, 0.0))
    d.update(target_obj=np.int32(_obj("cube_a")), goal_fix=np.int32(_fix(("mark_a", "mark_b")[mark])),
             goal_tol=np.float32(0.025))
    d["aux"][0] = 0.03
    d["hidden"][0] = mark
    return _finish(d, prog(mark), [prog(0), prog(1)])


_OFFSETS = {"front": (0.07, 0.0), "back": (-0.07, 0.0), "left": (0.0, 0.07), "right": (0.0, -0.07),
            "front_left": (0.05, 0.05), "back_right": (-0.05, -0.05)}


def place_offset(task_id, colour, where):
    """Place the cube at a hidden offset (7 cm front/back/left/right) from a landmark mark."""
    def prog(w):
        dx, dy = _OFFSETS[w]
        return _pick(_obj("cube_a"), 0.015, CUBE_GRASP_DZ, 0.055) + _place(FIX0 + _fix("mark_a"), (dx, dy, 0), YAW_ABSOLUTE,
                                                                   0.0)

    d = _base(task_id, "place_at", 110, 3)
    _put(d, "obj", "cube_a", (0.14, -0.13, -0.5), (0.16, -0.1, 0.5), COLOURS[colour])
    _put(d, "fix", "mark_a", (0.2, 0.0, 0.0), (0.22, 0.03, 0.0))
    dx, dy = _OFFSETS[where]
    d.update(target_obj=np.int32(_obj("cube_a")), goal_fix=np.int32(_fix("mark_a")),
             goal_offset=np.array([dx, dy, 0], np.float32), goal_tol=np.float32(0.025))
    d["aux"][0] = 0.03
    d["hidden"][:2] = dx, dy
    return _finish(d, prog(where), [prog(w) for w in ("front", "back", "left", "right")])


def align(task_id, colour, yaw_deg):
    """Place the cube on the mark turned to a hidden yaw (0/30/60 deg, the cube is 90-deg symmetric)."""
    def prog(yd):
        return _pick(_obj("cube_a"), 0.015, CUBE_GRASP_DZ, 0.055) + _place(FIX0 + _fix("mark_a"), (0, 0, 0), YAW_ABSOLUTE,
                                                                   math.radians(yd))

    d = _base(task_id, "place_aligned", 110, 3)
    _put(d, "obj", "cube_a", (0.14, -0.13, -0.3), (0.16, -0.1, 0.3), COLOURS[colour])
    _put(d, "fix", "mark_a", (0.22, 0.02, 0.0), (0.24, 0.04, 0.0))
    d.update(target_obj=np.int32(_obj("cube_a")), goal_fix=np.int32(_fix("mark_a")),
             goal_yaw=np.float32(math.radians(yaw_deg)), goal_tol=np.float32(0.025))
    d["aux"][:2] = 0.03, math.radians(12)
    d["hidden"][0] = math.radians(yaw_deg)
    return _finish(d, prog(yaw_deg), [prog(0), prog(30), prog(60)])


def close_book(task_id, side, start=((0.22, -0.02, 0.0), (0.24, 0.02, 0.0))):
    """Press the open cover (40 deg, stiff hinge) of the book shut on the hidden side (left/right)."""
    def prog(s):
        b = HINGE0 + 0
        return [
            dict(anchor=b, offset=(0.0, 0.03 * s, 0.075), yaw=0.0, grip=CLOSED, steps=12, label="approach",
                 noise=0.003),
            dict(anchor=b, offset=(0.0, 0.03 * s, 0.055), yaw=0.0, grip=CLOSED, steps=5, label="pre_grasp"),
            dict(anchor=b, offset=(0.0, 0.03 * s, 0.018), yaw=0.0, grip=CLOSED, steps=12, label="press"),
            dict(anchor=b, offset=(0.0, 0.03 * s, 0.018), yaw=0.0, grip=CLOSED, steps=8, label="press"),
        ]

    d = _base(task_id, "hinge_pressed", 70, 3)
    _put(d, "fix", "book", *start)
    d.update(goal_fix=np.int32(_fix("book")), goal_offset=np.array([0.0, 0.03 * side, 0], np.float32),
             goal_tol=np.float32(0.02), hinge=np.int32(0))
    d["aux"][:2] = 0.0, 0.1
    d["hidden"][0] = side
    return _finish(d, prog(side), [prog(1), prog(-1)])


def press_stapler(task_id, point):
    """Press the stapler arm down at the hidden press point (distance from the hinge)."""
    def prog(p):
        s = HINGE0 + 1
        return [
            dict(anchor=s, offset=(p - 0.065, 0.0, 0.07), yaw=0.0, grip=CLOSED, steps=12, label="approach",
                 noise=0.003),
            dict(anchor=s, offset=(p - 0.065, 0.0, 0.045), yaw=0.0, grip=CLOSED, steps=6, label="pre_grasp"),
            dict(anchor=s, offset=(p - 0.065, 0.0, 0.02), yaw=0.0, grip=CLOSED, steps=10, label="press"),
            dict(anchor=s, offset=(p - 0.065, 0.0, 0.02), yaw=0.0, grip=CLOSED, steps=6, label="press"),
        ]

    d = _base(task_id, "hinge_pressed", 60, 3)
    _put(d, "fix", "stapler", (0.2, -0.03, 0.0), (0.22, 0.03, 0.0))
    d.update(goal_fix=np.int32(_fix("stapler")), goal_offset=np.array([point - 0.065, 0, 0], np.float32),
             goal_tol=np.float32(0.02), hinge=np.int32(1))
    d["aux"][:2] = 0.0, 0.04
    d["hidden"][0] = point
    return _finish(d, prog(point), [prog(0.06), prog(0.11)])


def bumped(task_id, family, *args, step=8, speed=0.7, **kw):
    """A family's task where the object is knocked (at `speed` m/s, random direction) during the
    approach: demonstrations show the expert noticing and recovering (the correction group)."""
    return family(task_id, *args, **kw).replace(bump_step=np.int32(step), bump_speed=np.float32(speed))


TASK_NAMES: tuple[str, ...]
_REGISTRY: dict[str, TaskSpec] = {}


def _register(name, split, group, instruction, fn, *args, perturbation="none", **kw):
    i = len(_REGISTRY)
    _REGISTRY[name] = TaskSpec(name, split, group, instruction, lambda i=i: fn(i, *args, **kw), perturbation)


def _build_registry():
    src = "source"
    for c, s in (("red", 1), ("blue", -1), ("green", 1)):
        _register(f"lift_{c}_cube_{'left' if s > 0 else 'right'}", src, "grasp_lift",
                  f"pick up the {c} cube and hold it up", lift, c, s)
    for c, t in (("red", 0), ("red", 1), ("blue", 0), ("green", 1)):
        _register(f"tray_{c}_cube_{'ab'[t]}", src, "place", f"put the {c} cube in the tray", place_tray, c, t)
    for c, m in (("red", 0), ("blue", 1), ("green", 0), ("yellow", 1)):
        _register(f"push_{c}_cube_mark_{'ab'[m]}", src, "push", f"push the {c} cube onto the mark", push_mark, c, m)
    for c, w in (("red", "front"), ("blue", "back"), ("green", "left"), ("yellow", "right")):
        _register(f"place_{c}_cube_{w}_of_mark", src, "place_offset", f"put the {c} cube next to the mark",
                  place_offset, c, w)
    for c, y in (("red", 0), ("blue", 30), ("green", 60)):
        _register(f"align_{c}_cube_{y:02d}", src, "align", f"put the {c} cube on the mark, squared up", align, c, y)
    for s in (1, -1):
        _register(f"close_book_{'left' if s > 0 else 'right'}", src, "close_book", "close the book", close_book, s)
    for p in (0.06, 0.11):
        _register(f"press_stapler_{int(p * 100):02d}cm", src, "press_stapler", "press the stapler", press_stapler, p)
    _register("tray_red_cube_a_bumped", src, "correction", "put the red cube in the tray", bumped, place_tray,
              "red", 0)
    _register("lift_blue_cube_right_bumped", src, "correction", "pick up the blue cube and hold it up", bumped, lift,
              "blue", -1)
    # held-out targets
    tgt = "target"
    _register("tray_red_cube_a_wide", tgt, "spatial_transfer", "put the red cube in the tray", place_tray, "red", 0,
              tray_y=((-0.17, 0.14), (0.17, -0.14)), start=((0.16, -0.06, -0.6), (0.2, 0.06, 0.6)))
    _register("lift_red_cube_left_far", tgt, "spatial_transfer", "pick up the red cube and hold it up", lift, "red", 1,
              start=((0.22, -0.08, -0.6), (0.26, 0.08, 0.6)))
    _register("tray_purple_cube_b", tgt, "object_transfer", "put the purple cube in the tray", place_tray, "purple", 1)
    _register("lift_orange_cube_right", tgt, "object_transfer", "pick up the orange cube and hold it up", lift,
              "orange", -1)
    _register("place_red_cube_front_left_of_mark", tgt, "goal_transfer", "put the red cube next to the mark",
              place_offset, "red", "front_left")
    _register("place_blue_cube_back_right_of_mark", tgt, "goal_transfer", "put the blue cube next to the mark",
              place_offset, "blue", "back_right")
    _register("align_yellow_cube_45", tgt, "goal_transfer", "put the yellow cube on the mark, squared up", align,
              "yellow", 45)
    _register("press_stapler_08cm", tgt, "press_stapler", "press the stapler", press_stapler, 0.085)
    from envs import targets  # the representative targets and long-horizon tasks

    targets.register(_register)
    # diagnostics: a base task whose support demonstrations are degraded at evaluation time
    for p, base in (("clutter", ("tray_red_cube_a", place_tray, "red", 0)),
                    ("subsample8", ("push_red_cube_mark_a", push_mark, "red", 0)),
                    ("pose_shift", ("place_red_cube_front_of_mark", place_offset, "red", "front")),
                    ("failed_demo", ("tray_blue_cube_a", place_tray, "blue", 0)),
                    ("shifted_press", ("press_stapler_06cm", press_stapler, 0.06)),
                    ("occlusion", ("lift_red_cube_left", lift, "red", 1))):
        name, fn, *args = base
        _register(f"diag_{p}_{name}", "diagnostic", "diagnostics", _REGISTRY[name].instruction, fn, *args,
                  perturbation=p)


_build_registry()
TASK_NAMES = tuple(_REGISTRY)


def task_names(split: str | None = None, group: str | None = None) -> tuple[str, ...]:
    """Registered task names, optionally of one split ("source" | "target" | "diagnostic") and group."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS} or None, got {split!r}")
    return tuple(n for n, s in _REGISTRY.items() if (split is None or s.split == split)
                 and (group is None or s.group == group))


def did_you_mean(name: str, choices=TASK_NAMES) -> str:
    """" (did you mean a, b?)" for the choices close to an unknown name, else ""."""
    close = difflib.get_close_matches(str(name), list(choices), n=3)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def get_spec(name: str) -> TaskSpec:
    if name not in _REGISTRY:
        raise ValueError(f"task: unknown name {name!r}{did_you_mean(name)}; valid: {', '.join(TASK_NAMES)}")
    return _REGISTRY[name]


def get_task(name: str) -> Task:
    return get_spec(name).build()


def stack_tasks(names) -> Task:
    """A Task with a leading axis, one entry per name (names may repeat)."""
    built = {n: get_task(n) for n in dict.fromkeys(names)}
    return stack([built[n] for n in names])
