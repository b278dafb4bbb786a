"""The simulated SO-101 behind LeRobot's robot interface, so the arm runner (tpflow_jax/arm) drives the
simulator exactly as it drives the real follower arm.

    robot = SimSO101Follower("tray_red_cube_a", cameras={"front": 96})
    robot.connect()                              # resets one episode (C-engine backend)
    obs = robot.get_observation()                # {"shoulder_pan.pos": deg, ..., "gripper.pos": 0..100, "front": (S, S, 3) uint8}
    robot.send_action({"shoulder_pan.pos": ..., ..., "gripper.pos": ...})   # absolute targets, LeRobot units
    robot.disconnect()

Units are LeRobot's `so101_follower` with `use_degrees=True` (envs/so101/constants.py); the actions
are the simulator's joint action mode. One control step of the simulator (0.1 s) per send_action.
"""
from __future__ import annotations

import jax
import numpy as np

from envs import tasks as task_registry
from envs.host import HostEnv
from envs.sim import EnvConfig, make_env
from envs.so101.constants import JOINT_NAMES, rad_to_lerobot


class SimSO101Follower:
    """One episode of `task` on the C-engine backend; `cameras` maps a camera name to its square size
    (the simulator renders its front camera; one camera at most)."""

    def __init__(self, task: str, cameras: dict[str, int] | None = None, seed: int = 0, randomize: bool = True):
        cameras = cameras or {}
        if len(cameras) > 1:
            raise ValueError(f"SimSO101Follower: cameras={cameras}; the simulator renders one camera")
        self.task_name, self.cameras, self.seed = task, dict(cameras), seed
        self.instruction = task_registry.get_spec(task).instruction
        self.max_steps = int(task_registry.get_task(task).max_steps)
        size = next(iter(cameras.values()), 0)
        self.env = HostEnv(make_env(EnvConfig(action_mode="joint", image_size=size, randomize=randomize)), 1)
        self.state = None

    @property
    def action_features(self) -> dict[str, type]:
        return {f"{j}.pos": float for j in JOINT_NAMES}

    @property
    def observation_features(self) -> dict:
        return self.action_features | {name: (s, s, 3) for name, s in self.cameras.items()}

    @property
    def is_connected(self) -> bool:
        return self.state is not None

    @property
    def episode_done(self) -> bool:
        return bool(np.asarray(self.state.done)[0])

    @property
    def success(self) -> bool:
        return bool(np.asarray(self.state.info["success"])[0])

    def connect(self) -> None:
        keys = jax.random.split(jax.random.PRNGKey(self.seed), 1)
        self.state = self.env.reset(keys, task_registry.stack_tasks([self.task_name]))

    def joint_positions(self) -> np.ndarray:
        """(6,) measured joints in LeRobot units (the simulated servos' present position)."""
        qpos = np.asarray(self.state.data.qpos, np.float64)[0, :6]
        return rad_to_lerobot(qpos)

    def get_observation(self) -> dict:
        obs = {f"{j}.pos": float(v) for j, v in zip(JOINT_NAMES, self.joint_positions())}
        for name in self.cameras:
            obs[name] = np.asarray(self.state.obs["image"])[0]
        return obs

    def sim_state(self) -> np.ndarray:
        """(10,) the simulator's own observation state (for checks of the runner's state builder)."""
        return np.asarray(self.state.obs["state"])[0]

    def send_action(self, action: dict) -> dict:
        target = np.asarray([[action[f"{j}.pos"] for j in JOINT_NAMES]], np.float32)
        self.state = self.env.step(self.state, target)
        return dict(action)

    def disconnect(self) -> None:
        self.state = None
