"""Pure-JAX forward kinematics and damped-least-squares IK for the SO-101 tool site.

The chain (body pos/quat, joint axes, tool-site pose) is read from ``so101.xml`` at import, so
there are no kinematic numbers here. Frames: world = so101.xml world = base mount frame
(``baseframe`` site at the origin). Units: m, rad. ``q`` is the 5 arm joints
(shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll), shape (5,).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.so101.constants import ARM_JOINT_NAMES, JOINT_LIMITS_RAD, SO101_XML_PATH, TOOL_SITE


def _quat_to_mat_np(q: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=np.float64))
    return mat.reshape(3, 3)


def _load_chain():
    model = mujoco.MjModel.from_xml_path(str(SO101_XML_PATH))
    site = model.site(TOOL_SITE)
    # Bodies from the tool-site body up to the world, then reversed: base .. gripper.
    bodies, b = [], int(site.bodyid[0])
    while b != 0:
        bodies.append(b)
        b = int(model.body_parentid[b])
    bodies = bodies[::-1]
    joints = [model.joint(n) for n in ARM_JOINT_NAMES]
    # Every arm joint must sit at its body origin, one hinge per body below the base.
    assert [int(model.jnt_bodyid[j.id]) for j in joints] == bodies[1:]
    assert np.allclose([model.jnt_pos[j.id] for j in joints], 0.0)
    body_pos = np.stack([model.body_pos[b] for b in bodies])  # (6, 3)
    body_rot = np.stack([_quat_to_mat_np(model.body_quat[b]) for b in bodies])  # (6, 3, 3)
    axes = np.stack([model.jnt_axis[j.id] for j in joints])  # (5, 3)
    return body_pos, body_rot, axes, np.array(model.site_pos[site.id]), _quat_to_mat_np(model.site_quat[site.id])


_BODY_POS, _BODY_ROT, _AXES, _SITE_POS, _SITE_ROT = _load_chain()
ARM_LIMITS_RAD = JOINT_LIMITS_RAD[:5]  # (5, 2)


def _axis_angle_mat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues rotation matrix (3, 3) for unit ``axis`` (3,) and ``angle`` [rad]."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def fk(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Tool-site (``gripperframe``) pose for arm joints ``q`` (5,) [rad].

    Returns ``(pos (3,) [m], rotmat (3, 3))`` in the base/world frame; columns of ``rotmat`` are
    the site axes (z = approach direction along the fingers).
    """
    q = jnp.asarray(q)
    pos = jnp.asarray(_BODY_POS[0], q.dtype)
    rot = jnp.asarray(_BODY_ROT[0], q.dtype)
    for i in range(5):
        pos = pos + rot @ _BODY_POS[i + 1]
        rot = rot @ _BODY_ROT[i + 1] @ _axis_angle_mat(jnp.asarray(_AXES[i], q.dtype), q[i])
    return pos + rot @ _SITE_POS, rot @ _SITE_ROT


def fk_pos(q: jax.Array) -> jax.Array:
    """Tool-site position (3,) [m] for arm joints ``q`` (5,) [rad]."""
    return fk(q)[0]


def _orientation_error(rot: jax.Array, target: jax.Array) -> jax.Array:
    """Small-angle rotation vector (3,) [rad] taking ``rot`` to ``target`` (both (3, 3))."""
    return 0.5 * jnp.sum(jnp.cross(rot.T, target.T), axis=0)


def dls_ik_step(
    q: jax.Array,
    target_pos: jax.Array,
    target_rotmat: jax.Array | None = None,
    damping: float = 1e-2,
    rot_weight: float = 0.1,
    max_step: float = 0.5,
) -> jax.Array:
    """One damped-least-squares IK step; jit/vmap friendly.

    Args:
      q: (5,) arm joints [rad].
      target_pos: (3,) tool-site target [m] in the base frame.
      target_rotmat: optional (3, 3) target site rotation; ``None`` = position only.
        A 5-DOF arm cannot reach every orientation: the step is the damped least-squares compromise.
      damping: lambda [m] of dq = J^T (J J^T + lambda^2 I)^-1 e.
      rot_weight: metres per radian used to weight the orientation error against position.
      max_step: largest allowed |dq| (inf-norm) [rad] per step.
    Returns:
      (5,) updated joints [rad], clipped to the joint limits.
    """
    q = jnp.asarray(q)
    target_pos = jnp.asarray(target_pos, q.dtype)

    if target_rotmat is None:

        def residual(qq):
            return target_pos - fk_pos(qq)

    else:
        target_rotmat = jnp.asarray(target_rotmat, q.dtype)

        def residual(qq):
            p, r = fk(qq)
            return jnp.concatenate([target_pos - p, rot_weight * _orientation_error(r, target_rotmat)])

    err = residual(q)
    jac = -jax.jacfwd(residual)(q)  # (m, 5), d(fk)/dq
    m = jac.shape[0]
    dq = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * jnp.eye(m, dtype=q.dtype), err)
    dq = dq * jnp.minimum(1.0, max_step / (jnp.max(jnp.abs(dq)) + 1e-12))
    lo = jnp.asarray(ARM_LIMITS_RAD[:, 0], q.dtype)
    hi = jnp.asarray(ARM_LIMITS_RAD[:, 1], q.dtype)
    return jnp.clip(q + dq, lo, hi)


def ik_solve(
    q0: jax.Array,
    target_pos: jax.Array,
    target_rotmat: jax.Array | None = None,
    steps: int = 50,
    damping: float = 1e-2,
    rot_weight: float = 0.1,
) -> jax.Array:
    """Run ``steps`` DLS IK steps from ``q0`` (5,) [rad]; returns (5,) joints [rad]."""

    def body(_, q):
        return dls_ik_step(q, target_pos, target_rotmat, damping, rot_weight)

    return jax.lax.fori_loop(0, steps, body, jnp.asarray(q0))
