"""The observation and action layout of the SO-101 simulator, which the real-arm runner
(tpflow_jax/arm) rebuilds from LeRobot's joint readings. Numpy only (no jax, no MJX).

state (STATE_DIM = 10): 5 arm joints [rad], gripper opening in [0, 1] (LeRobot gripper / 100),
tool point (gripperframe) xyz [m] in the base frame, episode progress t / max_steps.
actions: `joint` (6) absolute targets in LeRobot units; `ee` (7) tool-point deltas (envs/sim.py).
"""
from envs.so101.constants import JOINT_NAMES

STATE_DIM = 10
ACTION_DIM = {"joint": 6, "ee": 7}
STATE_FIELDS = ("shoulder_pan_rad", "shoulder_lift_rad", "elbow_flex_rad", "wrist_flex_rad", "wrist_roll_rad",
                "gripper_open_01", "tool_x_m", "tool_y_m", "tool_z_m", "progress")
ACTION_FIELDS = {"joint": tuple(f"{n}_lerobot" for n in JOINT_NAMES),
                 "ee": ("dx_m", "dy_m", "dz_m", "drx_rad", "dry_rad", "drz_rad", "gripper_01")}
