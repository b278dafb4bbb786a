"""Write episodes as a LeRobotDataset (codebase v3.0, or v2.1 for older LeRobot releases), atomically.

The dataset is built in a temporary sibling directory `.<name>.tmp-*`, every file fsynced, then
renamed to `out`; a failure removes the temporary directory, so `out` holds a complete dataset
or stays as it was. With overwrite=True an existing LeRobotDataset at `out` is moved aside and
deleted after the rename (a directory that is not a LeRobotDataset is never deleted).
Layouts: meta.py's module docstring. Videos: H.264 mp4 (`video.VideoWriter`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable

import numpy as np

from tpflow_jax.data.lerobot import meta as M
from tpflow_jax.data.lerobot.stats import aggregate_stats, feature_stats, to_json
from tpflow_jax.data.lerobot.table import LeRobotDatasetError, pyarrow, write_parquet
from tpflow_jax.data.lerobot.video import VideoWriter
from tpflow_jax.io import atomic_write_text, fsync_path

CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's DEFAULT_CHUNK_SIZE)
WRITE_VERSIONS = ("v3.0", "v2.1")


@dataclasses.dataclass(frozen=True)
class Spec:
    """What every episode holds: fps, robot type, vector names, cameras {video key: (H, W)}, and
    extra top-level info.json content (`info_extra`, e.g. our {"tpflow": {...}} block)."""

    fps: int
    robot_type: str
    state_names: tuple
    action_names: tuple
    cameras: dict
    info_extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode: task string, state (L, d_q), action (L, d_a), images {video key: (L, H, W, 3) uint8}
    and extra per-episode metadata written next to LeRobot's columns (e.g. {"tpflow/task_name": ...})."""

    task: str
    state: np.ndarray
    action: np.ndarray
    images: dict
    meta: dict = dataclasses.field(default_factory=dict)


def _check_episode(ep: Episode, spec: Spec, n: int) -> int:
    where = f"episode {n}"
    if not isinstance(ep.task, str) or not ep.task:
        raise LeRobotDatasetError(f"{where}: task {ep.task!r}, expected a non-empty string")
    length = np.shape(ep.state)[0] if np.ndim(ep.state) == 2 else 0
    for key, x, names in (("observation.state", ep.state, spec.state_names), ("action", ep.action, spec.action_names)):
        if np.shape(x) != (length, len(names)) or length < 1:
            raise LeRobotDatasetError(f"{where}: {key} has shape {np.shape(x)}, expected (L >= 1, {len(names)})")
        if not np.all(np.isfinite(x)):
            raise LeRobotDatasetError(f"{where}: {key} contains NaN or inf")
    if set(ep.images) != set(spec.cameras):
        raise LeRobotDatasetError(f"{where}: images for {sorted(ep.images)}, expected {sorted(spec.cameras)}")
    for key, (h, w) in spec.cameras.items():
        x = ep.images[key]
        if x.dtype != np.uint8 or x.shape != (length, h, w, 3):
            raise LeRobotDatasetError(f"{where}: {key} is {x.dtype} {x.shape}, expected uint8 ({length}, {h}, {w}, 3)")
    return length


def _features(spec: Spec, video_info: dict) -> dict:
    vector = lambda names: {"dtype": "float32", "shape": [len(names)], "names": list(names)}  # noqa: E731
    features = {"observation.state": vector(spec.state_names), "action": vector(spec.action_names)}
    for key, (h, w) in spec.cameras.items():
        features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                         "info": video_info[key]}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in M.FRAME_COLUMNS[1:]:
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


