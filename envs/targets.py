"""Held-out representative targets and long-horizon tasks (registered into envs/tasks.py).

Split "target". Group "representative" (analogs of the paper's seven representative targets; the
stapler press is `press_stapler_08cm` in envs/tasks.py) and group "long_horizon". Each task has a
hidden execution parameter that its instruction does not state:

| task | hidden (Task.hidden[0]) | predicate |
| --- | --- | --- |
| pour_bottle_into_cup_left / _right | pouring side: mouth over the cup's left (+1) / right (-1) half | poured |
| close_book_far | press side (-1: right); the book 2..3 cm farther than in the source tasks | hinge_pressed |
| grasp_spray_bottle | hold spot: right (-1) of the two spots 16 cm apart | hold_at |
| marker_into_holder_a / _b | which of two identical holders (0 / 1) | inserted |
| cover_canister_00 / _45 | lid yaw on the canister [rad] (0 / 45 deg) | covered |
| headphones_into_box_left / _right | box half (+1 / -1) | place_at |
| two_cubes_into_trays_ab / _ba | which tray the red cube goes to (0: red in a, blue in b) | two_placed |
| stack_blue_on_red_mark_a / _b | which mark the red cube (and the stack) goes on (0 / 1) | two_placed |

The language-only guesses (Task.guesses) are the family's program for each value of the hidden
parameter, as in envs/tasks.py. The experts were tuned on the host (C MuJoCo) backend.
Import envs.tasks lazily inside functions: envs/tasks.py imports this module while it builds its
registry.
"""
from __future__ import annotations

import math

import numpy as np

from envs.task import FIX0, WORLD, YAW_ANCHOR, YAW_RADIAL

OPEN, CLOSED = 0.5, 0.0  # gripper targets, as in envs/tasks.py
BOTTLE_RGBA = (0.2, 0.7, 0.3)
MARKER_HW = 0.011  # half width of the marker box (envs/so101/tabletop.xml)


def _side_pick(obj: int, half_width: float, grasp_dz: float, lift_z: float, lateral: float = 0.05, gap: float = 0.006,
               grasp_steps: int = 6, overshoot: float = 0.0, pre_steps: int = 10) -> list[dict]:
    """Grasp a tall object: slide the open gripper in sideways (along its y axis) at grasp height.

    Coming down from above is out of reach for tall objects (a top-down tool pose is reachable only
    up to z ~ 0.08 m); sliding in along the jaw axis of rotation keeps both jaws clear of the object.
    """
    back = -(half_width + gap)
    y = -math.copysign(overshoot, lateral)  # the arm stops a few mm short of a sideways target
    return [
        dict(anchor=obj, offset=(back, lateral, grasp_dz + 0.008), yaw_mode=YAW_ANCHOR, grip=OPEN, steps=14,
             label="approach", noise=0.003),
        dict(anchor=obj, offset=(back, y, grasp_dz), yaw_mode=YAW_ANCHOR, grip=OPEN, steps=pre_steps,
             label="pre_grasp", noise=0.001),
        dict(anchor=obj, offset=(back, y, grasp_dz), yaw_mode=YAW_ANCHOR, grip=CLOSED, steps=grasp_steps,
             label="grasp"),
        dict(anchor=WORLD, offset=None, grip=CLOSED, steps=8, label="lift", noise=0.002, lift_z=lift_z),
    ]


