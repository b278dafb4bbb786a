"""Tests for the SO-101 MJCF (envs/so101), its constants, JAX FK/IK and MJX stepping (CPU, fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest


import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from envs.so101 import constants as C  # noqa: E402
from envs.so101 import kinematics as K  # noqa: E402

# Published ranges [rad]: latest TheRobotStudio/SO-ARM100 Simulation/SO101/so101_new_calib.urdf.
PUBLISHED_RANGES_RAD = {
    "shoulder_pan": (-1.91986, 1.91986),
    "shoulder_lift": (-1.74533, 1.74533),
    "elbow_flex": (-1.69, 1.69),
    "wrist_flex": (-1.65806, 1.65806),
    "wrist_roll": (-2.74385, 2.84121),
    "gripper": (-0.174533, 1.74533),
}


@pytest.fixture(scope="module")
def arm():
    model = mujoco.MjModel.from_xml_path(str(C.SO101_XML_PATH))
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def scene():
    return mujoco.MjModel.from_xml_path(str(C.SCENE_XML_PATH))


def _site_pose(model, data, q6):
    data.qpos[:6] = q6
    mujoco.mj_kinematics(model, data)
    sid = model.site(C.TOOL_SITE).id
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()


def test_xml_loads_alone(arm, scene):
    model, _ = arm
    assert model.nq == 6 and model.nu == 6 and model.nmeshvert == 0
    assert scene.nq == 6 + 7 and scene.camera("front").id >= 0
    assert scene.body("cube").mass[0] == pytest.approx(0.03)
    assert np.allclose(scene.geom("cube").size, 0.015)


def test_joint_names_and_order(arm):
    model, _ = arm
    names = tuple(model.joint(i).name for i in range(model.njnt))
    assert names == C.JOINT_NAMES == (
        "shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
    assert tuple(model.actuator(i).name for i in range(model.nu)) == C.JOINT_NAMES
    assert list(model.actuator_trnid[:, 0]) == list(range(6))


def test_joint_ranges_within_published(arm):
    model, _ = arm
    for i, name in enumerate(C.JOINT_NAMES):
        lo, hi = PUBLISHED_RANGES_RAD[name]
        assert lo - 1e-6 <= model.jnt_range[i, 0] < model.jnt_range[i, 1] <= hi + 1e-6
        assert np.allclose(model.actuator_ctrlrange[i], model.jnt_range[i])
    # zero = middle of range for all joints except the CAD roll offset (0.0487 rad) and gripper
    mids = C.JOINT_LIMITS_RAD.mean(axis=1)
    assert np.allclose(mids[:4], 0.0) and abs(mids[4] - 0.04868) < 1e-3


def test_servo_limits_and_no_meshes(arm):
    model, _ = arm
    tau = [C.STS3215_STALL_TORQUE_NM] * 5 + [C.GRIPPER_TORQUE_LIMIT_NM]
    assert np.allclose(model.actuator_forcerange, np.stack([-np.array(tau), tau], axis=1))
    assert all(model.actuator_forcelimited)
    primitives = {int(g) for g in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE)}
    assert {int(t) for t in model.geom_type} <= primitives
    colliding = [model.geom(i).name for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i]]
    assert sorted(colliding) == ["fixed_pad", "moving_pad"]


def test_collision_filter(scene):
    """Only object-table, object-object and object-pad pairs can ever collide."""
    m = scene

    def can(a, b):
        ia, ib = m.geom(a).id, m.geom(b).id
        return bool(m.geom_contype[ia] & m.geom_conaffinity[ib] or m.geom_contype[ib] & m.geom_conaffinity[ia])

    assert can("cube", "table") and can("cube", "fixed_pad") and can("cube", "moving_pad")
    assert not can("fixed_pad", "table") and not can("fixed_pad", "moving_pad")


def test_baseframe_at_origin(arm):
    model, data = arm
    data.qpos[:] = 0.0
    mujoco.mj_kinematics(model, data)
    assert np.allclose(data.site_xpos[model.site(C.BASE_SITE).id], 0.0)
    assert np.allclose(data.site_xmat[model.site(C.BASE_SITE).id], np.eye(3).ravel())


def test_fk_matches_mujoco(arm):
    model, data = arm
    rng = np.random.default_rng(0)
    lo, hi = C.JOINT_LIMITS_RAD.T
    fk = jax.jit(K.fk)
    qs = [np.zeros(6), C.HOME_QPOS_RAD, lo, hi] + [rng.uniform(lo, hi) for _ in range(8)]
    for q in qs:
        pos, rot = _site_pose(model, data, q)
        jpos, jrot = fk(jnp.asarray(q[:5], jnp.float32))
        assert np.abs(np.asarray(jpos) - pos).max() < 1e-5
        assert np.abs(np.asarray(jrot) - rot).max() < 1e-5


def test_fk_zero_pose_hand_derived():
    """q = 0 ("L" pose): link offsets of so101.xml rotated into the world frame by hand.

    Body rotations at q = 0: shoulder = Ry(pi); upper_arm: shoulder_lift axis = world +y,
    its x-axis = world -z; lower_arm: forearm x-axis = world -x; wrist = upper_arm; gripper:
    roll axis = world -x with a CAD roll offset delta = -0.0486795 rad about it.
    """
    d = -0.0486795
    px, py, pz = -0.0079, -0.000218121, -0.0981274  # gripperframe in the gripper body
    expected = (
        np.array([0.0388353, 0.0, 0.0624])  # base -> shoulder
        + np.array([0.0303992, -0.0182778, 0.0542])  # shoulder -> upper_arm (Ry(pi) applied)
        + np.array([0.028, 0.0, 0.11257])  # upper_arm -> lower_arm: 11.3 cm straight up
        + np.array([0.1349, 0.0, 0.0052])  # lower_arm -> wrist: 13.5 cm forward
        + np.array([0.0611, 0.0181, 0.0])  # wrist -> gripper
        # gripper -> fixed jaw tip: world = [[0,0,-1],[0,1,0],[1,0,0]] @ Rz(d) @ p
        + np.array([-pz, px * math.sin(d) + py * math.cos(d), px * math.cos(d) - py * math.sin(d)])
    )
    assert np.allclose(expected, [0.3913619, -1.1246e-05, 0.2264687], atol=1e-6)
    pos, rot = K.fk(jnp.zeros(5))
    assert np.abs(np.asarray(pos) - expected).max() < 1e-6
    assert np.allclose(np.asarray(rot)[:, 2], [1.0, 0.0, 0.0], atol=1e-6)  # approach = +x (forward)


def test_ik_converges():
    step_pos = jax.jit(lambda q, t: K.dls_ik_step(q, t, None, 1e-2))
    step_pose = jax.jit(lambda q, t, r: K.dls_ik_step(q, t, r, 1e-2))
    q0 = jnp.asarray(C.HOME_QPOS_RAD[:5], jnp.float32)
    for q_star in (np.radians([20.0, 10.0, -20.0, 60.0, 30.0]), np.radians([-35.0, -30.0, 40.0, 70.0, -45.0])):
        t_pos, t_rot = K.fk(jnp.asarray(q_star, jnp.float32))
        q = q0
        for n in range(50):
            q = step_pos(q, t_pos)
            if np.linalg.norm(np.asarray(K.fk(q)[0] - t_pos)) < 1e-3:
                break
        assert np.linalg.norm(np.asarray(K.fk(q)[0] - t_pos)) < 1e-3, n
        q = K.ik_solve(q0, t_pos, t_rot, steps=50)  # full (reachable) pose
        pos, rot = K.fk(q)
        assert np.linalg.norm(np.asarray(pos - t_pos)) < 1e-3
        assert np.abs(np.asarray(rot - t_rot)).max() < 1e-2
    # straight-down grasp pose above the cube
    down = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    target = jnp.array([0.22, 0.0, 0.03])
    q = q0
    for _ in range(50):
        q = step_pose(q, target, down)
    assert np.linalg.norm(np.asarray(K.fk(q)[0] - target)) < 1e-3


def test_lerobot_conversion_roundtrip():
    q = np.stack([np.zeros(6), C.HOME_QPOS_RAD, C.JOINT_LIMITS_RAD[:, 0], C.JOINT_LIMITS_RAD[:, 1]])
    lr = C.rad_to_lerobot(q)
    assert np.allclose(C.lerobot_to_rad(lr), q)
    assert np.allclose(lr[0, :5], 0.0)  # sim zero = LeRobot 0 deg (middle of range)
    assert lr[2, 5] == pytest.approx(0.0) and lr[3, 5] == pytest.approx(100.0)  # gripper closed/open
    assert C.rad_to_lerobot(np.array([math.pi / 2] * 6))[0] == pytest.approx(90.0 * 4096 / 4095)
    assert np.allclose(C.JOINT_LIMITS_LEROBOT[5], [0.0, 100.0])
    # jax-compatible
    assert np.allclose(jax.jit(C.rad_to_lerobot)(jnp.asarray(q)), lr, atol=1e-4)


def test_position_actuators_hold_pose_under_gravity(scene):
    model = scene
    data = mujoco.MjData(model)
    data.qpos[:6] = C.HOME_QPOS_RAD
    data.ctrl[:] = C.HOME_QPOS_RAD
    mujoco.mj_forward(model, data)
    for _ in range(int(round(1.0 / model.opt.timestep))):
        mujoco.mj_step(model, data)
    err = np.abs(data.qpos[:6] - C.HOME_QPOS_RAD)
    print(f"\nhold error after 1 s [deg]: {np.degrees(err).round(3)}")
    # kp = 18 N*m/rad gives a realistic ~1 deg gravity sag on shoulder/elbow at home.
    assert err.max() < math.radians(2.0)
    assert np.abs(data.qvel[:6]).max() < 0.02
    assert np.linalg.norm(data.body("cube").xpos - [0.22, 0.0, 0.015]) < 2e-3  # cube rests on table


def test_grasp_and_lift_cube(scene):
    """Pads vs cube contacts: close on the 3 cm cube with fingers down and lift it 9 cm."""
    model = scene
    data = mujoco.MjData(model)
    data.qpos[:6] = C.HOME_QPOS_RAD
    data.ctrl[:] = C.HOME_QPOS_RAD
    down = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    ik = jax.jit(lambda q, t: K.ik_solve(q, t, down, steps=50))
    q = jnp.asarray(C.HOME_QPOS_RAD[:5])
    # fixed-jaw tip 5 mm behind the cube's -x face, tip 12 mm above the table
    for target, grip_deg, secs in [((0.2, 0, 0.06), 45, 1.0), ((0.2, 0, 0.012), 45, 1.0),
                                   ((0.2, 0, 0.012), -10, 1.0), ((0.2, 0, 0.10), -10, 1.5)]:
        q = ik(q, jnp.array(target))
        data.ctrl[:5] = np.asarray(q)
        data.ctrl[5] = math.radians(grip_deg)
        for _ in range(int(secs / model.opt.timestep)):
            mujoco.mj_step(model, data)
    assert data.body("cube").xpos[2] > 0.08
    assert math.radians(5) < data.qpos[5] < math.radians(20)  # jaws stopped by the 3 cm cube