class _Files:
    """The data rows and video streams of the file being written (v3.0: several episodes; v2.1: one)."""

    def __init__(self, tmp: Path, spec: Spec, version: str, number: int):
        self.number = number
        if version == "v3.0":
            where = dict(chunk_index=number // CHUNKS_SIZE, file_index=number % CHUNKS_SIZE)
            self.data = tmp / M.DEFAULT_DATA_PATH_V3.format(**where)
            videos = {k: tmp / M.DEFAULT_VIDEO_PATH_V3.format(video_key=k, **where) for k in spec.cameras}
        else:
            where = dict(episode_chunk=number // CHUNKS_SIZE, episode_index=number)
            self.data = tmp / M.DEFAULT_DATA_PATH_V2.format(**where)
            videos = {k: tmp / M.DEFAULT_VIDEO_PATH_V2.format(video_key=k, **where) for k in spec.cameras}
        self.location = {"chunk_index": number // CHUNKS_SIZE, "file_index": number % CHUNKS_SIZE}
        self.videos = {k: VideoWriter(p, spec.fps, *spec.cameras[k]) for k, p in videos.items()}
        self.rows, self.fps = [], spec.fps

    def add(self, columns: dict, images: dict) -> dict:
        """Append one episode; returns {video key: (from_timestamp, to_timestamp)} in this file."""
        self.rows.append(columns)
        spans = {}
        for key, frames in images.items():
            start = self.videos[key].count / self.fps
            self.videos[key].write(frames)
            spans[key] = (start, self.videos[key].count / self.fps)
        return spans

    def close(self) -> dict:
        """Write the data parquet and finish the videos; returns each video's feature `info`."""
        pa = pyarrow()
        cols = {}
        for key in self.rows[0]:
            x = np.concatenate([r[key] for r in self.rows])
            cols[key] = (pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1]) if x.ndim == 2
                         else pa.array(x))
        write_parquet(self.data, cols)
        for v in self.videos.values():
            v.close()
        return {k: v.info() for k, v in self.videos.items()}


def write_lerobot(out: str | Path, spec: Spec, episodes: Iterable[Episode], *, version: str = "v3.0",
                  overwrite: bool = False, episodes_per_file: int | None = None) -> dict:
    """Write `episodes` (in order: episode_index 0, 1, ...) as a LeRobotDataset at `out`.

    v3.0 packs `episodes_per_file` episodes (default: all) into each data parquet and each
    camera's mp4; v2.1 writes one of each per episode. Returns {"root", "episodes", "frames", "tasks"}.
    """
    if version not in WRITE_VERSIONS:
        raise LeRobotDatasetError(f"codebase version {version!r}: expected one of {list(WRITE_VERSIONS)}")
    if episodes_per_file is not None and (isinstance(episodes_per_file, bool) or episodes_per_file < 1):
        raise LeRobotDatasetError(f"episodes_per_file={episodes_per_file!r}: expected None or an int >= 1")
    out = Path(out)
    _check_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        per_file = 1 if version == "v2.1" else episodes_per_file or 2**62
        summary = _write(tmp, spec, episodes, version, per_file)
        _fsync_tree(tmp)
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary | {"root": str(out)}


def _write(tmp: Path, spec: Spec, episodes: Iterable[Episode], version: str, per_file: int) -> dict:
    tasks, rows, stats = {}, [], []
    files, total = None, 0
    for n, ep in enumerate(episodes):
        length = _check_episode(ep, spec, n)
        if files is None or files.number != n // per_file:
            if files is not None:
                files.close()
            files = _Files(tmp, spec, version, n // per_file)
        task_index = tasks.setdefault(ep.task, len(tasks))
        frames = np.arange(length)
        columns = {"observation.state": np.asarray(ep.state, np.float32), "action": np.asarray(ep.action, np.float32),
                   "timestamp": (frames / spec.fps).astype(np.float32), "frame_index": frames,
                   "episode_index": np.full(length, n), "index": total + frames, "task_index": np.full(length, task_index)}
        spans = files.add(columns, ep.images)
        stats.append({k: feature_stats(v) for k, v in (columns | ep.images).items()})
        row = {"episode_index": n, "tasks": [ep.task], "length": length}
        if version == "v3.0":
            row |= {f"data/{k}": v for k, v in files.location.items()}
            row |= {"dataset_from_index": total, "dataset_to_index": total + length}
            for key, (start, end) in spans.items():
                row |= {f"videos/{key}/{k}": v for k, v in files.location.items()}
                row |= {f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": end}
        rows.append(row | ep.meta)
        total += length
    if files is None:
        raise LeRobotDatasetError("write_lerobot: no episodes to write")
    video_info = files.close()  # every file's videos share one encoding
    info = {"codebase_version": version, "robot_type": spec.robot_type, "total_episodes": len(rows),
            "total_frames": total, "total_tasks": len(tasks)}
    if version == "v3.0":
        _write_meta_v3(tmp, tasks, rows, stats)
        info |= {"chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
                 "fps": spec.fps, "splits": {"train": f"0:{len(rows)}"}, "data_path": M.DEFAULT_DATA_PATH_V3,
                 "video_path": M.DEFAULT_VIDEO_PATH_V3 if spec.cameras else None}
    else:
        _write_meta_v2(tmp, tasks, rows, stats)
        info |= {"total_videos": len(rows) * len(spec.cameras), "total_chunks": -(-len(rows) // CHUNKS_SIZE),
                 "chunks_size": CHUNKS_SIZE, "fps": spec.fps, "splits": {"train": f"0:{len(rows)}"},
                 "data_path": M.DEFAULT_DATA_PATH_V2, "video_path": M.DEFAULT_VIDEO_PATH_V2 if spec.cameras else None}
    info["features"] = _features(spec, video_info)
    _write_json(tmp / M.INFO, info | spec.info_extra)
    return {"episodes": len(rows), "frames": total, "tasks": len(tasks)}


def _write_json(path: Path, data) -> None:
    atomic_write_text(path, json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def _write_meta_v3(tmp: Path, tasks: dict, rows: list, stats: list) -> None:
    pa = pyarrow()
    write_parquet(tmp / M.TASKS_V3, {"task_index": pa.array(list(tasks.values()), pa.int64()),
                                     "task": pa.array(list(tasks), pa.string())}, pandas_index="task")
    columns = {key: [r.get(key) for r in rows] for key in dict.fromkeys(k for r in rows for k in r)}
    for key in stats[0]:
        for stat in stats[0][key]:
            columns[f"stats/{key}/{stat}"] = [s[key][stat].tolist() for s in stats]
    columns["meta/episodes/chunk_index"] = [0] * len(rows)
    columns["meta/episodes/file_index"] = [0] * len(rows)
    write_parquet(tmp / M.EPISODES_V3 / "chunk-000" / "file-000.parquet", columns)
    _write_json(tmp / M.STATS, to_json(aggregate_stats(stats)))


def _write_meta_v2(tmp: Path, tasks: dict, rows: list, stats: list) -> None:
    def jsonl(path: Path, items) -> None:
        atomic_write_text(path, "".join(json.dumps(x, ensure_ascii=False) + "\n" for x in items))

    jsonl(tmp / M.TASKS_V2, ({"task_index": i, "task": t} for t, i in tasks.items()))
    jsonl(tmp / M.EPISODES_V2, rows)
    jsonl(tmp / M.EPISODES_STATS_V2, ({"episode_index": r["episode_index"], "stats": to_json(s)}
                                      for r, s in zip(rows, stats)))


def _check_target(out: Path, overwrite: bool) -> None:
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not (out / M.INFO).is_file():
        raise LeRobotDatasetError(f"{out}: exists and is not a LeRobotDataset (no {M.INFO}); refusing to replace it; "
                                  "choose a new or empty directory")
    if not overwrite:
        raise LeRobotDatasetError(f"{out}: already holds a LeRobotDataset; pass overwrite (--overwrite) to replace it")


def _fsync_tree(root: Path) -> None:
    for path in sorted(root.rglob("*"), key=lambda p: -len(p.parts)) + [root]:
        fsync_path(path)


def _commit(tmp: Path, out: Path) -> None:
    old = None
    if out.exists():
        if any(out.iterdir()):
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.replace(out, old / out.name)
        else:
            out.rmdir()
    os.rename(tmp, out)
    fsync_path(out.parent)
    if old is not None:
        shutil.rmtree(old)