def _place_at(anchor: int, offset, yaw_mode, yaw, half_width: float, release_z: float, carry_z: float,
              lag: float = 0.003, place_steps: int = 8) -> list[dict]:
    """Like tasks._place, for precise placements: a closed grasp holds the object against the fixed
    jaw, so its centre is `half_width` (not half_width + 6 mm) ahead of the tool point, and the arm
    stops ~`lag` short of a target ahead of it."""
    back = -(half_width - lag)
    x = offset[0] + back * math.cos(yaw)
    y = offset[1] + back * math.sin(yaw)
    rx, ry = x - 0.01 * math.cos(yaw), y - 0.01 * math.sin(yaw)
    return [
        dict(anchor=anchor, offset=(x, y, carry_z), yaw_mode=yaw_mode, yaw=yaw, grip=CLOSED, steps=14,
             label="transport", noise=0.002),
        dict(anchor=anchor, offset=(x, y, release_z), yaw_mode=yaw_mode, yaw=yaw, grip=CLOSED, steps=place_steps,
             label="place", noise=0.0005),
        dict(anchor=anchor, offset=(x, y, release_z), yaw_mode=yaw_mode, yaw=yaw, grip=OPEN, steps=5, label="release"),
        dict(anchor=anchor, offset=(rx, ry, carry_z), yaw_mode=yaw_mode, yaw=yaw, grip=OPEN, steps=6, label="retreat",
             noise=0.002),
    ]


def _quick(waypoints: list[dict], factor: float) -> list[dict]:
    """The waypoints with their durations scaled (long-horizon programs must fit max_steps at the
    expert's slowest speed factor, 1.2)."""
    return [dict(w, steps=max(3, int(round(w["steps"] * factor)))) for w in waypoints]


# ----------------------------------------------------------------------------------------------
def pour(task_id, side, tilt=-1.0, reach=0.051, mouth_dy=0.015, tool_dy=0.02, tool_z=0.06):
    """Pour the bottle into the cup from its hidden side: the mouth over the cup's left/right half.

    `poured` checks tilt, mouth height and mouth xy near the goal point; the goal point is the cup
    centre moved `mouth_dy` toward the hidden side (goal_offset), with goal_tol = mouth_dy, so the
    mouth over the other half of the cup does not count.
    """
    from envs import tasks as T

    b, cup = T._obj("bottle"), FIX0 + T._fix("cup")

    def prog(s):
        dy = s * tool_dy  # the mouth hangs radially inward of the tool: aim the tool a bit wider
        return _side_pick(b, 0.016, -0.012, 0.02) + [
            dict(anchor=cup, offset=(reach, dy, tool_z), yaw_mode=YAW_RADIAL, grip=CLOSED, steps=14,
                 label="transport", noise=0.003),
            dict(anchor=cup, offset=(reach, dy, tool_z), yaw_mode=YAW_RADIAL, pitch=tilt, grip=CLOSED, steps=12,
                 label="pour", noise=0.001),
            dict(anchor=cup, offset=(reach, dy, tool_z), yaw_mode=YAW_RADIAL, pitch=tilt, grip=CLOSED, steps=10,
                 label="pour"),
        ]

    d = T._base(task_id, "poured", 110, 3)
    T._put(d, "obj", "bottle", (0.17, -0.13, -0.4), (0.21, -0.09, 0.4), BOTTLE_RGBA)
    T._put(d, "fix", "cup", (0.17, -0.012, 0.0), (0.19, 0.012, 0.0))
    d.update(target_obj=np.int32(b), goal_fix=np.int32(T._fix("cup")),
             goal_offset=np.array([0.0, side * mouth_dy, 0.0], np.float32), goal_tol=np.float32(mouth_dy))
    d["aux"][:2] = 0.7, 0.08
    d["hidden"][0] = side
    return T._finish(d, prog(side), [prog(1), prog(-1)])


