"""Phase-structured scripted expert: follows a task's waypoint `Program` with IK, one pure function.

Each waypoint's target pose is read from its anchor (object, fixture or hinged part) when the
waypoint starts; the commanded tool pose then moves from where it was to the target along a
smoothstep over the waypoint's duration, scaled by a per-episode speed factor, with per-episode
waypoint jitter: demonstrations of one task differ. If the manipulated object moves more than
`REGRASP_DIST` from where it was when an approach waypoint latched it (a bump or a slip), the expert
goes back to that approach waypoint: the corrective behaviour of the contact/correction demos.
The output action is in the environment's action mode; the phase label is recorded per step.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs import geometry as G
from envs.precision import full_precision
from envs.predicates import scene_features
from envs.scene import N_FIX, N_OBJ, SCENE, Scene
from envs.so101 import constants as C
from envs.so101 import kinematics as K
from envs.task import HINGE0, NO_DIR, PHASE, YAW_ANCHOR, YAW_RADIAL, Program

REGRASP_DIST = 0.012  # m
_SPEED_RANGE = (0.85, 1.2)


@struct.dataclass
class ExpertState:
    """index () int32 waypoint; progress () in [0, 1]; start_pos (3,) / start_yaw / start_pitch /
    start_grip: the commanded pose when the waypoint began; target_* likewise for its end;
    latched (3,) anchor position when the waypoint began; cmd_* the current commanded pose;
    speed () per-episode speed factor; jitter (P, 3) per-episode waypoint offsets [m]."""

    index: jax.Array
    progress: jax.Array
    start_pos: jax.Array
    start_yaw: jax.Array
    start_pitch: jax.Array
    start_grip: jax.Array
    target_pos: jax.Array
    target_yaw: jax.Array
    target_pitch: jax.Array
    target_grip: jax.Array
    latched: jax.Array
    cmd_pos: jax.Array
    cmd_yaw: jax.Array
    cmd_pitch: jax.Array
    cmd_grip: jax.Array
    speed: jax.Array
    jitter: jax.Array
    regrasp_from: jax.Array


def _anchor_pose(f: dict, anchor):
    """(position (3,), frame yaw ()) of a waypoint anchor (objects' yaw folded by their symmetry)."""
    obj = jnp.clip(anchor, 0, N_OBJ - 1)
    fix = jnp.clip(anchor - N_OBJ, 0, N_FIX - 1)
    hinge_body = jnp.clip(anchor - HINGE0, 0, 1)
    hinge_fix = jnp.asarray(SCENE.hinge_fixture)[hinge_body]  # book, stapler: the hinged part's fixture
    pos = jnp.where(anchor < 0, jnp.zeros(3),
                    jnp.where(anchor < N_OBJ, f["obj_pos"][obj],
                              jnp.where(anchor < HINGE0, f["fix_pos"][fix], f["fix_pos"][hinge_fix])))
    yaw = jnp.where(anchor < 0, 0.0,
                    jnp.where(anchor < N_OBJ, G.wrap_quarter(f["obj_yaw"][obj]),
                              jnp.where(anchor < HINGE0, f["fix_yaw"][fix], f["fix_yaw"][hinge_fix])))
    return pos, yaw


def _targets(f: dict, prog: Program, i, jitter, cmd_pos):
    """Target (pos (3,), yaw, pitch, grip) and latched anchor position of waypoint i."""
    anchor = prog.anchor[i]
    apos, ayaw = _anchor_pose(f, anchor)
    p_from, _ = _anchor_pose(f, prog.dir_from[i])
    p_to, _ = _anchor_pose(f, prog.dir_to[i])
    ayaw = jnp.where(prog.dir_from[i] != NO_DIR, jnp.arctan2(p_to[1] - p_from[1], p_to[0] - p_from[0]), ayaw)
    pos = apos + G.rot_z(ayaw) @ prog.offset[i] + jitter[i]
    radial = jnp.arctan2(pos[1], pos[0])
    yaw = prog.yaw[i] + jnp.where(prog.yaw_mode[i] == YAW_ANCHOR, ayaw,
                                  jnp.where(prog.yaw_mode[i] == YAW_RADIAL, radial, 0.0))
    return pos, yaw, prog.pitch[i], prog.grip[i], apos


@full_precision
def init(rng, state, program: Program, style: bool = True, scene: Scene = SCENE) -> ExpertState:
    """Expert state for a fresh env `state` of `scene` (one episode). style=False: nominal speed, no jitter."""
    k1, k2 = jax.random.split(rng)
    speed = jnp.where(style, jax.random.uniform(k1, (), minval=_SPEED_RANGE[0], maxval=_SPEED_RANGE[1]), 1.0)
    jitter = jnp.where(style, jax.random.normal(k2, program.offset.shape) * program.noise[:, None], 0.0)
    pos = state.info["ee_pos"]
    yaw = jnp.arctan2(-state.info["ee_rot"][1, 0], -state.info["ee_rot"][0, 0])
    lo, hi = C.JOINT_LIMITS_RAD[5]
    grip = (state.info["ctrl"][5] - lo) / (hi - lo)
    f = scene_features(state.data, scene)
    tpos, tyaw, tpitch, tgrip, apos = _targets(f, program, 0, jitter, pos)
    z = jnp.zeros(())
    return ExpertState(index=jnp.zeros((), jnp.int32), progress=z, start_pos=pos, start_yaw=yaw, start_pitch=z,
                       start_grip=grip, target_pos=tpos, target_yaw=tyaw, target_pitch=tpitch, target_grip=tgrip,
                       latched=apos, cmd_pos=pos, cmd_yaw=yaw, cmd_pitch=z, cmd_grip=grip, speed=speed,
                       jitter=jitter, regrasp_from=jnp.full((), -1, jnp.int32))


def _begin(es: ExpertState, f, prog, i) -> ExpertState:
    tpos, tyaw, tpitch, tgrip, apos = _targets(f, prog, i, es.jitter, es.cmd_pos)
    # shortest yaw path
    tyaw = es.cmd_yaw + G.wrap_pi(tyaw - es.cmd_yaw)
    return es.replace(index=i, progress=jnp.zeros(()), start_pos=es.cmd_pos, start_yaw=es.cmd_yaw,
                      start_pitch=es.cmd_pitch, start_grip=es.cmd_grip, target_pos=tpos, target_yaw=tyaw,
                      target_pitch=tpitch, target_grip=tgrip, latched=apos)


@full_precision
def act(es: ExpertState, state, program: Program, target_obj, env_config):
    """One control step: (action (d_a,), new expert state, phase label () int32)."""
    f = scene_features(state.data, env_config.scene)
    prog = program
    i = es.index
    # corrective behaviour: the object moved away from where the approach latched it
    label = prog.label[i]
    approaching = (label == PHASE["approach"]) | (label == PHASE["pre_grasp"])
    obj_pos = f["obj_pos"][target_obj]
    anchored = prog.anchor[i] == target_obj
    moved = anchored & approaching & (jnp.linalg.norm(obj_pos[:2] - es.latched[:2]) > REGRASP_DIST)
    restart = jnp.where(es.regrasp_from >= 0, es.regrasp_from, i)
    es = jax.lax.cond(moved, lambda e: _begin(e, f, prog, restart).replace(regrasp_from=restart),
                      lambda e: e, es)
    i = es.index
    steps = jnp.maximum(prog.steps[i], 1).astype(jnp.float32) * es.speed
    progress = jnp.minimum(es.progress + 1.0 / steps, 1.0)
    a = progress * progress * (3.0 - 2.0 * progress)  # smoothstep
    es = es.replace(progress=progress, cmd_pos=es.start_pos + a * (es.target_pos - es.start_pos),
                    cmd_yaw=es.start_yaw + a * (es.target_yaw - es.start_yaw),
                    cmd_pitch=es.start_pitch + a * (es.target_pitch - es.start_pitch),
                    cmd_grip=es.start_grip + jnp.minimum(1.0, 2.0 * progress) * (es.target_grip - es.start_grip))
    label = prog.label[i]
    # advance to the next waypoint (the last one holds)
    nxt = jnp.minimum(i + 1, prog.n - 1)
    es = jax.lax.cond((progress >= 1.0) & (nxt > i), lambda e: _begin(e, f, prog, nxt), lambda e: e, es)
    return command_to_action(state, es, env_config), es, label


def command_to_action(state, es: ExpertState, cfg) -> jax.Array:
    """The env action (mode of EnvConfig `cfg`) reaching the expert's commanded tool pose."""
    rot = G.tool_rotation(es.cmd_yaw, es.cmd_pitch)
    if cfg.action_mode == "joint":
        from envs.sim import ARM_HI, ARM_LO

        arm = K.ik_solve(state.info["ctrl"][:5], es.cmd_pos, rot, steps=8)
        grip = ARM_LO[5] + es.cmd_grip * (ARM_HI[5] - ARM_LO[5])
        return C.rad_to_lerobot(jnp.concatenate([arm, grip[None]])).astype(jnp.float32)
    dpos = (es.cmd_pos - state.info["ee_pos"]) / cfg.ee_max_pos
    drot = G.mat_to_axis_angle(rot @ state.info["ee_rot"].T) / cfg.ee_max_rot
    return jnp.concatenate([jnp.clip(dpos, -1, 1), jnp.clip(drot, -1, 1), es.cmd_grip[None]]).astype(jnp.float32)
