"""LeRobot recordings -> TP-Flow demonstrations grouped by task (the in-memory format of `DemoSource`)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tpflow_jax.data.lerobot import units as U
from tpflow_jax.data.lerobot.meta import INFO, DatasetIndex, open_dataset
from tpflow_jax.data.lerobot.table import LeRobotDatasetError, read_parquet, scalars, vectors
from tpflow_jax.data.lerobot.video import Clip, episode_frames

STATE, ACTION = "observation.state", "action"
JOINT_UNITS = ("auto", "raw") + U.UNITS


@dataclasses.dataclass(frozen=True)
class _Frames:
    state: np.ndarray  # (L, d_q) float32
    action: np.ndarray  # (L, d_a) float32
    timestamp: np.ndarray  # (L,) float64


def split_roots(roots) -> list[Path]:
    """Dataset roots from a path, a comma-separated string or a sequence of paths."""
    items = roots.split(",") if isinstance(roots, str) else [roots] if isinstance(roots, Path) else list(roots)
    out = [Path(str(r).strip()).expanduser() for r in items if str(r).strip()]
    if not out:
        raise LeRobotDatasetError(f"data.root={roots!r}: expected one or more LeRobotDataset roots separated by commas")
    resolved = [p.resolve() for p in out]
    twice = [str(p) for p, r in zip(out, resolved) if resolved.count(r) > 1]
    if twice:
        raise LeRobotDatasetError(f"data.root={roots!r}: lists {twice[0]} more than once")
    return out


def load_lerobot(roots, *, camera: str = "", image_size: int | None = None, joint_units: str = "auto",
                 calibration: str = "", cache_dir: str = "", max_episodes_per_task: int | None = None,
                 min_length: int = 1, progress: bool = True) -> dict:
    """Episodes of one or more LeRobotDatasets grouped by task: {task: {"state" (N, T, 6) float32,
    "actions" (N, T, 6) float32, "lengths" (N,) int32, "instruction" str, ["image" (N, T, S, S, 3)
    uint8]}}, frames beyond an episode's length zero.

    Joint vectors come in SO-101 order, in degrees (arm) and 0..100 (gripper); joint_units names
    what the recordings store ("auto": info.json's `tpflow.joint_units` if written by our
    converter, else `units.detect_units`; "raw": vectors unchanged, any robot). All roots of a run
    must store the same units. A task is the episode's task string, or `tpflow/task_name` when
    present; tasks spread over several roots are merged, in root order. max_episodes_per_task
    keeps the first episodes (by root, then episode index). Images (only when image_size is
    given) are the frames of video feature `camera` ("" = the only one), resized to S = image_size
    and cached in cache_dir (`video.episode_frames`). Every selected episode needs >= min_length
    frames (the action chunk).
    """
    if joint_units not in JOINT_UNITS:
        raise LeRobotDatasetError(f"data.joint_units={joint_units!r}: expected one of {list(JOINT_UNITS)}")
    for field, value in (("max_episodes_per_task", max_episodes_per_task), ("image_size", image_size),
                         ("min_length", min_length)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise LeRobotDatasetError(f"load_lerobot: {field}={value!r}, expected None or an int >= 1")
    datasets = [open_dataset(r) for r in split_roots(roots)]
    frames, units = {}, {}
    for ds in datasets:
        frames[ds.root], units[ds.root] = _read_frames(ds, joint_units)
    if len(set(units.values())) > 1:
        listing = ", ".join(f"{root} stores {u}" for root, u in units.items())
        raise LeRobotDatasetError(f"data.root: refusing to mix joint units in one training run: {listing}; train on "
                                  "datasets recorded in one mode (LeRobot use_degrees) or set data.joint_units if "
                                  "a detection is wrong")
    scale = U.degrees_per_range_unit(calibration) if "range_m100_100" in units.values() else None
    groups = _select(datasets, max_episodes_per_task, min_length)
    images = _images(groups, camera, image_size, frames, cache_dir, progress) if image_size else None
    out = {}
    for name in sorted(groups):
        picked = groups[name]
        eps = [frames[ds.root][ep.index] for ds, ep in picked]
        t_max = max(len(f.timestamp) for f in eps)
        task = {"state": _stack([f.state for f in eps], t_max), "actions": _stack([f.action for f in eps], t_max),
                "lengths": np.array([len(f.timestamp) for f in eps], np.int32), "instruction": picked[0][1].task}
        if scale is not None:
            task["state"] = U.to_degrees(task["state"], "range_m100_100", scale)
            task["actions"] = U.to_degrees(task["actions"], "range_m100_100", scale)
        if images is not None:
            task["image"] = _stack([images[(ds.root, ep.index)] for ds, ep in picked], t_max)
        out[name] = task
    return out


def _select(datasets: list, max_episodes_per_task: int | None, min_length: int) -> dict:
    """{task: [(dataset, episode), ...]}: the first max_episodes_per_task episodes of each task."""
    groups = {}
    for ds in datasets:
        for ep in ds.episodes:
            picked = groups.setdefault(ep.group, [])
            if max_episodes_per_task is None or len(picked) < max_episodes_per_task:
                picked.append((ds, ep))
    for name, picked in groups.items():
        first = picked[0][1]
        for ds, ep in picked:
            if ep.task != first.task:
                raise LeRobotDatasetError(f"{ep.listed_in}: episode {ep.index} of task {name!r} has task string "
                                          f"{ep.task!r}, but {first.listed_in} gives {first.task!r}")
            if ep.length < min_length:
                raise LeRobotDatasetError(f"{ep.listed_in}: episode {ep.index} (task {name!r}) has {ep.length} frames, "
                                          f"fewer than one action chunk (model.horizon={min_length}); drop the episode "
                                          "or lower model.horizon")
    return groups


def _stack(parts: list, t_max: int) -> np.ndarray:
    out = np.zeros((len(parts), t_max) + parts[0].shape[1:], parts[0].dtype)
    for i, x in enumerate(parts):
        out[i, : len(x)] = x
    return out


def _vector_feature(ds: DatasetIndex, key: str, joint_units: str) -> tuple[int, np.ndarray | None]:
    """(dimension, SO-101 joint permutation or None for raw) of feature `key`, checked against info.json."""
    where = f"{ds.root / INFO}: features[{key!r}]"
    ft = ds.features.get(key)
    if ft is None:
        raise LeRobotDatasetError(f"{ds.root / INFO}: feature {key!r} is missing (features: {sorted(ds.features)})")
    if ft["dtype"] not in ("float32", "float64") or len(ft["shape"]) != 1:
        raise LeRobotDatasetError(f"{where} has dtype {ft['dtype']!r} and shape {ft['shape']}, expected a float32 "
                                  "vector")
    if joint_units == "raw":
        return ft["shape"][0], None
    if ft["shape"] != [len(U.JOINTS)]:
        raise LeRobotDatasetError(f"{where} has shape {ft['shape']}, expected [6] (the SO-101 joints "
                                  f"{list(U.FEATURE_NAMES)}); set data.joint_units=raw for another robot")
    return 6, U.joint_order(ft.get("names"), where + "['names']")


def _read_frames(ds: DatasetIndex, joint_units: str) -> tuple[dict, str]:
    """({episode_index: _Frames} in SO-101 joint order and stored units, the dataset's joint units)."""
    (dq, state_order), (da, action_order) = (_vector_feature(ds, k, joint_units) for k in (STATE, ACTION))
    by_file = {}
    for ep in ds.episodes:
        by_file.setdefault(ep.data_file, []).append(ep)
    out = {}
    for file, eps in by_file.items():
        table = read_parquet(file, ["episode_index", "frame_index", "timestamp", "task_index", STATE, ACTION],
                             what="data file")
        episode = scalars(table, "episode_index", file, np.int64)
        frame = scalars(table, "frame_index", file, np.int64)
        stamp = scalars(table, "timestamp", file, np.float64)
        task = scalars(table, "task_index", file, np.int64)
        state, action = vectors(table, STATE, dq, file), vectors(table, ACTION, da, file)
        unknown = sorted(set(np.unique(task).tolist()) - set(ds.tasks))
        if unknown:
            raise LeRobotDatasetError(f"{file}: column 'task_index' holds {unknown[:3]}, not in the task table "
                                      f"(indices {sorted(ds.tasks)[:10]})")
        for ep in eps:
            rows = np.flatnonzero(episode == ep.index)
            if rows.size != ep.length:
                raise LeRobotDatasetError(f"{file}: has {rows.size} frames of episode {ep.index}, {ep.listed_in} "
                                          f"says length {ep.length}")
            if not np.array_equal(frame[rows], np.arange(ep.length)):
                raise LeRobotDatasetError(f"{file}: episode {ep.index}: column 'frame_index' is not 0..{ep.length - 1} "
                                          "in row order")
            if np.any(np.diff(stamp[rows]) <= 0) or not np.all(np.isfinite(stamp[rows])):
                raise LeRobotDatasetError(f"{file}: episode {ep.index}: column 'timestamp' is not increasing")
            s, a = state[rows], action[rows]
            for key, x in ((STATE, s), (ACTION, a)):
                if not np.all(np.isfinite(x)):
                    raise LeRobotDatasetError(f"{file}: episode {ep.index}: column {key!r} contains NaN or inf")
            out[ep.index] = _Frames(s if state_order is None else s[:, state_order],
                                    a if action_order is None else a[:, action_order], stamp[rows])
    if joint_units == "raw":
        return out, "raw"
    where = f"{ds.root}: columns {STATE!r}, {ACTION!r}"
    values = np.concatenate([x for f in out.values() for x in (f.state, f.action)])
    stored = (ds.info.get("tpflow") or {}).get("joint_units")
    if joint_units != "auto":
        units = joint_units
    elif stored in U.UNITS:
        units = stored
    else:
        return out, U.detect_units(values, where)
    U.check_units(values, units, where)
    return out, units


def _camera_key(ds: DatasetIndex, camera: str) -> str:
    videos = ds.video_keys()
    if not camera and len(videos) != 1:
        hint = "set data.camera to the one the model sees" if videos else "set model.obs.use_image=false"
        raise LeRobotDatasetError(f"{ds.root / INFO}: the dataset has video features {videos}; {hint}")
    key = videos[0] if not camera else camera if camera in ds.features else f"observation.images.{camera}"
    ft = ds.features.get(key)
    if ft is None:
        raise LeRobotDatasetError(f"{ds.root / INFO}: data.camera={camera!r}: no feature {key!r}; video features: "
                                  f"{videos}")
    if ft["dtype"] != "video":
        raise LeRobotDatasetError(f"{ds.root / INFO}: features[{key!r}] has dtype {ft['dtype']!r}; only 'video' "
                                  "cameras are read")
    if len(ft["shape"]) != 3 or 3 not in (ft["shape"][0], ft["shape"][2]):
        raise LeRobotDatasetError(f"{ds.root / INFO}: features[{key!r}] has shape {ft['shape']}, expected an RGB "
                                  "(height, width, 3) video")
    return key


def _images(groups: dict, camera: str, size: int, frames: dict, cache_dir: str, progress: bool) -> dict:
    picked = [(ds, ep) for eps in groups.values() for ds, ep in eps]
    keys = {ds.root: _camera_key(ds, camera) for ds, _ in picked}
    clips = []
    for ds, ep in picked:
        key = keys[ds.root]
        file, start = ep.videos[key]
        clips.append(Clip(file, start, frames[ds.root][ep.index].timestamp, ds.fps, f"{key} of episode {ep.index}"))
    arrays = episode_frames(clips, size, cache_dir or None, progress)
    return {(ds.root, ep.index): x for (ds, ep), x in zip(picked, arrays)}
