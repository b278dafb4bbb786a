"""Simulated demonstrations (tpflow-sim-demos, docs/DATASET.md) -> a LeRobotDataset of the SO-101 follower.

Per successful episode (its `lengths` frames): `observation.state` = the six joints as LeRobot's
`so101_follower` reports them (`shoulder_pan.pos` ... `gripper.pos`: arm in degrees, i.e. sim
radians x `LEROBOT_DEG_PER_RAD`, gripper opening x 100), `action` = the joint-mode action (already
in those units), `observation.images.<camera>` = the stored camera frames, task = the task's
instruction, `tpflow/task_name` = the sim task (several tasks share an instruction). The sim
state's tool position and progress have no LeRobot counterpart and are not written. With
joint_units="range_m100_100" the arm joints are written in LeRobot's default range mode instead
(`units.from_degrees`, MJCF ranges or a calibration file). info.json records what was written in
a "tpflow" block: {"source_format", "suite", "joint_units", "calibration", "tasks"}.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from tpflow_jax.data.lerobot import units as U
from tpflow_jax.data.lerobot.meta import TASK_NAME
from tpflow_jax.data.lerobot.table import LeRobotDatasetError
from tpflow_jax.data.lerobot.writer import Episode, Spec, write_lerobot

ROBOT_TYPE = "so101_follower"


def sim_state_to_lerobot(state: np.ndarray) -> np.ndarray:
    """Sim observation state (..., 10) (envs.sim.STATE_FIELDS) -> SO-101 joints (..., 6) in LeRobot
    degrees (arm) and 0..100 (gripper), float32. The gripper reading is clipped to 0..100: jaws that squeeze an
    object (stapler, book cover) read a few hundredths of a unit past the closed stop in the simulator."""
    from envs.so101.constants import LEROBOT_DEG_PER_RAD

    s = np.asarray(state, np.float64)
    gripper = np.clip(s[..., 5:6] * 100.0, 0.0, 100.0)
    return np.concatenate([s[..., :5] * LEROBOT_DEG_PER_RAD, gripper], -1).astype(np.float32)


def _check_meta(meta: dict, root: Path) -> int:
    from envs.sim import ACTION_FIELDS, STATE_FIELDS

    where = f"{root / 'dataset.json'}: meta"
    if meta["action_mode"] != "joint":
        raise LeRobotDatasetError(f"{where}.action_mode={meta['action_mode']!r}: LeRobot's SO-101 action is the six "
                                  "joint targets; generate the demos with --action-mode joint")
    for field, want in (("state_fields", STATE_FIELDS), ("action_fields", ACTION_FIELDS["joint"])):
        if tuple(meta[field]) != tuple(want):
            raise LeRobotDatasetError(f"{where}.{field}={meta[field]}: expected the simulator's {list(want)}")
    hz = meta["control_hz"]
    if hz != round(hz):
        raise LeRobotDatasetError(f"{where}.control_hz={hz}: LeRobot needs an integer fps")
    return int(round(hz))


def convert_sim_demos(sim_root, out, *, split: str | None = None, max_episodes_per_task: int | None = None,
                      joint_units: str = "degrees", calibration: str = "", version: str = "v3.0",
                      overwrite: bool = False, episodes_per_file: int | None = None) -> dict:
    """Write the successful episodes of a tpflow-sim-demos dataset as a LeRobotDataset at `out`
    (tasks in name order, episodes in stored order). Returns write_lerobot's summary."""
    from envs.dataset import load_demos, read_meta

    sim_root = Path(sim_root)
    if joint_units not in U.UNITS:
        raise LeRobotDatasetError(f"joint_units={joint_units!r}: expected one of {list(U.UNITS)}")
    data = read_meta(sim_root)
    meta = data["meta"]
    fps = _check_meta(meta, sim_root)
    table = {n: e for n, e in sorted(data["tasks"].items()) if split is None or e["split"] == split}
    empty = [n for n, e in table.items() if not e.get("successful")]
    if empty:
        warnings.warn(f"{sim_root}: task(s) {empty} have no successful episodes and are not converted", stacklevel=2)
    names = [n for n in table if n not in empty]
    if not names:
        raise LeRobotDatasetError(f"{sim_root}: no task with successful episodes (split={split!r})")
    camera = meta["generator"].get("env_config", {}).get("camera", "front")
    size = meta["image_size"]
    key = f"observation.images.{camera}"
    scale = U.degrees_per_range_unit(calibration)

    def episodes():
        for name in names:
            demos = load_demos(sim_root, tasks=[name], max_episodes_per_task=max_episodes_per_task)[name]
            for i, length in enumerate(demos["lengths"]):
                state = U.from_degrees(sim_state_to_lerobot(demos["state"][i, :length]), joint_units, scale)
                action = U.from_degrees(demos["actions"][i, :length], joint_units, scale)
                U.check_units(np.concatenate([state, action]), joint_units, f"{sim_root}: task {name!r}, episode {i}")
                yield Episode(demos["instruction"], state, action, {key: demos["image"][i, :length]} if size else {},
                              {TASK_NAME: name})

    info = {"tpflow": {"source_format": "tpflow-sim-demos", "suite": meta["suite"], "joint_units": joint_units,
                       "calibration": str(calibration) if calibration else "SO-101 MJCF joint ranges",
                       "tasks": {n: {k: table[n][k] for k in ("instruction", "split", "group")} for n in names}}}
    spec = Spec(fps, ROBOT_TYPE, U.FEATURE_NAMES, U.FEATURE_NAMES, {key: (size, size)} if size else {}, info)
    return write_lerobot(out, spec, episodes(), version=version, overwrite=overwrite,
                         episodes_per_file=episodes_per_file)
