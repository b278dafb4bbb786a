"""The policy's observation state from the arm's joint readings, as the simulator computes it.

LeRobot's follower reports the 6 joints in LeRobot units; the policies are trained on the
simulator's state (envs/interface.py STATE_FIELDS): joints [rad], gripper opening [0, 1], the tool
point from forward kinematics [m] and the episode progress. Forward kinematics runs MuJoCo's C
engine on envs/so101/so101.xml (the same chain as the simulator; no jax).
"""
from __future__ import annotations

import mujoco
import numpy as np

from envs.interface import STATE_FIELDS
from envs.so101.constants import JOINT_LIMITS_RAD, JOINT_NAMES, SO101_XML_PATH, TOOL_SITE, lerobot_to_rad


class StateBuilder:
    """joints (6,) LeRobot units, step, max_steps -> state (10,) float32 in STATE_FIELDS order."""

    def __init__(self, state_fields):
        if tuple(state_fields) != STATE_FIELDS:
            raise ValueError(f"run-arm: the policy's observation.state fields are {list(state_fields)}; the SO-101 "
                             f"runner builds {list(STATE_FIELDS)} (the simulator's state)")
        self.model = mujoco.MjModel.from_xml_path(str(SO101_XML_PATH))
        self.data = mujoco.MjData(self.model)
        self.tool = self.model.site(TOOL_SITE).id

    def tool_position(self, q_rad: np.ndarray) -> np.ndarray:
        """(3,) tool point [m] in the base frame for the 6 joints q_rad [rad]."""
        self.data.qpos[:] = q_rad
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.tool].copy()

    def __call__(self, joints_lerobot, step: int, max_steps: int) -> np.ndarray:
        q = lerobot_to_rad(np.asarray(joints_lerobot, np.float64))
        lo, hi = JOINT_LIMITS_RAD[5]
        grip = (q[5] - lo) / (hi - lo)
        return np.concatenate([q[:5], [grip], self.tool_position(q), [step / max_steps]]).astype(np.float32)


def joints_from_observation(obs: dict) -> np.ndarray:
    """(6,) LeRobot units from a robot observation {"<joint>.pos": value, ...}."""
    missing = [f"{j}.pos" for j in JOINT_NAMES if f"{j}.pos" not in obs]
    if missing:
        raise ValueError(f"robot observation: missing {missing}; got keys {sorted(obs)}")
    return np.asarray([obs[f"{j}.pos"] for j in JOINT_NAMES], np.float64)
