"""On-disk format of simulated demonstrations ("tpflow-sim-demos", version 1): writer and reader.

Layout (docs/DATASET.md has the full specification):

    ROOT/dataset.json                       format, version, dataset metadata, task table
    ROOT/tasks/<task>/shard-<NNNNN>/        one .npy per array + shard.json (counts, shapes,
                                            dtypes, sha256 of every array)

`dataset.json` is the single source of truth: a shard exists for readers only once it is listed
there. The writer builds each shard in a temporary sibling directory `.shard-<NNNNN>.tmp-*`,
fsyncs it, renames it into place, then rewrites `dataset.json` atomically (temp file +
`os.replace`). A crash at any point leaves the previously listed shards intact and readable;
leftovers (temporary directories, or a renamed shard whose listing did not happen) are invisible
to readers and deleted the next time a `DemoWriter` opens the root.

Writer (one per root at a time, guarded by an flock on ROOT/.lock):

    meta = DatasetMeta(suite="so101_pick", action_mode="joint", control_hz=30.0,
                       state_fields=[...], action_fields=[...], image_size=128, generator={...})
    with DemoWriter(root, meta, resume=True) as w:
        done = w.completed_shards()                      # {task: [shard indices]}
        for i in range(num_shards):
            if i not in done.get(task.name, []):
                w.write_shard(task, batch_i, index=i)    # task: TaskMeta

Reader: `load_demos(root, split=..., tasks=..., ...)` -> {task: {"state", "actions", "lengths",
"instruction", ["image"]}}, the in-memory format of `tpflow_jax.data.sources.DemoSource`;
`read_meta(root)`; `read_shard(root, task, index)` (memory-mapped arrays); `verify_dataset(root)`.
Every inconsistency raises `DatasetError` (a ValueError) naming the file and the field.
"""
from __future__ import annotations

import dataclasses
import difflib
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from tpflow_jax.io import atomic_write_text
from tpflow_jax.io import fsync_dir as _fsync_dir

FORMAT = "tpflow-sim-demos"
VERSION = 1
SHARD_FORMAT = "tpflow-sim-demos-shard"
SPLITS = ("source", "target", "diagnostic")
ACTION_MODES = ("joint", "ee")
DATASET_FILE = "dataset.json"
SHARD_FILE = "shard.json"
LOCK_FILE = ".lock"
TASKS_DIR = "tasks"

_TASK_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,127}$")
_SHARD_DIR = re.compile(r"^shard-(\d{5,})$")
_SHARD_TMP = re.compile(r"^\.shard-\d{5,}\.tmp-")
_DATASET_TMP = re.compile(r"^\." + re.escape(DATASET_FILE) + r"\..*\.tmp$")

# Arrays of a shard: name -> (dtype, shape pattern). "E" episodes, "T" steps, "Q"/"A" the lengths
# of state_fields/action_fields, "S" image_size, "P" hidden-parameter count (free per task).
ARRAYS = {
    "state": (np.dtype(np.float32), ("E", "T", "Q")),
    "actions": (np.dtype(np.float32), ("E", "T", "A")),
    "lengths": (np.dtype(np.int32), ("E",)),
    "phase": (np.dtype(np.int8), ("E", "T")),
    "success": (np.dtype(np.bool_), ("E",)),
    "seed": (np.dtype(np.int64), ("E",)),
    "image": (np.dtype(np.uint8), ("E", "T", "S", "S", 3)),
    "hidden": (np.dtype(np.float32), ("E", "P")),
}
REQUIRED = ("state", "actions", "lengths", "phase", "success", "seed")
OPTIONAL = ("image", "hidden")
EXTRAS = ("phase", "success", "seed", "hidden")  # per-episode fields load_demos returns on request


class DatasetError(ValueError):
    """A dataset on disk (or a batch handed to the writer) is missing, inconsistent or corrupt."""


# ------------------------------------------------------------------------------------------------
# metadata


def _check_str_list(field: str, value) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not value:
        raise DatasetError(f"dataset meta field {field}={value!r}: expected a non-empty list of str")
    if not all(isinstance(v, str) and v for v in value):
        raise DatasetError(f"dataset meta field {field}={value!r}: expected a non-empty list of non-empty str")
    if len(set(value)) != len(value):
        dup = sorted({v for v in value if list(value).count(v) > 1})
        raise DatasetError(f"dataset meta field {field}: duplicate names {dup}")
    return tuple(value)


