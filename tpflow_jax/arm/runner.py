"""The control loop of `tpflow-jax run-arm`: LeRobot robot interface in, either policy (JAX or torch).

Per step: read the robot, build the LeRobot batch (the simulator's state from the joints, the camera
frame at the policy's size, the instruction), `select_action` (a new chunk every n_action_steps),
clamp to the joint limits, send, log the step's latencies (JSON lines), keep the period (10 Hz).
Safe start: the first action is reached by a slow ramp (at most `start_step` per joint and step).
Any exception or Ctrl-C stops sending and disconnects the robot (LeRobot then disables torque).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from envs.so101.constants import JOINT_LIMITS_LEROBOT, JOINT_NAMES
from tpflow_jax.arm.robots import fit_image
from tpflow_jax.arm.state import StateBuilder, joints_from_observation
from tpflow_jax.policy_io import STATE_KEY, TASK_KEY, image_key, to_numpy


@dataclasses.dataclass(frozen=True)
class ArmSettings:
    hz: float = 10.0
    max_steps: int = 300  # episode length: the state's progress feature is step / max_steps
    start_step: float = 2.0  # safe start: largest joint change per control step (deg; gripper 0..100)
    realtime: bool = True  # keep the control period (False: as fast as possible, for the simulator)
    log_path: Path | None = None  # per-step JSON lines
    noise_seed: int | None = None  # x_0 noise of every chunk from this seed (a JAX and a torch policy get the same)

    def __post_init__(self):
        for name in ("hz", "start_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"run-arm: {name}={getattr(self, name)!r}; expected a positive number")
        if not self.max_steps >= 1:
            raise ValueError(f"run-arm: max_steps={self.max_steps!r}; expected >= 1")


def check_interface(robot: dict | None, where: str) -> None:
    """The policy must output LeRobot joint targets of the SO-101."""
    if robot is None:
        raise ValueError(f"run-arm: {where} records no robot interface (its data source was not the SO-101 "
                         "simulator); export it with --action-mode joint")
    if robot.get("action_mode") != "joint":
        raise ValueError(f"run-arm: {where} outputs action mode {robot.get('action_mode')!r}; the SO-101 runner "
                         "sends absolute joint targets (action mode 'joint'): train on demos made with `gen-demos --action-mode "
                         "joint` (README, export)")


def clamp_to_limits(action: np.ndarray) -> tuple[np.ndarray, int]:
    """(joint targets clipped to the SO-101's limits in LeRobot units, number of clipped entries)."""
    clipped = np.clip(action, JOINT_LIMITS_LEROBOT[:, 0], JOINT_LIMITS_LEROBOT[:, 1])
    return clipped, int(np.count_nonzero(clipped != action))


def _action_dict(a: np.ndarray) -> dict:
    return {f"{j}.pos": float(v) for j, v in zip(JOINT_NAMES, a)}


class ArmRunner:
    def __init__(self, policy, robot, interface: dict | None, instruction: str, settings: ArmSettings = ArmSettings(),
                 clock=time.perf_counter, sleep=time.sleep):
        check_interface(interface, "the policy")
        self.policy, self.robot, self.settings = policy, robot, settings
        self.instruction = instruction
        self.state = StateBuilder(interface["state_fields"])
        self.clock, self.sleep = clock, sleep
        self.records: list[dict] = []
        self._noise_rng = None if settings.noise_seed is None else np.random.default_rng(settings.noise_seed)

    def batch(self, obs: dict, step: int) -> dict:
        """LeRobot batch of one query from a robot observation."""
        cfg = self.policy.cfg.model.obs
        state = self.state(joints_from_observation(obs), step, self.settings.max_steps)
        batch = {STATE_KEY: state[None], TASK_KEY: [self.instruction]}
        if cfg.use_image:
            cam = self.policy.camera
            if cam not in obs:
                raise ValueError(f"robot observation: no camera {cam!r} (the policy's camera); got keys {sorted(obs)}")
            batch[image_key(cam)] = fit_image(obs[cam], cfg.image_size, f"camera {cam!r}")[None]
        return batch

    def _checked(self, action, where: str) -> tuple[np.ndarray, int]:
        a = to_numpy(action).astype(np.float64).reshape(-1)
        if a.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(a)):
            raise RuntimeError(f"run-arm: {where} returned {a.tolist()}; expected {len(JOINT_NAMES)} finite joint "
                               "targets. Stopping.")
        return clamp_to_limits(a)

    def _keep_period(self, start: float) -> bool:
        """Sleep out the control period; True if the step overran it."""
        left = 1.0 / self.settings.hz - (self.clock() - start)
        if self.settings.realtime and left > 0:
            self.sleep(left)
        return left < 0

    def _noise(self) -> np.ndarray | None:
        """(1, H, d_a) standard normal x_0 noise from settings.noise_seed's stream; None without a seed."""
        if self._noise_rng is None:
            return None
        m = self.policy.cfg.model
        return self._noise_rng.standard_normal((1, m.horizon, m.action_dim)).astype(np.float32)

    def safe_start(self) -> int:
        """Ramp from the measured joints to the policy's first action; returns the ramp's step count."""
        obs = self.robot.get_observation()
        current = joints_from_observation(obs)
        batch = self.batch(obs, 0)
        self.policy.warmup(batch)  # compiles while the arm stands still
        chunk = self.policy.predict_action_chunk(batch, self._noise())
        target, _ = self._checked(to_numpy(chunk)[0, 0], "the policy's first action")
        n = max(1, math.ceil(float(np.max(np.abs(target - current))) / self.settings.start_step))
        for k in range(1, n + 1):
            start = self.clock()
            self.robot.send_action(_action_dict(current + (target - current) * (k / n)))
            self._keep_period(start)
        return n

    def run(self) -> dict:
        """Connect, safe start, control loop, disconnect. Returns a summary (latencies in ms)."""
        s = self.settings
        log = open(s.log_path, "a") if s.log_path else None
        reason, ramp = "max_steps", 0
        self.robot.connect()
        try:
            self.policy.reset()
            ramp = self.safe_start()
            self.policy.reset()
            for step in range(s.max_steps):
                t0 = self.clock()
                obs = self.robot.get_observation()
                t1 = self.clock()
                new_chunk = self.policy.queued_actions == 0
                noise = self._noise() if new_chunk else None
                action, clipped = self._checked(self.policy.select_action(self.batch(obs, step), noise)[0], "the policy")
                t2 = self.clock()
                self.robot.send_action(_action_dict(action))
                t3 = self.clock()
                record = {"step": step, "obs_ms": 1e3 * (t1 - t0), "policy_ms": 1e3 * (t2 - t1),
                          "send_ms": 1e3 * (t3 - t2), "new_chunk": new_chunk, "clipped": clipped}
                record["overrun"] = self._keep_period(t0)
                record["loop_ms"] = 1e3 * (self.clock() - t0)
                self.records.append(record)
                if log:
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                if getattr(self.robot, "episode_done", False):
                    reason = "episode_done"
                    break
        except KeyboardInterrupt:
            reason = "interrupted"
        finally:
            success = getattr(self.robot, "success", None) if self.robot.is_connected else None
            if self.robot.is_connected:
                self.robot.disconnect()
            if log:
                log.close()
        return self.summary(reason, ramp, success)

    def summary(self, reason: str, ramp: int, success) -> dict:
        policy_ms = np.asarray([r["policy_ms"] for r in self.records])
        chunk_ms = np.asarray([r["policy_ms"] for r in self.records if r["new_chunk"]])
        stats = (lambda x: {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}
                 if x.size else None)
        return {"steps": len(self.records), "stopped": reason, "ramp_steps": ramp, "success": success,
                "policy_ms": stats(policy_ms), "chunk_ms": stats(chunk_ms),
                "overruns": int(sum(r["overrun"] for r in self.records)),
                "clipped": int(sum(r["clipped"] for r in self.records))}


