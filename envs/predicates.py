"""Success predicates: pure functions (features, task) -> bool, dispatched by `task.predicate`.

`features` is the dict of `scene_features` (one episode). A predicate says whether the goal holds
at this control step; the environment counts consecutive steps and succeeds after
`task.hold_steps` of them. Tolerances live in the task (`goal_tol`, `aux`), not here.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import geometry as G
from envs.scene import OBJECTS, SCENE, Scene

RESTING_SPEED = 0.05  # m/s: an object counts as placed only when it has come to rest
RELEASED_GRIP = 0.25  # gripper opening (0..1) above which the object counts as released


def scene_features(data, scene: Scene = SCENE) -> dict:
    """Named quantities of one episode from mjx.Data / a host data view of `scene` (arrays, no batch axis).
    Items not in the scene (envs/scene.py) read as parked: at rest, hinges at their resting angle."""
    s = scene
    obj_vel = jnp.where(s.obj_present[:, None], data.qvel[np.maximum(s.obj_dof, 0)[:, None] + np.arange(3)], 0.0)
    hinge_q = jnp.where(s.hinge_present, data.qpos[np.maximum(s.hinge_qpos, 0)], s.hinge_default)
    obj_quat = data.xquat[s.obj_body]
    tool_rot = data.site_xmat[s.tool_site].reshape(3, 3)
    fix_quat = data.mocap_quat[s.fix_mocap]
    lo, hi = s.model.jnt_range[5]
    return {
        "obj_pos": data.xpos[s.obj_body], "obj_quat": obj_quat, "obj_yaw": G.quat_yaw(obj_quat),
        "obj_up": G.quat_up(obj_quat), "obj_vel": obj_vel,
        "fix_pos": data.mocap_pos[s.fix_mocap], "fix_yaw": G.quat_yaw(fix_quat),
        "hinge_q": hinge_q, "tool_pos": data.site_xpos[s.tool_site], "tool_rot": tool_rot,
        "grip": (data.qpos[5] - lo) / (hi - lo), "mouth_pos": data.site_xpos[s.mouth_site],
    }


def goal_point(f: dict, task) -> jax.Array:
    """(3,) goal position: the goal fixture's pose applied to `task.goal_offset` (world if goal_fix < 0)."""
    fix = jnp.maximum(task.goal_fix, 0)
    world = f["fix_pos"][fix] + G.rot_z(f["fix_yaw"][fix]) @ task.goal_offset
    return jnp.where(task.goal_fix >= 0, world, task.goal_offset)


def _xy_near(p, goal, tol):
    return jnp.linalg.norm(p[:2] - goal[:2]) < tol


def _obj(f, i):
    return f["obj_pos"][i], f["obj_vel"][i], f["obj_up"][i], f["obj_yaw"][i]


def _placed(f, i, goal, tol, max_z):
    pos, vel, up, _ = _obj(f, i)
    return (_xy_near(pos, goal, tol) & (pos[2] < max_z) & (jnp.linalg.norm(vel) < RESTING_SPEED)
            & (up[2] > 0.9) & (f["grip"] > RELEASED_GRIP))


def hold_at(f, task):
    """target object held near the goal point (3-D distance < goal_tol)."""
    return jnp.linalg.norm(f["obj_pos"][task.target_obj] - goal_point(f, task)) < task.goal_tol


def place_at(f, task):
    """target object at rest, upright, released, xy within goal_tol of the goal, below aux[0]."""
    return _placed(f, task.target_obj, goal_point(f, task), task.goal_tol, task.aux[0])


def place_aligned(f, task):
    """place_at and the object's yaw (90-degree symmetric) within aux[1] of fixture yaw + goal_yaw."""
    fix = jnp.maximum(task.goal_fix, 0)
    err = G.wrap_quarter(f["obj_yaw"][task.target_obj] - f["fix_yaw"][fix] - task.goal_yaw)
    return place_at(f, task) & (jnp.abs(err) < task.aux[1])


def push_to(f, task):
    """target object on the table (z < aux[0]) with its xy within goal_tol of the goal."""
    pos = f["obj_pos"][task.target_obj]
    return _xy_near(pos, goal_point(f, task), task.goal_tol) & (pos[2] < task.aux[0])


def hinge_pressed(f, task):
    """hinge angle within aux[1] of aux[0] while the tool presses within goal_tol of the press point."""
    q = f["hinge_q"][task.hinge]
    return (jnp.abs(q - task.aux[0]) < task.aux[1]) & _xy_near(f["tool_pos"], goal_point(f, task), task.goal_tol)


def poured(f, task):
    """bottle tilted more than aux[0] rad, its mouth above z = aux[1] and within goal_tol (xy) of the goal."""
    tilt = jnp.arccos(jnp.clip(f["obj_up"][task.target_obj][2], -1.0, 1.0))
    mouth = f["mouth_pos"]
    return (tilt > task.aux[0]) & (mouth[2] > task.aux[1]) & _xy_near(mouth, goal_point(f, task), task.goal_tol)


def inserted(f, task):
    """object upright, released, its origin below z = aux[0] and within goal_tol (xy) of the goal."""
    pos, _, up, _ = _obj(f, task.target_obj)
    return (_xy_near(pos, goal_point(f, task), task.goal_tol) & (pos[2] < task.aux[0]) & (up[2] > 0.95)
            & (f["grip"] > RELEASED_GRIP))


def covered(f, task):
    """place_aligned with the object resting on top: origin z between aux[2] and aux[0]."""
    return place_aligned(f, task) & (f["obj_pos"][task.target_obj][2] > task.aux[2])


def two_placed(f, task):
    """target object placed at the goal and object aux[2] placed at fixture aux[3]'s centre (both below aux[0])."""
    j = task.aux[2].astype(jnp.int32)
    k = task.aux[3].astype(jnp.int32)
    second = _placed(f, j, f["fix_pos"][k], task.goal_tol, task.aux[0])
    return place_at(f, task) & second


PREDICATES = (hold_at, place_at, place_aligned, push_to, hinge_pressed, poured, inserted, covered, two_placed)
PREDICATE_ID = {fn.__name__: i for i, fn in enumerate(PREDICATES)}
assert len(OBJECTS) == len(SCENE.obj_body)


def check(features: dict, task) -> jax.Array:
    """() bool: the task's predicate on one episode's features (lax.switch on task.predicate)."""
    return jax.lax.switch(task.predicate, PREDICATES, features, task)
