"""Small rotation helpers (pure JAX, single poses; vmap for batches). Quaternions are MuJoCo's (w, x, y, z)."""
from __future__ import annotations

import jax.numpy as jnp

DOWN = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
"""Tool-site rotation with the fingers pointing straight down and the jaws closing along world +x."""


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def tool_rotation(yaw, pitch):
    """(3, 3) tool-site rotation: fingers down, turned by `yaw` about world z, tilted by `pitch`."""
    return rot_z(yaw) @ rot_y(pitch) @ DOWN


def yaw_quat(yaw):
    """(4,) quaternion of a rotation by `yaw` about world z."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


def quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_yaw(q):
    """Yaw [rad] of the body x axis projected on the table, (...,) from quaternions (..., 4)."""
    m = quat_to_mat(q)
    return jnp.arctan2(m[..., 1, 0], m[..., 0, 0])


def quat_up(q):
    """(..., 3) world direction of the body z axis."""
    return quat_to_mat(q)[..., :, 2]


def wrap_quarter(a):
    """Angle folded into [-pi/4, pi/4) (yaw of a body with 90-degree symmetry)."""
    return (a + jnp.pi / 4) % (jnp.pi / 2) - jnp.pi / 4


def wrap_pi(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def axis_angle_to_mat(w):
    """(3, 3) rotation exp([w]x) for an axis-angle vector w (3,) [rad]; safe at w = 0."""
    theta = jnp.sqrt(jnp.sum(w * w) + 1e-12)
    k = w / theta
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(theta) * kx + (1.0 - jnp.cos(theta)) * (kx @ kx)


def mat_to_axis_angle(r):
    """Axis-angle vector (3,) of a rotation matrix (3, 3) with angle < pi."""
    cos = jnp.clip((jnp.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = jnp.arccos(cos)
    v = jnp.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v * jnp.where(theta < 1e-4, 0.5, theta / (2.0 * jnp.sin(jnp.maximum(theta, 1e-4))))