def load_policy(path: str | Path, device: str = "cpu", prototypes: str | Path | None = None,
                compile_mode: str | None = None, threads: int | None = None):
    """(policy, robot interface): an export folder -> the torch policy (compile_mode: its `torch.compile`
    mode, None = eager; threads: torch's CPU threads, None = torch's default); a training work dir or checkpoint
    step -> the JAX policy (interface from its demo dataset; always compiled by jit, so compile_mode and threads
    must be None). prototypes: a support file to use."""
    from tpflow_jax.export_format import WEIGHTS_FILE

    path = Path(path)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"--threads {threads!r}: expected an int >= 1")
    if (path / WEIGHTS_FILE).is_file():  # a training work dir holds a config.json too, never model.safetensors
        import torch

        from tpflow_jax.torch_policy import TPFlowTorchPolicy

        if threads is not None:
            torch.set_num_threads(threads)
        policy = TPFlowTorchPolicy.from_pretrained(path, device=device, compile_mode=compile_mode)
        interface = policy.export_config.get("robot")
    elif compile_mode is not None or threads is not None:
        flag = f"compile mode {compile_mode!r}" if compile_mode is not None else f"--threads {threads}"
        raise ValueError(f"{flag}: only for an exported torch policy; {path} is a JAX training dir (jit-compiled "
                         "already)")
    else:
        from tpflow_jax.export import robot_section
        from tpflow_jax.policy import TPFlowPolicy

        policy = TPFlowPolicy.from_checkpoint(path)
        interface = robot_section(policy.cfg, None)
    if prototypes is not None:
        policy.load_prototypes(prototypes)
    return policy, interface
