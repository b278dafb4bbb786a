"""SO-101 joint vectors of LeRobot recordings: joint order, which units they are in, conversion to degrees.

LeRobot's `so101_follower` (`robots/so101_follower/so101_follower.py`, `motors/motors_bus.py`):
the five arm joints use `MotorNormMode.DEGREES`, `(raw - mid) * 360 / 4095` with mid the centre of
the calibrated range, when the robot is configured with `use_degrees=True`; otherwise (the
default) `MotorNormMode.RANGE_M100_100`, `(raw - min) / (max - min) * 200 - 100`, negated for
`drive_mode=1`. The gripper is `RANGE_0_100` in both modes. Both arm modes are zero at the range
centre, so a range value r is `r * (max - min) * 1.8 / 4095` degrees, with min/max the motor's
calibrated `range_min`/`range_max` ticks.

tpflow-jax trains in degrees (arm) and 0..100 (gripper): the units of the simulator's joint
actions (envs/so101/constants.py). Range recordings are converted with the ranges of a LeRobot
calibration file, or by default with the SO-101 MJCF joint ranges (the assumption that the arm was
calibrated over its full mechanical range). Neither info.json nor the data record the mode, so
`detect_units` infers it: an arm value beyond +-100 can only be degrees; when every arm value lies
within +-100 the recording is taken as range_m100_100 (LeRobot's default) and a warning says so.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from tpflow_jax.data.lerobot.table import LeRobotDatasetError, json_object

UNITS = ("degrees", "range_m100_100")
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")  # LeRobot order
FEATURE_NAMES = tuple(f"{j}.pos" for j in JOINTS)  # so101_follower's observation/action feature names
RANGE_LIMIT = 100.0  # |arm| in range_m100_100; gripper in 0..100 in both modes
DEGREES_LIMIT = 200.0  # no SO-101 joint turns further from its range centre
_TOL = 1e-3


def joint_order(names, where: str) -> np.ndarray:
    """Permutation p with x[..., p] in SO-101 order, from a feature's `names` (a list, or
    {"motors": [...]}) such as "shoulder_pan.pos", "shoulder_pan" or "main_shoulder_pan"."""
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        raise LeRobotDatasetError(f"{where}: 'names' is {names!r:.120}; expected the six SO-101 joint names "
                                  f"{list(FEATURE_NAMES)} (or data.joint_units=raw to use the vector as stored)")
    short = [n.removesuffix(".pos").removeprefix("main_") for n in names]
    if sorted(short) != sorted(JOINTS) or len(short) != len(JOINTS):
        raise LeRobotDatasetError(f"{where}: 'names' {names} are not the six SO-101 joints {list(FEATURE_NAMES)}; "
                                  "set data.joint_units=raw to use the vector as stored")
    return np.array([short.index(j) for j in JOINTS])


def degrees_per_range_unit(calibration: str | Path | None = None) -> np.ndarray:
    """(6,) factors turning range_m100_100 arm values into degrees (gripper: 1), from a LeRobot
    calibration JSON ({motor: {"range_min", "range_max", "drive_mode", ...}}) or, without one,
    from the SO-101 MJCF joint ranges."""
    if not calibration:
        from envs.so101.constants import JOINT_LIMITS_LEROBOT

        span = JOINT_LIMITS_LEROBOT[:5, 1] - JOINT_LIMITS_LEROBOT[:5, 0]  # LeRobot degrees
        return np.append(span / (2 * RANGE_LIMIT), 1.0)
    path = Path(calibration)
    if not path.is_file():
        raise LeRobotDatasetError(f"{path}: calibration file (data.calibration) not found")
    data = json_object(path.read_text("utf-8"), f"{path}: calibration file")
    scale = np.ones(len(JOINTS))
    for i, joint in enumerate(JOINTS[:5]):
        motor = data.get(joint)
        lo, hi = (motor or {}).get("range_min"), (motor or {}).get("range_max")
        if not (isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and hi > lo):
            raise LeRobotDatasetError(f"{path}: motor {joint!r} needs numeric 'range_min' < 'range_max', got "
                                      f"{motor!r:.120}")
        sign = -1.0 if motor.get("drive_mode") else 1.0
        scale[i] = sign * (hi - lo) * 1.8 / 4095
    return scale


def _spans(values: np.ndarray) -> tuple[float, int, float, float]:
    arm = np.abs(values[:, :5])
    j = int(np.argmax(arm.max(0)))
    return float(arm[:, j].max()), j, float(values[:, 5].min()), float(values[:, 5].max())


def check_units(values: np.ndarray, units: str, where: str) -> None:
    """Raise if (n, 6) SO-101-ordered values cannot be in `units`."""
    arm, j, g_lo, g_hi = _spans(values)
    if g_lo < -_TOL or g_hi > RANGE_LIMIT + _TOL:
        raise LeRobotDatasetError(f"{where}: gripper values span [{g_lo:.4g}, {g_hi:.4g}], expected LeRobot's "
                                  "RANGE_0_100 (0..100); set data.joint_units=raw to use the vectors as stored")
    limit = RANGE_LIMIT if units == "range_m100_100" else DEGREES_LIMIT
    if arm > limit + _TOL:
        raise LeRobotDatasetError(f"{where}: joint {JOINTS[j]!r} reaches |{arm:.4g}|, impossible in {units} "
                                  f"(|value| <= {limit:g}); check data.joint_units")


def detect_units(values: np.ndarray, where: str) -> str:
    """'degrees' or 'range_m100_100' for (n, 6) SO-101-ordered joint values (see the module docstring)."""
    arm, j, _, _ = _spans(values)
    units = "degrees" if arm > RANGE_LIMIT + _TOL else "range_m100_100"
    check_units(values, units, where)
    if units == "range_m100_100":
        warnings.warn(f"{where}: every arm joint value lies within [-100, 100] (largest |{JOINTS[j]}| = {arm:.4g}): "
                      "assuming range_m100_100 (LeRobot so101_follower's default, use_degrees=False); set "
                      "data.joint_units=degrees if it was recorded with use_degrees=True", stacklevel=3)
    return units


def to_degrees(x: np.ndarray, units: str, scale: np.ndarray) -> np.ndarray:
    """(..., 6) SO-101 values in `units` -> degrees (arm) and 0..100 (gripper), float32."""
    x = np.asarray(x, np.float64)
    return (x * scale if units == "range_m100_100" else x).astype(np.float32)


def from_degrees(x: np.ndarray, units: str, scale: np.ndarray) -> np.ndarray:
    """Inverse of to_degrees: model outputs in degrees -> the robot's units, float32."""
    x = np.asarray(x, np.float64)
    return (x / scale if units == "range_m100_100" else x).astype(np.float32)
