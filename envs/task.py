"""A task is data: one pytree of arrays per task, so one compiled step serves every task.

`Task` says which objects and fixtures are in play and where they start, the goal and the success
predicate (an id dispatched with `lax.switch` in envs/predicates.py), the hidden execution
parameters, and waypoint `Program`s for the scripted expert (envs/expert.py): the full one, built
from the task's hidden parameters, and the language-only guesses: the family's program for each
value of the hidden parameters in the family's prior. The language-only expert draws one of them
per episode (what an agent that knows only the instruction can do).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.scene import N_FIX, N_OBJ

MAX_WAYPOINTS = 16
MAX_GUESSES = 4
NUM_HIDDEN = 4
NUM_AUX = 4

# Waypoint anchors: WORLD, an object index i (0..N_OBJ-1), FIX0 + j (fixture j), HINGE0 + h.
WORLD = -1
NO_DIR = -2
FIX0 = N_OBJ
HINGE0 = N_OBJ + N_FIX

# Gripper yaw modes of a waypoint.
YAW_ABSOLUTE, YAW_ANCHOR, YAW_RADIAL = 0, 1, 2

PHASES = ("approach", "pre_grasp", "grasp", "lift", "transport", "place", "release", "retreat", "press",
          "pour", "push", "recover")
PHASE = {name: i for i, name in enumerate(PHASES)}


@struct.dataclass
class Program:
    """A scripted expert's plan: up to MAX_WAYPOINTS tool-pose waypoints (P = MAX_WAYPOINTS).

    anchor (P,) int32: WORLD, object, fixture or hinge index the waypoint is relative to; the
      anchor's pose is read when the waypoint starts. offset (P, 3) [m] in the anchor's yaw frame.
    yaw_mode (P,) int32 and yaw (P,) [rad]: gripper yaw absolute, relative to the anchor, or radial
      (pointing away from the base) plus `yaw`. pitch (P,) [rad]: tilt of the fingers from straight
      down about the gripper's y axis. grip (P,): gripper target in [0, 1] (0 closed, 1 open).
    steps (P,) int32: nominal duration in control steps (0 = unused). label (P,) int32: PHASE id.
    noise (P,) [m]: std of the per-episode waypoint jitter. n () int32: waypoints in use.
    dir_from / dir_to (P,) int32: if dir_from != NO_DIR, the waypoint's frame yaw is the direction
      from anchor dir_from to anchor dir_to (e.g. from an object to where it must be pushed)
      instead of the anchor's own yaw.
    """

    anchor: jnp.ndarray
    offset: jnp.ndarray
    yaw_mode: jnp.ndarray
    yaw: jnp.ndarray
    pitch: jnp.ndarray
    grip: jnp.ndarray
    steps: jnp.ndarray
    label: jnp.ndarray
    noise: jnp.ndarray
    dir_from: jnp.ndarray
    dir_to: jnp.ndarray
    n: jnp.ndarray


@struct.dataclass
class Task:
    """One task of the suite (all fields arrays; stack tasks with `stack`).

    task_id () int32 (index in the registry), predicate () int32 (envs/predicates.py), max_steps ()
    int32 control steps; hold_steps () int32: the predicate must hold this many steps in a row.
    obj_active (N_OBJ,) bool, obj_lo / obj_hi (N_OBJ, 3): uniform initial [x, y, yaw] of each object.
    fix_active (N_FIX,) bool, fix_lo / fix_hi (N_FIX, 3): the same for fixtures.
    obj_rgba (N_OBJ, 4): object colours (variants differ by colour).
    target_obj () int32: the manipulated object; goal_fix () int32: the fixture the goal is relative
    to; goal_offset (3,) [m] in that fixture's frame; goal_yaw () [rad]; goal_tol () [m].
    hinge () int32: the hinged part a press/close predicate reads. aux (NUM_AUX,): predicate extras.
    hidden (NUM_HIDDEN,): the hidden execution parameters (recorded with demonstrations).
    bump_step () int32: control step at which the target object is knocked (a bump or slip the
    expert must recover from; -1 = never); bump_speed () [m/s] of that knock, random direction.
    program: the full expert plan. guesses: Program with a leading axis MAX_GUESSES, the plans for
    each hidden value of the family's prior (padded by repetition); num_guesses () int32.
    """

    task_id: jnp.ndarray
    predicate: jnp.ndarray
    max_steps: jnp.ndarray
    hold_steps: jnp.ndarray
    obj_active: jnp.ndarray
    obj_lo: jnp.ndarray
    obj_hi: jnp.ndarray
    fix_active: jnp.ndarray
    fix_lo: jnp.ndarray
    fix_hi: jnp.ndarray
    obj_rgba: jnp.ndarray
    target_obj: jnp.ndarray
    goal_fix: jnp.ndarray
    goal_offset: jnp.ndarray
    goal_yaw: jnp.ndarray
    goal_tol: jnp.ndarray
    hinge: jnp.ndarray
    aux: jnp.ndarray
    hidden: jnp.ndarray
    bump_step: jnp.ndarray
    bump_speed: jnp.ndarray
    program: Program
    guesses: Program
    num_guesses: jnp.ndarray


def make_program(waypoints: list[dict]) -> Program:
    """A Program from a list of waypoint dicts (keys as the Program fields, defaults below)."""
    if not 1 <= len(waypoints) <= MAX_WAYPOINTS:
        raise ValueError(f"waypoints: expected 1..{MAX_WAYPOINTS} waypoints, got {len(waypoints)}")
    default = dict(anchor=WORLD, offset=(0.0, 0.0, 0.0), yaw_mode=YAW_ABSOLUTE, yaw=0.0, pitch=0.0, grip=0.0,
                   steps=10, label="approach", noise=0.0, dir_from=NO_DIR,
                   dir_to=NO_DIR)
    rows = []
    for i, w in enumerate(waypoints):
        unknown = set(w) - set(default)
        if unknown:
            raise ValueError(f"waypoint {i}: unknown keys {sorted(unknown)}; expected {sorted(default)}")
        rows.append(default | w)
    pad = MAX_WAYPOINTS - len(rows)

    def col(key, dtype, fn=lambda v: v):
        vals = [fn(r[key]) for r in rows]
        arr = np.asarray(vals, dtype)
        return np.concatenate([arr, np.zeros((pad,) + arr.shape[1:], dtype)])

    return Program(
        anchor=col("anchor", np.int32), offset=col("offset", np.float32), yaw_mode=col("yaw_mode", np.int32),
        yaw=col("yaw", np.float32), pitch=col("pitch", np.float32), grip=col("grip", np.float32),
        steps=col("steps", np.int32), label=col("label", np.int32, lambda s: PHASE[s]),
        noise=col("noise", np.float32), dir_from=col("dir_from", np.int32), dir_to=col("dir_to", np.int32),
        n=np.asarray(len(rows), np.int32))


def stack(tasks: list[Task]) -> Task:
    """Stack tasks along a new leading axis (for a batch that mixes tasks)."""
    import jax

    return jax.tree.map(lambda *xs: np.stack(xs), *tasks)