def grasp_spray(task_id, side, start=((0.15, -0.11, -0.4), (0.18, -0.08, 0.4))):
    """Pick the spray bottle up (a tall box: side grasp) and hold it at the hidden spot (left/right).

    Both spots are > goal_tol from anywhere the bottle passes while it is lifted at its start."""
    from envs import tasks as T

    b = T._obj("bottle")
    goal = (0.22, 0.08, 0.088)

    def prog(s):
        hold = (goal[0] - 0.017, goal[1] * s, 0.075)
        return _side_pick(b, 0.016, -0.012, 0.02) + [
            dict(anchor=WORLD, offset=hold, yaw=0.0, grip=CLOSED, steps=14, label="transport", noise=0.003),
            dict(anchor=WORLD, offset=hold, yaw=0.0, grip=CLOSED, steps=10, label="transport")]

    d = T._base(task_id, "hold_at", 100, 3)
    T._put(d, "obj", "bottle", start[0], start[1], BOTTLE_RGBA)
    d.update(target_obj=np.int32(b), goal_offset=np.array([goal[0], goal[1] * side, goal[2]], np.float32),
             goal_tol=np.float32(0.03))
    d["hidden"][0] = side
    return T._finish(d, prog(side), [prog(1), prog(-1)])


def marker_holder(task_id, holder, grasp_z=0.012, carry_z=0.085, release_z=0.03, gap=0.001, grasp_steps=6,
                  hw=MARKER_HW, overshoot=0.004, pre_steps=10):
    """Put the standing marker into one of two identical holders (hidden: which).

    The marker (9 cm tall) must clear the 6 cm holder walls while a top-down tool pose reaches only
    z ~ 0.085 m: grasp it at its foot (tool point `grasp_z` above the table, the marker's bottom ~1 cm
    below the tool point), carry it over the holder, lower it in and let go. The holder leaves 5 mm
    of clearance a side, so the grasp is calibrated: the gripper slides in sideways `overshoot` past
    the centre (it stops short), and the marker ends up ~hw - 3 mm ahead of the tool point.
    """
    from envs import tasks as T

    m = T._obj("marker")
    names = ("holder_a", "holder_b")

    def prog(h):
        hf = FIX0 + T._fix(names[h])
        # closing pushes the marker against the fixed jaw: its centre is then half a width ahead of the tool
        back = -(hw - 0.003)  # measured: the marker sits ~3.5 mm short of a tool offset of one half width
        return _side_pick(m, hw, grasp_z - 0.045, carry_z - 0.045, gap=gap, grasp_steps=grasp_steps,
                          overshoot=overshoot, pre_steps=pre_steps) + [
            dict(anchor=hf, offset=(back, 0, carry_z), yaw_mode=YAW_ANCHOR, grip=CLOSED, steps=14,
                 label="transport", noise=0.002),
            dict(anchor=hf, offset=(back, 0, release_z), yaw_mode=YAW_ANCHOR, grip=CLOSED, steps=10,
                 label="place", noise=0.0005),
            dict(anchor=hf, offset=(back, 0, release_z), yaw_mode=YAW_ANCHOR, grip=OPEN, steps=5, label="release"),
            dict(anchor=hf, offset=(back - 0.01, 0, carry_z), yaw_mode=YAW_ANCHOR, grip=OPEN, steps=8,
                 label="retreat", noise=0.002),
        ]

    d = T._base(task_id, "inserted", 120, 3)
    T._put(d, "obj", "marker", (0.15, -0.11, -0.4), (0.19, -0.08, 0.4), (0.1, 0.1, 0.1))
    T._put(d, "fix", "holder_a", (0.19, 0.08, 0.0), (0.21, 0.1, 0.0))
    T._put(d, "fix", "holder_b", (0.19, -0.01, 0.0), (0.21, 0.01, 0.0))
    d.update(target_obj=np.int32(m), goal_fix=np.int32(T._fix(names[holder])), goal_tol=np.float32(0.012))
    d["aux"][0] = 0.05
    d["hidden"][0] = holder
    return T._finish(d, prog(holder), [prog(0), prog(1)])