@dataclasses.dataclass(frozen=True)
class DatasetMeta:
    """Dataset-level metadata; a resumed writer must pass exactly the stored values.

    generator: free JSON-able dict describing what produced the data (simulator/expert versions,
    expert parameters, seed scheme). It is compared on resume like every other field, so keep
    volatile things (timestamps, host names) out of it: put them into `write_shard(info=...)`.
    """

    suite: str
    action_mode: str  # "joint" | "ee"
    control_hz: float
    state_fields: tuple[str, ...]
    action_fields: tuple[str, ...]
    image_size: int | None = None  # None: no images stored
    generator: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.suite, str) or not self.suite:
            raise DatasetError(f"dataset meta field suite={self.suite!r}: expected a non-empty str")
        if self.action_mode not in ACTION_MODES:
            raise DatasetError(f"dataset meta field action_mode={self.action_mode!r}: expected one of "
                               f"{list(ACTION_MODES)}")
        hz = self.control_hz
        if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not math.isfinite(hz) or hz <= 0:
            raise DatasetError(f"dataset meta field control_hz={hz!r}: expected a positive number")
        object.__setattr__(self, "control_hz", float(hz))
        object.__setattr__(self, "state_fields", _check_str_list("state_fields", self.state_fields))
        object.__setattr__(self, "action_fields", _check_str_list("action_fields", self.action_fields))
        s = self.image_size
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 1):
            raise DatasetError(f"dataset meta field image_size={s!r}: expected None or a positive int")
        object.__setattr__(self, "image_size", None if s is None else int(s))
        if not isinstance(self.generator, dict):
            raise DatasetError(f"dataset meta field generator={self.generator!r}: expected a dict")
        try:
            gen = json.loads(json.dumps(self.generator, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"dataset meta field generator: expected a JSON-serialisable dict ({e})") from None
        object.__setattr__(self, "generator", gen)

    def to_json(self) -> dict:
        return {"suite": self.suite, "action_mode": self.action_mode, "control_hz": self.control_hz,
                "state_fields": list(self.state_fields), "action_fields": list(self.action_fields),
                "image_size": self.image_size, "generator": self.generator}

    @classmethod
    def from_json(cls, data, where: str = "dataset meta") -> "DatasetMeta":
        if not isinstance(data, dict):
            raise DatasetError(f"{where}: expected an object, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in data and n not in ("image_size", "generator")]
        if missing:
            raise DatasetError(f"{where}: missing field(s) {missing}")
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise DatasetError(f"{where}: unknown field(s) {unknown}; known fields are {names}")
        try:
            return cls(**data)
        except DatasetError as e:
            raise DatasetError(f"{where}: {e}") from None


@dataclasses.dataclass(frozen=True)
class TaskMeta:
    """One task: a file-system-safe name, its language instruction, split and group."""

    name: str
    instruction: str
    split: str  # "source" | "target" | "diagnostic"
    group: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not _TASK_NAME.match(self.name):
            raise DatasetError(f"task field name={self.name!r}: expected 1-128 characters of [A-Za-z0-9_.+-], "
                               "not starting with '.', '_', '+' or '-'")
        if not isinstance(self.instruction, str) or not self.instruction:
            raise DatasetError(f"task {self.name!r}: field instruction={self.instruction!r}: expected a non-empty str")
        if self.split not in SPLITS:
            raise DatasetError(f"task {self.name!r}: field split={self.split!r}: expected one of {list(SPLITS)}")
        if not isinstance(self.group, str):
            raise DatasetError(f"task {self.name!r}: field group={self.group!r}: expected a str")

    def to_json(self) -> dict:
        return {"instruction": self.instruction, "split": self.split, "group": self.group}


def _meta_mismatch(stored: dict, given: dict) -> str | None:
    """'field: stored X, given Y' for the first differing field (generator keys named), else None."""
    for key in given:
        a, b = stored.get(key), given[key]
        if a == b:
            continue
        if key == "generator" and isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                if a.get(k, "<absent>") != b.get(k, "<absent>"):
                    return f"generator.{k}: stored {a.get(k, '<absent>')!r}, given {b.get(k, '<absent>')!r}"
        return f"{key}: stored {a!r}, given {b!r}"
    return None


# ------------------------------------------------------------------------------------------------
# file helpers


def _save_npy(path: Path, x: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.lib.format.write_array(f, np.ascontiguousarray(x), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _sha256(x: np.ndarray) -> str:
    h = hashlib.sha256()
    flat = np.ascontiguousarray(x).reshape(-1).view(np.uint8)
    step = 1 << 26  # 64 MiB at a time: memmapped images are hashed without loading them whole
    for i in range(0, flat.size, step):
        h.update(flat[i : i + step])
    return h.hexdigest()


def _read_json(path: Path, what: str) -> dict:
    try:
        text = path.read_text("utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} not found") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _dumps(data: dict) -> str:
    """Indented JSON; lists/objects of scalars that fit in 100 characters stay on one line."""

    def fmt(x, pad: str) -> str:
        flat = json.dumps(x, allow_nan=False)
        scalars = isinstance(x, (list, dict)) and all(
            not isinstance(v, (list, dict)) for v in (x.values() if isinstance(x, dict) else x))
        if not isinstance(x, (list, dict)) or (scalars and len(flat) + len(pad) <= 100) or not x:
            return flat
        inner = pad + " "
        if isinstance(x, dict):
            items = [f"{inner}{json.dumps(k)}: {fmt(v, inner)}" for k, v in x.items()]
            return "{\n" + ",\n".join(items) + "\n" + pad + "}"
        return "[\n" + ",\n".join(inner + fmt(v, inner) for v in x) + "\n" + pad + "]"

    return fmt(data, "") + "\n"


def _shard_dirname(index: int) -> str:
    return f"shard-{index:05d}"


# ------------------------------------------------------------------------------------------------
# dataset.json


def _check_header(data: dict, path: Path, fmt: str) -> None:
    if data.get("format") != fmt:
        raise DatasetError(f"{path}: field 'format' is {data.get('format')!r}, expected {fmt!r}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"{path}: field 'version' is {version!r}, expected an int")
    if version != VERSION:
        newer = " (written by a newer tpflow-jax; upgrade to read it)" if version > VERSION else ""
        raise DatasetError(f"{path}: field 'version' is {version}, this reader understands version {VERSION}{newer}")


def _validate_dataset(data: dict, path: Path) -> dict:
    _check_header(data, path, FORMAT)
    for key in ("meta", "tasks"):
        if key not in data:
            raise DatasetError(f"{path}: missing field {key!r}")
    DatasetMeta.from_json(data["meta"], where=f"{path}: field 'meta'")
    if not isinstance(data["tasks"], dict):
        raise DatasetError(f"{path}: field 'tasks' expected an object name -> task, got {type(data['tasks']).__name__}")
    for name, entry in data["tasks"].items():
        where = f"{path}: tasks[{name!r}]"
        if not isinstance(entry, dict):
            raise DatasetError(f"{where}: expected an object, got {type(entry).__name__}")
        for key in ("instruction", "split", "group", "shards", "episodes"):
            if key not in entry:
                raise DatasetError(f"{where}: missing field {key!r}")
        try:
            TaskMeta(name, entry["instruction"], entry["split"], entry["group"])
        except DatasetError as e:
            raise DatasetError(f"{where}: {e}") from None
        if not isinstance(entry["shards"], list):
            raise DatasetError(f"{where}: field 'shards' expected a list")
        for s in entry["shards"]:
            if not (isinstance(s, dict) and isinstance(s.get("index"), int) and isinstance(s.get("episodes"), int)
                    and s.get("dir") == _shard_dirname(s["index"])):
                raise DatasetError(f"{where}: bad shard entry {s!r}; expected "
                                   "{'index': i, 'dir': 'shard-<iiiii>', 'episodes': n, ...}")
    return data


def read_meta(root: str | Path) -> dict:
    """The validated content of ROOT/dataset.json: {"format", "version", "meta": {suite, action_mode,
    control_hz, state_fields, action_fields, image_size, generator}, "tasks": {name: {instruction,
    split, group, shards: [{index, dir, episodes, successful, steps}], episodes, successful,
    hidden_dim}}}."""
    root = Path(root)
    path = root / DATASET_FILE
    if not path.exists():
        hint = "" if root.exists() else " (the directory does not exist)"
        raise DatasetError(f"{path}: no dataset.json{hint}; expected a tpflow-sim-demos dataset root "
                           "(write one with `tpflow-jax gen-demos`)")
    return _validate_dataset(_read_json(path, "dataset.json"), path)


# ------------------------------------------------------------------------------------------------
# shards


def _expected_shape(pattern: tuple, dims: dict) -> tuple:
    return tuple(dims[p] if isinstance(p, str) else p for p in pattern)


def _validate_batch(batch: dict, meta: DatasetMeta, task: str) -> dict:
    """The batch as arrays of the stored dtypes, or DatasetError naming the field."""
    if not isinstance(batch, dict):
        raise DatasetError(f"task {task!r}: batch expected a dict of arrays, got {type(batch).__name__}")
    allowed = REQUIRED + OPTIONAL
    unknown = sorted(set(batch) - set(allowed))
    if unknown:
        raise DatasetError(f"task {task!r}: batch has unknown field(s) {unknown}; expected {list(allowed)}")
    missing = [k for k in REQUIRED if k not in batch or batch[k] is None]
    if missing:
        raise DatasetError(f"task {task!r}: batch is missing field(s) {missing}")
    has_image = batch.get("image") is not None
    if has_image != (meta.image_size is not None):
        want = f"image_size={meta.image_size}" if meta.image_size else "image_size=None (no images)"
        raise DatasetError(f"task {task!r}: batch {'has' if has_image else 'has no'} field 'image' but the "
                           f"dataset meta says {want}")
    out = {}
    for key in allowed:
        if batch.get(key) is None:
            continue
        x = np.asarray(batch[key])
        dtype = ARRAYS[key][0]
        if dtype.kind == "f":
            if x.dtype.kind != "f":
                raise DatasetError(f"task {task!r}: batch field {key!r} has dtype {x.dtype}, expected float32")
            x = x.astype(np.float32, copy=False)
            if not np.all(np.isfinite(x)):
                raise DatasetError(f"task {task!r}: batch field {key!r} contains NaN or inf")
        elif dtype.kind == "b":
            if x.dtype.kind in "iu" and np.all((x == 0) | (x == 1)):
                x = x.astype(bool)
            elif x.dtype.kind != "b":
                raise DatasetError(f"task {task!r}: batch field {key!r} has dtype {x.dtype}, expected bool")
        elif key == "image":
            if x.dtype != np.uint8:
                raise DatasetError(f"task {task!r}: batch field 'image' has dtype {x.dtype}, expected uint8 RGB")
        else:  # integer fields
            info = np.iinfo(dtype)
            if x.dtype.kind not in "iu" or (x.size and (x.min() < info.min or x.max() > info.max)):
                raise DatasetError(f"task {task!r}: batch field {key!r} has dtype {x.dtype}, expected integers "
                                   f"fitting {dtype}")
            x = x.astype(dtype, copy=False)
        out[key] = x
    state = out["state"]
    if state.ndim != 3 or state.shape[0] < 1 or state.shape[1] < 1:
        raise DatasetError(f"task {task!r}: batch field 'state' has shape {state.shape}, expected (E, T, "
                           f"{len(meta.state_fields)}) with E, T >= 1")
    hidden = out.get("hidden")
    p = hidden.shape[-1] if hidden is not None and hidden.ndim == 2 else None
    if hidden is not None and not p:
        raise DatasetError(f"task {task!r}: batch field 'hidden' has shape {hidden.shape}, expected (E, P) with "
                           "P >= 1 (omit the field when there are no hidden parameters)")
    dims = {"E": state.shape[0], "T": state.shape[1], "Q": len(meta.state_fields), "A": len(meta.action_fields),
            "S": meta.image_size, "P": p}
    for key, x in out.items():
        want = _expected_shape(ARRAYS[key][1], dims)
        if x.shape != want:
            raise DatasetError(f"task {task!r}: batch field {key!r} has shape {x.shape}, expected {want} "
                               f"(E={dims['E']} episodes, T={dims['T']} steps)")
    lengths = out["lengths"]
    bad = np.flatnonzero((lengths < 1) | (lengths > dims["T"]))
    if bad.size:
        raise DatasetError(f"task {task!r}: batch field 'lengths': episode {bad[0]} has length {lengths[bad[0]]}, "
                           f"expected 1..T={dims['T']}")
    return out


def _open_array(path: Path, key: str, spec: dict, mmap: bool) -> np.ndarray:
    if not path.exists():
        raise DatasetError(f"{path}: array file of field {key!r} is missing (listed in shard.json)")
    try:
        x = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"{path}: field {key!r}: unreadable .npy file ({e})") from None
    if x.dtype != np.dtype(spec["dtype"]):
        raise DatasetError(f"{path}: field {key!r} has dtype {x.dtype}, shard.json says {np.dtype(spec['dtype'])}")
    if list(x.shape) != list(spec["shape"]):
        raise DatasetError(f"{path}: field {key!r} has shape {tuple(x.shape)}, shard.json says {tuple(spec['shape'])}")
    return x


def _validate_shard_json(info: dict, path: Path, meta: dict, task: str, index: int) -> dict:
    _check_header(info, path, SHARD_FORMAT)
    for key in ("task", "index", "episodes", "steps", "arrays"):
        if key not in info:
            raise DatasetError(f"{path}: missing field {key!r}")
    for key in ("episodes", "steps"):
        if isinstance(info[key], bool) or not isinstance(info[key], int) or info[key] < 1:
            raise DatasetError(f"{path}: field {key!r} is {info[key]!r}, expected an int >= 1")
    if info["task"] != task or info["index"] != index:
        raise DatasetError(f"{path}: fields task={info['task']!r}, index={info['index']!r}; expected the "
                           f"location's task={task!r}, index={index}")
    arrays = info["arrays"]
    if not isinstance(arrays, dict):
        raise DatasetError(f"{path}: field 'arrays' expected an object")
    missing = [k for k in REQUIRED if k not in arrays]
    if meta["image_size"] is not None and "image" not in arrays:
        missing.append("image")
    if missing:
        raise DatasetError(f"{path}: field 'arrays' is missing {missing}")
    unknown = sorted(set(arrays) - set(ARRAYS))
    if unknown:
        raise DatasetError(f"{path}: field 'arrays' has unknown entries {unknown}; expected {list(ARRAYS)}")
    hidden = arrays.get("hidden", {}).get("shape") if isinstance(arrays.get("hidden"), dict) else None
    dims = {"E": info["episodes"], "T": info["steps"], "Q": len(meta["state_fields"]),
            "A": len(meta["action_fields"]), "S": meta["image_size"],
            "P": hidden[-1] if isinstance(hidden, list) and hidden else None}
    for key, spec in arrays.items():
        if not (isinstance(spec, dict) and {"file", "dtype", "shape"} <= set(spec) and isinstance(spec["shape"], list)
                and all(isinstance(n, int) for n in spec["shape"])):
            raise DatasetError(f"{path}: arrays[{key!r}] expected {{'file', 'dtype', 'shape', 'sha256'}}, got {spec!r}")
        if spec["file"] != f"{key}.npy":
            raise DatasetError(f"{path}: arrays[{key!r}].file={spec['file']!r}, expected {key + '.npy'!r}")
        dtype, pattern = ARRAYS[key]
        try:
            stored = np.dtype(spec["dtype"])
        except TypeError:
            stored = None
        if stored != dtype:
            raise DatasetError(f"{path}: arrays[{key!r}].dtype={spec['dtype']!r}, expected {dtype}")
        want = _expected_shape(pattern, dims)
        if tuple(spec["shape"]) != want:
            raise DatasetError(f"{path}: arrays[{key!r}].shape={tuple(spec['shape'])}, expected {want} "
                               f"(episodes={dims['E']}, steps={dims['T']}, dataset meta)")
    return info


def read_shard(root: str | Path, task: str, index: int, *, mmap: bool = True, verify: bool = False,
               _meta: dict | None = None) -> dict:
    """One listed shard's arrays (np.memmap with mmap=True) + "info" (its shard.json).

    verify=True also checks every array's sha256 against shard.json (reads everything once)."""
    root = Path(root)
    data = _meta or read_meta(root)
    _check_tasks(data, [task], root)
    listed = [s["index"] for s in data["tasks"][task]["shards"]]
    if index not in listed:
        raise DatasetError(f"{root / DATASET_FILE}: task {task!r} lists no shard {index}; listed shards: {listed}")
    shard_dir = root / TASKS_DIR / task / _shard_dirname(index)
    info = _validate_shard_json(_read_json(shard_dir / SHARD_FILE, "shard.json"), shard_dir / SHARD_FILE,
                                data["meta"], task, index)
    listed_episodes = next(s["episodes"] for s in data["tasks"][task]["shards"] if s["index"] == index)
    if info["episodes"] != listed_episodes:
        raise DatasetError(f"{shard_dir / SHARD_FILE}: field 'episodes' is {info['episodes']}, dataset.json lists "
                           f"{listed_episodes} for this shard")
    out = {}
    for key, spec in info["arrays"].items():
        x = _open_array(shard_dir / spec["file"], key, spec, mmap)
        if verify and spec.get("sha256") and _sha256(x) != spec["sha256"]:
            raise DatasetError(f"{shard_dir / spec['file']}: field {key!r}: content checksum differs from "
                               "shard.json's sha256 (corrupt file)")
        out[key] = x
    lengths = np.asarray(out["lengths"])
    bad = np.flatnonzero((lengths < 1) | (lengths > info["steps"]))
    if bad.size:
        raise DatasetError(f"{shard_dir / 'lengths.npy'}: field 'lengths': episode {bad[0]} has length "
                           f"{lengths[bad[0]]}, expected 1..{info['steps']}")
    out["info"] = info
    return out


def verify_dataset(root: str | Path) -> dict:
    """Read every listed shard, check shapes, dtypes and sha256 checksums; {task: episodes}."""
    data = read_meta(root)
    counts = {}
    for name, entry in sorted(data["tasks"].items()):
        for s in entry["shards"]:
            read_shard(root, name, s["index"], verify=True, _meta=data)
        counts[name] = entry["episodes"]
    return counts


# ------------------------------------------------------------------------------------------------
# reader


def _check_tasks(data: dict, names: Iterable[str], root: Path) -> None:
    valid = sorted(data["tasks"])
    for name in names:
        if name not in data["tasks"]:
            close = difflib.get_close_matches(str(name), valid, n=3, cutoff=0.5)
            hint = f" Did you mean {close}?" if close else ""
            raise DatasetError(f"{root / DATASET_FILE}: unknown task {name!r}.{hint} Valid tasks: {valid}")


def load_demos(
    root: str | Path,
    split: str | None = None,
    tasks: Sequence[str] | None = None,
    successful_only: bool = True,
    max_episodes_per_task: int | None = None,
    with_images: bool = True,
    *,
    extras: Sequence[str] = (),
    verify: bool = False,
) -> dict:
    """Demonstrations grouped by task: {name: {"state" (N, T, d_q) float32, "actions" (N, T, d_a)
    float32, "lengths" (N,) int32, "instruction" str, ["image" (N, T, S, S, 3) uint8]}}.

    Shards of a task are concatenated in index order and zero-padded in time to the task's
    longest shard. split/tasks select tasks (both: the named tasks must be in the split);
    successful_only drops failed episodes; max_episodes_per_task keeps the first N remaining;
    with_images adds "image" when the dataset stores images (ignored otherwise). extras adds
    per-episode fields: "phase" (N, T) int8, "success" (N,) bool, "seed" (N,) int64, "hidden"
    (N, P) float32. Only the selected episodes are read from the memory-mapped shard files.
    Tasks left with no episodes are dropped with a warning; an empty result is an error.
    """
    root = Path(root)
    data = read_meta(root)
    if split is not None and split not in SPLITS:
        raise DatasetError(f"load_demos: split={split!r}, expected None or one of {list(SPLITS)}")
    if max_episodes_per_task is not None and (isinstance(max_episodes_per_task, bool)
                                              or not isinstance(max_episodes_per_task, (int, np.integer))
                                              or max_episodes_per_task < 1):
        raise DatasetError(f"load_demos: max_episodes_per_task={max_episodes_per_task!r}, expected None or an int >= 1")
    bad = [e for e in extras if e not in EXTRAS]
    if bad:
        raise DatasetError(f"load_demos: extras {bad} unknown, expected a subset of {list(EXTRAS)}")
    table = data["tasks"]
    if tasks is not None:
        if isinstance(tasks, str):
            tasks = [tasks]
        _check_tasks(data, tasks, root)
        names = list(dict.fromkeys(tasks))
        if split is not None:
            wrong = [n for n in names if table[n]["split"] != split]
            if wrong:
                raise DatasetError(f"load_demos: task(s) {wrong} are not in split {split!r} "
                                   f"(their splits: {[table[n]['split'] for n in wrong]})")
    else:
        names = sorted(n for n in table if split is None or table[n]["split"] == split)
    keys = ["state", "actions", "lengths"] + [e for e in extras if e != "lengths"]
    if with_images and data["meta"]["image_size"] is not None:
        keys.append("image")
    out, dropped = {}, []
    for name in names:
        demos = _load_task(root, data, name, keys, successful_only, max_episodes_per_task, verify)
        if demos is None:
            dropped.append(name)
        else:
            out[name] = demos
    what = (f"split {split!r}" if split else "all splits") + (f", tasks {list(names)}" if tasks is not None else "")
    if not out:
        splits = sorted({e["split"] for e in table.values()})
        raise DatasetError(
            f"{root / DATASET_FILE}: no episodes selected ({what}, successful_only={successful_only}); "
            f"{len(names)} task(s) matched" + (f", all without {'successful ' if successful_only else ''}episodes"
                                                 if names else f"; the dataset's splits are {splits}"))
    if dropped:
        warnings.warn(f"load_demos({root}): task(s) {dropped} have no "
                      f"{'successful ' if successful_only else ''}episodes and were left out", stacklevel=2)
    return out


def _load_task(root: Path, data: dict, name: str, keys: list, successful_only: bool, limit, verify: bool):
    entry = data["tasks"][name]
    shards, picks = [], []
    remaining = limit if limit is not None else math.inf
    for s in entry["shards"]:
        if remaining <= 0:
            break
        arrays = read_shard(root, name, s["index"], verify=verify, _meta=data)
        if "hidden" in keys and "hidden" not in arrays:
            raise DatasetError(f"{root / TASKS_DIR / name / s['dir']}: extras asks for 'hidden' but this shard "
                               "stores none")
        idx = np.flatnonzero(np.asarray(arrays["success"])) if successful_only else np.arange(s["episodes"])
        idx = idx[: int(min(remaining, idx.size))]
        if idx.size:
            shards.append(arrays)
            picks.append(idx)
            remaining -= idx.size
    n = sum(i.size for i in picks)
    if n == 0:
        return None
    t_max = max(a["info"]["steps"] for a in shards)
    out = {}
    for key in keys:
        first = shards[0][key]
        frame = ARRAYS[key][1][1:2] == ("T",)
        tail = first.shape[2:] if frame else first.shape[1:]
        if any((a[key].shape[2:] if frame else a[key].shape[1:]) != tail for a in shards):
            shapes = sorted({tuple(a[key].shape[1:]) for a in shards})
            raise DatasetError(f"task {name!r}: field {key!r} has different per-episode shapes across shards: {shapes}")
        x = np.zeros((n,) + ((t_max,) if frame else ()) + tail, ARRAYS[key][0])
        row = 0
        for arrays, idx in zip(shards, picks):
            # only these episodes are read from the memmap; a contiguous run is copied once, as a slice
            contiguous = idx[-1] - idx[0] + 1 == idx.size
            src = arrays[key][idx[0] : idx[-1] + 1] if contiguous else arrays[key][idx]
            if frame:
                x[row : row + idx.size, : src.shape[1]] = src
            else:
                x[row : row + idx.size] = src
            row += idx.size
        out[key] = x
    out["instruction"] = entry["instruction"]
    return out


# ------------------------------------------------------------------------------------------------
# writer


def _is_ours(entry: Path) -> bool:
    return entry.name in (DATASET_FILE, LOCK_FILE, TASKS_DIR) or bool(_DATASET_TMP.match(entry.name))


class DemoWriter:
    """Writes episode batches into ROOT as atomic, resumable shards (see the module docstring).

    resume=False: ROOT must be new or empty, or overwrite=True must be given (then the existing
    tpflow-sim-demos dataset in ROOT is replaced; a directory with other content is never deleted).
    resume=True: an existing dataset is continued; its stored metadata must equal `meta`
    (DatasetError naming the field and both values otherwise). Opening cleans up what a crashed
    writer left behind. Only one writer may hold a root at a time (flock on ROOT/.lock).
    """

    def __init__(self, root: str | Path, meta: DatasetMeta | dict, *, resume: bool = False, overwrite: bool = False):
        if isinstance(meta, dict):
            meta = DatasetMeta.from_json(meta)
        if not isinstance(meta, DatasetMeta):
            raise DatasetError(f"DemoWriter: meta expected a DatasetMeta or dict, got {type(meta).__name__}")
        self.root, self.meta = Path(root), meta
        self._lock_fd = None
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            self._open(resume, overwrite)
        except BaseException:
            self.close()
            raise

    # -- opening ---------------------------------------------------------------------------------
    def _lock(self) -> None:
        fd = os.open(self.root / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetError(f"{self.root / LOCK_FILE}: another DemoWriter holds this dataset root; only one "
                               "writer per root at a time") from None
        self._lock_fd = fd

    def _open(self, resume: bool, overwrite: bool) -> None:
        path = self.root / DATASET_FILE
        fresh = {"format": FORMAT, "version": VERSION, "meta": self.meta.to_json(), "tasks": {}}
        if path.exists():
            data = read_meta(self.root)
            shards = sum(len(e["shards"]) for e in data["tasks"].values())
            if resume:
                diff = _meta_mismatch(data["meta"], self.meta.to_json())
                if diff:
                    raise DatasetError(f"{path}: dataset metadata differs from the writer's, field {diff}; "
                                       "resume with the stored metadata, or write to another root")
                self._data = data
                for name, entry in data["tasks"].items():
                    for s in entry["shards"]:
                        if not (self.root / TASKS_DIR / name / s["dir"] / SHARD_FILE).exists():
                            raise DatasetError(f"{self.root / TASKS_DIR / name / s['dir']}: listed in dataset.json "
                                               "but missing on disk; the dataset is damaged (overwrite=True "
                                               "regenerates it)")
            elif overwrite:
                self._data = fresh
                self._commit_table()  # from here on, every old shard is unlisted garbage
            else:
                raise DatasetError(f"{self.root}: already holds a {FORMAT} dataset ({len(data['tasks'])} tasks, "
                                   f"{shards} shards); pass resume=True to continue it or overwrite=True to replace it")
        else:
            foreign = sorted(e.name for e in self.root.iterdir() if not _is_ours(e))
            if foreign:
                raise DatasetError(f"{self.root}: not empty and holds no {DATASET_FILE} (found {foreign[:5]}); "
                                   "refusing to write a dataset there (overwrite=True never deletes foreign files); "
                                   "use a new or empty directory")
            if (self.root / TASKS_DIR).exists() and not overwrite:
                raise DatasetError(f"{self.root}: holds a '{TASKS_DIR}' directory but no {DATASET_FILE}; pass "
                                   "overwrite=True to replace it")
            self._data = fresh
            self._commit_table()
        self._collect_garbage()

    def _collect_garbage(self) -> None:
        """Delete temporary files/directories and unlisted shards (leftovers of a crashed writer)."""
        for entry in self.root.iterdir():
            if _DATASET_TMP.match(entry.name):
                entry.unlink()
        tasks_dir = self.root / TASKS_DIR
        if not tasks_dir.is_dir():
            return
        for task_dir in tasks_dir.iterdir():
            if not task_dir.is_dir():
                continue
            entry = self._data["tasks"].get(task_dir.name)
            listed = {s["dir"] for s in entry["shards"]} if entry else set()
            for child in task_dir.iterdir():
                if child.is_dir() and (_SHARD_TMP.match(child.name)
                                       or (_SHARD_DIR.match(child.name) and child.name not in listed)):
                    shutil.rmtree(child)
            if entry is None and not any(task_dir.iterdir()):
                task_dir.rmdir()

    # -- queries ---------------------------------------------------------------------------------
    @property
    def tasks(self) -> dict:
        """Copy of the task table: {name: {instruction, split, group, shards, episodes, successful}}."""
        return json.loads(json.dumps(self._data["tasks"]))

    def completed_shards(self, task: str | None = None):
        """{task: sorted shard indices} of every committed shard, or one task's list."""
        done = {n: [s["index"] for s in e["shards"]] for n, e in self._data["tasks"].items()}
        return done if task is None else done.get(task, [])

    def has_shard(self, task: str, index: int) -> bool:
        return index in self.completed_shards(task)

    # -- writing ---------------------------------------------------------------------------------
    def _commit_table(self) -> None:
        atomic_write_text(self.root / DATASET_FILE, _dumps(self._data))
        _fsync_dir(self.root)

    def write_shard(self, task: TaskMeta | dict, batch: dict, index: int | None = None,
                    info: dict | None = None) -> int:
        """Validate and commit one batch of episodes of `task` as shard `index` (default: next free).

        batch: state (E, T, d_q) float32, actions (E, T, d_a) float32, lengths (E,) int32,
        phase (E, T) int8, success (E,) bool, seed (E,) int64, [image (E, T, S, S, 3) uint8],
        [hidden (E, P) float32]. info: free JSON-able dict stored in shard.json (timings, host).
        Returns the shard index. A task's instruction/split/group must agree across its shards.
        """
        if self._lock_fd is None:
            raise DatasetError(f"{self.root}: DemoWriter is closed")
        if isinstance(task, dict):
            task = TaskMeta(**task)
        if not isinstance(task, TaskMeta):
            raise DatasetError(f"write_shard: task expected a TaskMeta or dict, got {type(task).__name__}")
        entry = self._data["tasks"].get(task.name)
        if entry is not None:
            for key, value in task.to_json().items():
                if entry[key] != value:
                    raise DatasetError(f"task {task.name!r}: field {key}: stored {entry[key]!r}, given {value!r}")
        done = self.completed_shards(task.name)
        if index is None:
            index = max(done, default=-1) + 1
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise DatasetError(f"write_shard: index={index!r}, expected None or an int >= 0")
        index = int(index)
        if index in done:
            raise DatasetError(f"task {task.name!r}: shard {index} is already written (completed shards: {done}); "
                               "skip it when resuming")
        arrays = _validate_batch(batch, self.meta, task.name)
        hidden_dim = arrays["hidden"].shape[1] if "hidden" in arrays else None
        if entry is not None and entry["shards"] and entry.get("hidden_dim") != hidden_dim:
            raise DatasetError(f"task {task.name!r}: batch field 'hidden' has P={hidden_dim}, earlier shards of "
                               f"this task have P={entry.get('hidden_dim')}")
        try:
            info = json.loads(json.dumps(info or {}, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"write_shard: info expected a JSON-serialisable dict ({e})") from None

        e, t = arrays["state"].shape[:2]
        task_dir = self.root / TASKS_DIR / task.name
        task_dir.mkdir(parents=True, exist_ok=True)
        final = task_dir / _shard_dirname(index)
        tmp = Path(tempfile.mkdtemp(dir=task_dir, prefix=f".{_shard_dirname(index)}.tmp-"))
        try:
            specs = {}
            for key, x in arrays.items():
                _save_npy(tmp / f"{key}.npy", x)
                specs[key] = {"file": f"{key}.npy", "dtype": x.dtype.str, "shape": list(x.shape), "sha256": _sha256(x)}
            successful = int(arrays["success"].sum())
            shard_info = {"format": SHARD_FORMAT, "version": VERSION, "task": task.name, "index": index,
                          "episodes": e, "steps": t, "successful": successful, "task_meta": task.to_json(),
                          "arrays": specs, "info": info}
            with open(tmp / SHARD_FILE, "w", encoding="utf-8") as f:
                f.write(_dumps(shard_info))
                f.flush()
                os.fsync(f.fileno())
            _fsync_dir(tmp)
            os.rename(tmp, final)  # the shard appears complete or not at all
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fsync_dir(task_dir)
        if entry is None:
            entry = self._data["tasks"][task.name] = task.to_json() | {"shards": [], "episodes": 0, "successful": 0,
                                                                       "hidden_dim": hidden_dim}
        new_entry = dict(entry, shards=sorted(entry["shards"] + [{"index": index, "dir": final.name, "episodes": e,
                                                                   "successful": successful, "steps": t}],
                                              key=lambda s: s["index"]),
                         episodes=entry["episodes"] + e, successful=entry["successful"] + successful,
                         hidden_dim=hidden_dim)
        old = self._data["tasks"][task.name]
        self._data["tasks"][task.name] = new_entry
        try:
            self._commit_table()  # the shard becomes visible to readers here
        except BaseException:
            self._data["tasks"][task.name] = old  # the renamed shard is unlisted; the next open deletes it
            if not old["shards"]:
                del self._data["tasks"][task.name]
            raise
        return index

    def close(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> "DemoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
