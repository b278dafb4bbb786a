"""LeRobotDataset metadata: info.json, the task table and where each episode's frames and videos are.

Layouts (facts from huggingface/lerobot `datasets/utils.py`, `lerobot_dataset.py`,
`v30/convert_dataset_v21_to_v30.py`):

* v3.0: `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet` (task strings as the pandas
  index, column `task_index`), `meta/episodes/chunk-XXX/file-XXX.parquet` (one row per episode:
  `episode_index`, `tasks`, `length`, `data/chunk_index`, `data/file_index`, `dataset_from_index`,
  `dataset_to_index`, `videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp}`,
  `stats/...`), frames in `info["data_path"]` (default `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`)
  and videos in `info["video_path"]` (`videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`),
  several episodes per file; an episode's video frames start at its `from_timestamp` in the file.
* v2.1 / v2.0: `meta/episodes.jsonl` (`episode_index`, `tasks`, `length`), `meta/tasks.jsonl`
  (`task_index`, `task`), v2.1 also `meta/episodes_stats.jsonl`; one parquet and one mp4 per episode
  at `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet` and
  `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`, episode_chunk =
  episode_index // chunks_size; videos start at time 0.

Episodes may carry `tpflow/task_name` (written by our converter, whose tasks can share an
instruction): episodes are grouped by it when present, else by their task string.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from tpflow_jax.data.lerobot.table import LeRobotDatasetError, json_object, read_jsonl, read_parquet, scalars

VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO, STATS = "meta/info.json", "meta/stats.json"
TASKS_V3, EPISODES_V3 = "meta/tasks.parquet", "meta/episodes"
EPISODES_V2, TASKS_V2, EPISODES_STATS_V2 = "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl"
DEFAULT_DATA_PATH_V3 = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH_V3 = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_DATA_PATH_V2 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
DEFAULT_VIDEO_PATH_V2 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
TASK_NAME = "tpflow/task_name"  # our per-episode grouping key (extra column / key, ignored by LeRobot)
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """One episode: its task, its data file (several episodes per file in v3.0) and, per video
    feature, (video file, time of the episode's first frame in that file)."""

    index: int
    length: int
    task: str
    group: str
    data_file: Path
    videos: dict
    listed_in: Path


@dataclasses.dataclass(frozen=True)
class DatasetIndex:
    root: Path
    version: str
    fps: float
    info: dict
    features: dict
    tasks: dict  # task_index -> task string
    episodes: tuple  # EpisodeRef, sorted by episode index

    def video_keys(self) -> list[str]:
        return _video_keys(self.info)


def _format(template, path: Path, field: str, **values) -> str:
    if not isinstance(template, str):
        raise LeRobotDatasetError(f"{path}: field {field!r} is {template!r}, expected a path template string")
    try:
        return template.format(**values)
    except (KeyError, IndexError, ValueError) as e:
        raise LeRobotDatasetError(f"{path}: field {field!r}={template!r} does not format with {sorted(values)} "
                                  f"({e!r})") from None


def read_info(root: Path) -> dict:
    """The validated meta/info.json of a dataset root."""
    path = root / INFO
    if not path.is_file():
        hint = "" if root.is_dir() else " (the directory does not exist)"
        raise LeRobotDatasetError(f"{path}: not found{hint}; expected a LeRobotDataset root (meta/info.json)")
    info = json_object(path.read_text("utf-8"), str(path))
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise LeRobotDatasetError(f"{path}: field 'codebase_version' is {version!r}; this reader understands "
                                  f"{list(VERSIONS)}")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise LeRobotDatasetError(f"{path}: field 'fps' is {fps!r}, expected a positive number")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise LeRobotDatasetError(f"{path}: field 'features' is {features!r:.80}, expected an object of features")
    for key, ft in features.items():
        if not (isinstance(ft, dict) and isinstance(ft.get("dtype"), str) and isinstance(ft.get("shape"), list)
                and all(isinstance(n, int) and n > 0 for n in ft["shape"])):
            raise LeRobotDatasetError(f"{path}: features[{key!r}] is {ft!r:.120}, expected "
                                      "{'dtype': str, 'shape': [positive ints], 'names': ...}")
    for field in ("data_path", "total_episodes"):
        if field not in info:
            raise LeRobotDatasetError(f"{path}: missing field {field!r}")
    return info


def open_dataset(root: str | Path) -> DatasetIndex:
    """Metadata and episode index of the LeRobotDataset at `root` (v2.0, v2.1 or v3.0)."""
    root = Path(root)
    info = read_info(root)
    version = info["codebase_version"]
    tasks, episodes = (_index_v3 if version == "v3.0" else _index_v2)(root, info)
    path = root / INFO
    if info["total_episodes"] != len(episodes):
        raise LeRobotDatasetError(f"{path}: field 'total_episodes' is {info['total_episodes']}, but the episode "
                                  f"metadata lists {len(episodes)} episodes (incomplete dataset?)")
    if not episodes:
        raise LeRobotDatasetError(f"{path}: the dataset has no episodes")
    counts = collections.Counter(e.index for e in episodes)
    twice = sorted(i for i, n in counts.items() if n > 1)
    if twice:
        raise LeRobotDatasetError(f"{episodes[0].listed_in}: episode_index {twice[0]} is listed more than once")
    return DatasetIndex(root, version, float(info["fps"]), info, info["features"], tasks,
                        tuple(sorted(episodes, key=lambda e: e.index)))


def _video_keys(info: dict) -> list[str]:
    return sorted(k for k, f in info["features"].items() if f.get("dtype") == "video")


def _group(task: str, extra) -> str:
    return extra if isinstance(extra, str) and extra else task


def _task_strings_column(table, path: Path) -> str:
    """The column of meta/tasks.parquet holding the task strings: `task`, or the stored pandas index."""
    meta = (table.schema.metadata or {}).get(b"pandas")
    index = [c for c in (json.loads(meta).get("index_columns") or []) if isinstance(c, str)] if meta else []
    for name in ["task", *index, "__index_level_0__"]:
        if name in table.column_names and name != "task_index" and "task_index" in table.column_names:
            return name
    raise LeRobotDatasetError(f"{path}: expected columns 'task_index' and the task strings (pandas index or 'task'), "
                              f"found {table.column_names}")


def _index_v3(root: Path, info: dict):
    path = root / TASKS_V3
    table = read_parquet(path, what="task table")
    tasks = dict(zip(scalars(table, "task_index", path, np.int64).tolist(),
                     table.column(_task_strings_column(table, path)).to_pylist()))
    files = sorted((root / EPISODES_V3).glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotDatasetError(f"{root / EPISODES_V3}: no chunk-XXX/file-XXX.parquet episode metadata found")
    videos = _video_keys(info)
    if videos and not isinstance(info.get("video_path"), str):
        raise LeRobotDatasetError(f"{root / INFO}: field 'video_path' is {info.get('video_path')!r}, but the "
                                  f"dataset has video features {videos}")
    ints = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    ints += [f"videos/{k}/{f}" for k in videos for f in ("chunk_index", "file_index")]
    starts = [f"videos/{k}/from_timestamp" for k in videos]
    episodes = []
    for file in files:
        t = read_parquet(file, what="episode metadata")
        missing = [c for c in ints + starts + ["tasks"] if c not in t.column_names]
        if missing:
            raise LeRobotDatasetError(f"{file}: episode metadata has no column(s) {missing}")
        col = {c: scalars(t, c, file, np.int64) for c in ints} | {c: scalars(t, c, file, np.float64) for c in starts}
        names = t.column(TASK_NAME).to_pylist() if TASK_NAME in t.column_names else [None] * t.num_rows
        for row, ep_tasks in enumerate(t.column("tasks").to_pylist()):
            if not (isinstance(ep_tasks, list) and ep_tasks and all(isinstance(x, str) for x in ep_tasks)):
                raise LeRobotDatasetError(f"{file}: row {row}: column 'tasks' is {ep_tasks!r}, expected a non-empty "
                                          "list of task strings")
            at = lambda c: int(col[c][row])  # noqa: E731
            data = root / _format(info["data_path"], root / INFO, "data_path", chunk_index=at("data/chunk_index"),
                                  file_index=at("data/file_index"))
            vids = {k: (root / _format(info["video_path"], root / INFO, "video_path", video_key=k,
                                       chunk_index=at(f"videos/{k}/chunk_index"), file_index=at(f"videos/{k}/file_index")),
                        float(col[f"videos/{k}/from_timestamp"][row])) for k in videos}
            episodes.append(EpisodeRef(at("episode_index"), at("length"), ep_tasks[0], _group(ep_tasks[0], names[row]),
                                       data, vids, file))
    return tasks, episodes


def _index_v2(root: Path, info: dict):
    path = root / TASKS_V2
    tasks = {}
    for row in read_jsonl(path, "task table"):
        if not (isinstance(row.get("task_index"), int) and isinstance(row.get("task"), str)):
            raise LeRobotDatasetError(f"{path}: row {row!r:.120} expected {{'task_index': int, 'task': str}}")
        tasks[row["task_index"]] = row["task"]
    chunks = info.get("chunks_size", 1000)
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise LeRobotDatasetError(f"{root / INFO}: field 'chunks_size' is {chunks!r}, expected an int >= 1")
    videos = _video_keys(info)
    path = root / EPISODES_V2
    episodes = []
    for row in read_jsonl(path, "episode metadata"):
        ep, length, ep_tasks = row.get("episode_index"), row.get("length"), row.get("tasks")
        if not (isinstance(ep, int) and isinstance(length, int) and isinstance(ep_tasks, list) and ep_tasks
                and all(isinstance(s, str) for s in ep_tasks)):
            raise LeRobotDatasetError(f"{path}: row {row!r:.120} expected {{'episode_index': int, 'tasks': [str, ...], "
                                      "'length': int}")
        where = dict(episode_chunk=ep // chunks, episode_index=ep)
        data = root / _format(info["data_path"], root / INFO, "data_path", **where)
        vids = {k: (root / _format(info.get("video_path"), root / INFO, "video_path", video_key=k, **where), 0.0)
                for k in videos}
        episodes.append(EpisodeRef(ep, length, ep_tasks[0], _group(ep_tasks[0], row.get(TASK_NAME)), data, vids, path))
    return tasks, episodes