def cover_canister(task_id, yaw_deg, carry_z=0.088, release_z=0.075, lift_z=0.06, grasp_z=-0.002):
    """Put the lid on the canister turned to a hidden yaw (0 or 45 deg: the lid is square)."""
    from envs import tasks as T

    lid, can = T._obj("lid"), FIX0 + T._fix("canister")

    def prog(yd):
        # lift only to lift_z (a top-down pose reaches z 0.088 only at radius ~0.16..0.23 m), rise on the way
        # grasp low (tool tip at the table; only the pads collide): higher up, the moving pad, tilted ~25 deg
        # at the lid's width, meets only the lid's upper edge and the lid tips out of the grasp
        return T._pick(lid, 0.021, grasp_z - 0.008, lift_z - 0.008) + _place_at(
            can, (0, 0, 0), YAW_ANCHOR, math.radians(yd), 0.021, release_z=release_z, carry_z=carry_z)

    d = T._base(task_id, "covered", 120, 3)
    T._put(d, "obj", "lid", (0.17, -0.11, -0.4), (0.21, -0.07, 0.4), (0.8, 0.6, 0.2))
    T._put(d, "fix", "canister", (0.19, -0.01, 0.0), (0.21, 0.03, 0.0))
    d.update(target_obj=np.int32(lid), goal_fix=np.int32(T._fix("canister")),
             goal_yaw=np.float32(math.radians(yaw_deg)), goal_tol=np.float32(0.012))
    d["aux"][:3] = 0.09, math.radians(12), 0.07
    d["hidden"][0] = math.radians(yaw_deg)
    return T._finish(d, prog(yaw_deg), [prog(0), prog(45)])


def headphones_box(task_id, side, dy=0.03, release_z=0.05):
    """Grasp the headphones by the band and put them into the hidden half (left/right) of the box."""
    from envs import tasks as T

    hp, box = T._obj("headphones"), FIX0 + T._fix("paper_box")

    def prog(s):
        # band centre 3 cm above the origin; the band runs along the body y axis, so the jaws close
        # along body x. In the box the band runs along x (the box is 12 cm wide, the headphones 9 cm long).
        return T._pick(hp, 0.006, 0.025, 0.08 - 0.02) + T._place(
            box, (0, s * dy, 0), YAW_ANCHOR, math.pi / 2, release_z=release_z, carry_z=0.08, half_width=0.006)

    d = T._base(task_id, "place_at", 120, 3)
    T._put(d, "obj", "headphones", (0.17, 0.05, -0.5), (0.21, 0.09, 0.5), (0.15, 0.15, 0.2))
    T._put(d, "fix", "paper_box", (0.19, -0.09, 0.0), (0.21, -0.07, 0.0))
    d.update(target_obj=np.int32(hp), goal_fix=np.int32(T._fix("paper_box")),
             goal_offset=np.array([0, side * dy, 0], np.float32), goal_tol=np.float32(0.02))
    d["aux"][0] = 0.03
    d["hidden"][0] = side
    return T._finish(d, prog(side), [prog(1), prog(-1)])


def two_trays(task_id, order, quick=0.85):
    """Red cube into one tray and blue cube into the other (hidden: which goes where; order 0 = red in a)."""
    from envs import tasks as T

    a, b = T._obj("cube_a"), T._obj("cube_b")
    trays = (FIX0 + T._fix("tray_a"), FIX0 + T._fix("tray_b"))

    def prog(o):
        return _quick(T._pick(a, 0.015, -0.003, 0.055)
                      + _place_at(trays[o], (0, 0, 0), YAW_ANCHOR, 0.0, 0.015, 0.015, 0.065)
                      + T._pick(b, 0.015, -0.003, 0.055)
                      + _place_at(trays[1 - o], (0, 0, 0), YAW_ANCHOR, 0.0, 0.015, 0.015, 0.065), quick)

    d = T._base(task_id, "two_placed", 160, 3)
    T._put(d, "obj", "cube_a", (0.15, 0.02, -0.4), (0.22, 0.045, 0.4), T.COLOURS["red"])
    T._put(d, "obj", "cube_b", (0.15, -0.045, -0.4), (0.22, -0.02, 0.4), T.COLOURS["blue"])
    T._put(d, "fix", "tray_a", (0.19, 0.115, -0.2), (0.22, 0.135, 0.2))
    T._put(d, "fix", "tray_b", (0.19, -0.135, -0.2), (0.22, -0.115, 0.2))
    d.update(target_obj=np.int32(a), goal_fix=np.int32(T._fix(("tray_a", "tray_b")[order])),
             goal_tol=np.float32(0.035))
    d["aux"][:4] = 0.03, 0.0, b, T._fix(("tray_a", "tray_b")[1 - order])
    d["hidden"][0] = order
    return T._finish(d, prog(order), [prog(0), prog(1)])


