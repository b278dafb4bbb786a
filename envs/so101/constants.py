"""SO-101 constants: joint names/limits, LeRobot unit conversion, home pose, STS3215 servo specs.

Joint limits are read from ``so101.xml`` (single source of truth). Conventions (see README.md):

* sim joint angles are radians, zero = middle of range ("new calibration" URDF zero pose);
* LeRobot ``so101_follower`` with ``use_degrees=True``: the 5 arm joints are
  ``MotorNormMode.DEGREES`` = ``(raw - (min+max)/2) * 360 / 4095`` (note 4095, not 4096:
  LeRobot degrees are 4096/4095 times true degrees), the gripper is ``RANGE_0_100`` =
  ``(raw - min) / (max - min) * 100`` with 0 = closed, 100 = open. We assume the recorded
  gripper range equals the MJCF gripper range (-10 deg .. 100 deg).
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

SO101_XML_PATH = Path(__file__).with_name("so101.xml")
SCENE_XML_PATH = Path(__file__).with_name("scene.xml")

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
    "gripper",
)
ARM_JOINT_NAMES = JOINT_NAMES[:5]
GRIPPER_JOINT_NAME = JOINT_NAMES[5]
N_JOINTS = len(JOINT_NAMES)
N_ARM_JOINTS = len(ARM_JOINT_NAMES)

BASE_SITE = "baseframe"
TOOL_SITE = "gripperframe"

# --- STS3215 (Feetech C018, 12 V, 1/345 gear) datasheet values -------------------------------
STS3215_STALL_TORQUE_NM = 2.94  # 30 kg*cm at 12 V
STS3215_NO_LOAD_SPEED_RAD_S = 45.0 * 2.0 * math.pi / 60.0  # 45 rpm = 0.222 s / 60 deg
STS3215_RESOLUTION_TICKS = 4096  # 12-bit magnetic encoder, ticks per revolution
STS3215_BACKLASH_RAD = math.radians(0.5)  # datasheet <= 0.5 deg (measured ~1 deg), not modelled
LEROBOT_P_COEFFICIENT = 16  # LeRobot so101_follower.configure() (firmware default 32)
LEROBOT_GRIPPER_TORQUE_FRACTION = 0.5  # LeRobot writes gripper Max_Torque_Limit = 500 / 1000
GRIPPER_TORQUE_LIMIT_NM = STS3215_STALL_TORQUE_NM * LEROBOT_GRIPPER_TORQUE_FRACTION


def _load_limits() -> np.ndarray:
    model = mujoco.MjModel.from_xml_path(str(SO101_XML_PATH))
    names = tuple(model.joint(i).name for i in range(model.njnt))
    if names != JOINT_NAMES:
        raise RuntimeError(f"so101.xml joint order {names} != {JOINT_NAMES}")
    return np.array(model.jnt_range, dtype=np.float64)


JOINT_LIMITS_RAD: np.ndarray = _load_limits()
"""(6, 2) [lower, upper] joint limits in rad, order JOINT_NAMES (from so101.xml)."""

LEROBOT_DEG_PER_RAD = (180.0 / math.pi) * STS3215_RESOLUTION_TICKS / (STS3215_RESOLUTION_TICKS - 1)
"""LeRobot DEGREES units per sim radian (raw tick * 360/4095 convention)."""

_GRIPPER_LO, _GRIPPER_HI = JOINT_LIMITS_RAD[5]
# Per-joint affine map: lerobot = (q_rad - _OFFSET_RAD) * _SCALE. Works on numpy and jax arrays.
_OFFSET_RAD = np.array([0.0] * 5 + [_GRIPPER_LO])
_SCALE = np.array([LEROBOT_DEG_PER_RAD] * 5 + [100.0 / (_GRIPPER_HI - _GRIPPER_LO)])


def rad_to_lerobot(q_rad):
    """Sim joint angles (..., 6) [rad] -> LeRobot units (..., 6): 5 x deg, gripper 0..100 (no clip)."""
    return (q_rad - _OFFSET_RAD) * _SCALE


def lerobot_to_rad(q_lerobot):
    """LeRobot units (..., 6) (5 x deg, gripper 0..100) -> sim joint angles (..., 6) [rad]."""
    return q_lerobot / _SCALE + _OFFSET_RAD


JOINT_LIMITS_LEROBOT: np.ndarray = rad_to_lerobot(JOINT_LIMITS_RAD.T).T
"""(6, 2) joint limits in LeRobot units (deg for the arm, 0..100 for the gripper)."""

HOME_QPOS_RAD = np.radians([0.0, -12.0, 12.0, 90.0, 0.0, 0.0])
"""(6,) home pose [rad] (= 0, -12, 12, 90, 0, 0 deg): tool ~8 cm above the table at x ~ 0.2 m,
fingers pointing straight down, gripper at its CAD zero (LeRobot ~9 / 100)."""
HOME_QPOS_LEROBOT = rad_to_lerobot(HOME_QPOS_RAD)