def stack_on_mark(task_id, mark, quick=0.85):
    """Put the red cube on one of two identical marks (hidden: which), then stack the blue cube on it."""
    from envs import tasks as T

    a, b = T._obj("cube_a"), T._obj("cube_b")
    marks = ("mark_a", "mark_b")

    def prog(k):
        return _quick(T._pick(a, 0.015, -0.003, 0.055)
                      + _place_at(FIX0 + T._fix(marks[k]), (0, 0, 0), YAW_ANCHOR, 0.0, 0.015, 0.015, 0.065)
                      + T._pick(b, 0.015, -0.003, 0.055)
                      + _place_at(a, (0, 0, 0), YAW_ANCHOR, 0.0, 0.015, 0.035, 0.075), quick)

    d = T._base(task_id, "two_placed", 160, 3)
    # the marks lie to the sides: the open moving jaw comes down 4..8 cm beyond a cube along its
    # closing axis (~x), where it must not meet the red cube already on its mark
    T._put(d, "obj", "cube_a", (0.16, -0.035, -0.4), (0.2, -0.01, 0.4), T.COLOURS["red"])
    T._put(d, "obj", "cube_b", (0.16, 0.01, -0.4), (0.2, 0.035, 0.4), T.COLOURS["blue"])
    T._put(d, "fix", "mark_a", (0.17, 0.09, 0.0), (0.2, 0.12, 0.0))
    T._put(d, "fix", "mark_b", (0.17, -0.12, 0.0), (0.2, -0.09, 0.0))
    d.update(target_obj=np.int32(b), goal_fix=np.int32(T._fix(marks[mark])), goal_tol=np.float32(0.015))
    d["aux"][:4] = 0.06, 0.0, a, T._fix(marks[mark])
    d["hidden"][0] = mark
    return T._finish(d, prog(mark), [prog(0), prog(1)])


def register(add) -> None:
    """add(name, split, group, instruction, family_fn, *args, **kw) registers one task."""
    from envs import tasks as T

    tgt = "target"
    for s in (1, -1):
        add(f"pour_bottle_into_cup_{'left' if s > 0 else 'right'}", tgt, "representative",
            "pour the bottle into the cup", pour, s)
    add("close_book_far", tgt, "representative", "close the book", T.close_book, -1,
        start=((0.245, -0.025, 0.0), (0.26, 0.025, 0.0)))
    add("grasp_spray_bottle", tgt, "representative", "pick up the spray bottle", grasp_spray, -1)
    for h in (0, 1):
        add(f"marker_into_holder_{'ab'[h]}", tgt, "representative", "put the marker in the holder", marker_holder, h)
    for y in (0, 45):
        add(f"cover_canister_{y:02d}", tgt, "representative", "cover the canister with the lid", cover_canister, y)
    for s in (1, -1):
        add(f"headphones_into_box_{'left' if s > 0 else 'right'}", tgt, "representative",
            "put the headphones in the box", headphones_box, s)
    lh = "long_horizon"
    for o in (0, 1):
        add(f"two_cubes_into_trays_{('ab', 'ba')[o]}", tgt, lh,
            "put the red cube and the blue cube in the trays, one in each", two_trays, o)
    for k in (0, 1):
        add(f"stack_blue_on_red_mark_{'ab'[k]}", tgt, lh,
            "put the red cube on the mark and stack the blue cube on it", stack_on_mark, k)
