"""Episode frames from LeRobot videos (PyAV): decode once, resize, cache as memory-mapped arrays; mp4 writing.

`episode_frames(clips, size, cache_dir)` returns one (L, S, S, 3) uint8 array per `Clip` (an
episode's frames in one video file: the file, the time of the episode's first frame in it and
the L frame timestamps from the data parquet). Clips not yet cached are decoded in one pass per
file (seek to the episode's start, decode forward, pick the frame nearest each timestamp,
within a quarter frame) under one progress bar, and stored as
`<cache_dir>/<key[:2]>/<key>.npy`, key = SHA-256 of (resolved file path, its mtime and size,
the clip's timestamps, S, cache version). Each entry is written to a temporary file and renamed
when complete, so an interrupted decode never leaves a reusable partial entry, and a changed
video file gets new keys. Entries come back as read-only `np.memmap`s.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from tpflow_jax.data.lerobot.table import LeRobotDatasetError
from tpflow_jax.io import atomic_write_bytes

CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Clip:
    """An episode's frames in a video file: frame i is shown at `start + timestamps[i]` seconds."""

    file: Path
    start: float
    timestamps: np.ndarray  # (L,) float64, seconds from the episode's start
    fps: float
    what: str  # "<feature> of episode <i>", for errors


def av():
    try:
        import av as pyav
    except ImportError:
        raise LeRobotDatasetError("LeRobot videos need PyAV: pip install 'tpflow-jax[lerobot]'") from None
    return pyav


def default_cache_dir() -> Path:
    return Path(os.environ.get("TPFLOW_CACHE") or Path.home() / ".cache" / "tpflow-jax") / "lerobot-frames"


def cache_key(clip: Clip, size: int) -> str:
    if not clip.file.is_file():
        raise LeRobotDatasetError(f"{clip.file}: video file of {clip.what} not found")
    st = clip.file.stat()
    ident = {"file": str(clip.file.resolve()), "mtime_ns": st.st_mtime_ns, "bytes": st.st_size, "size": size,
             "start": clip.start, "version": CACHE_VERSION,
             "timestamps": hashlib.sha256(np.ascontiguousarray(clip.timestamps, np.float64).tobytes()).hexdigest()}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def episode_frames(clips: list[Clip], size: int, cache_dir: str | Path | None = None, progress: bool = True) -> list:
    """(L, size, size, 3) uint8 memmap per clip, decoding the clips not cached yet (see module docstring)."""
    from tpflow_jax.progress import progress_bar

    cache = Path(cache_dir) if cache_dir else default_cache_dir()
    paths = [cache / k[:2] / f"{k}.npy" for k in (cache_key(c, size) for c in clips)]
    todo = [i for i, p in enumerate(paths) if not p.is_file()]
    bar = progress_bar(sum(len(clips[i].timestamps) for i in todo), f"decode videos ({size}x{size})", enabled=progress)
    try:
        by_file = {}
        for i in todo:
            by_file.setdefault(clips[i].file, []).append(i)
        for file, idx in by_file.items():
            _decode_file(file, [(clips[i], paths[i]) for i in sorted(idx, key=lambda i: clips[i].start)], size, bar)
    finally:
        bar.close()
    return [_open_entry(p) for p in paths]


def _open_entry(path: Path) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError) as e:
        raise LeRobotDatasetError(f"{path}: unreadable frame cache entry ({e}); delete it to decode again") from None


def _decode_file(file: Path, jobs: list, size: int, bar) -> None:
    pyav = av()
    try:
        with pyav.open(str(file)) as container:
            if not container.streams.video:
                raise LeRobotDatasetError(f"{file}: no video stream ({jobs[0][0].what})")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for clip, path in jobs:
                _write_entry(path, _decode_clip(container, stream, clip, size, bar))
    except pyav.FFmpegError as e:
        raise LeRobotDatasetError(f"{file}: cannot decode the video of {jobs[0][0].what} ({e})") from None


def _decode_clip(container, stream, clip: Clip, size: int, bar) -> np.ndarray:
    queries = clip.start + np.asarray(clip.timestamps, np.float64)
    tol = 0.25 / clip.fps
    out = np.empty((len(queries), size, size, 3), np.uint8)
    container.seek(max(0, int((queries[0] - tol) / stream.time_base)), stream=stream, backward=True, any_frame=False)
    i, last = 0, None
    for frame in container.decode(stream):
        t = frame.time if frame.time is not None else float(frame.pts * stream.time_base)
        last = t
        if t < queries[i] - tol:
            continue
        if t > queries[i] + tol:
            raise LeRobotDatasetError(f"{clip.file}: {clip.what}: no video frame at t={queries[i]:.4f} s (frame {i}: "
                                      f"episode start {clip.start:.4f} s + timestamp {clip.timestamps[i]:.4f} s); the "
                                      f"next frame is at {t:.4f} s")
        out[i] = frame.to_ndarray(width=size, height=size, format="rgb24", interpolation="AREA")
        i += 1
        bar.update(1)
        if i == len(queries):
            return out
    raise LeRobotDatasetError(f"{clip.file}: {clip.what}: the video ends at t={last} s but frame {i} is at "
                              f"t={queries[i]:.4f} s (episode start {clip.start:.4f} s + timestamp "
                              f"{clip.timestamps[i]:.4f} s); truncated video or wrong from_timestamp")


def _write_entry(path: Path, frames: np.ndarray) -> None:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, frames, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())  # temp file + fsync + rename: complete or absent


class VideoWriter:
    """Frames (H, W, 3) uint8 -> an H.264 (libx264, yuv420p) mp4 at `fps`, frame k shown at k / fps."""

    CODEC, PIX_FMT = "libx264", "yuv420p"

    def __init__(self, path: Path, fps: int, height: int, width: int):
        pyav = av()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = pyav.open(str(path), "w")
        self.stream = self.container.add_stream(self.CODEC, rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, self.PIX_FMT
        # no B-frames (pts order = decode order), a keyframe every second, near-lossless quality
        self.stream.options = {"crf": "12", "g": str(fps), "bf": "0", "preset": "veryfast"}
        self.time_base, self.count = Fraction(1, fps), 0

    def write(self, frames: np.ndarray) -> None:
        pyav = av()
        for image in frames:
            frame = pyav.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = self.count, self.time_base
            self.container.mux(self.stream.encode(frame))
            self.count += 1

    def close(self) -> None:
        self.container.mux(self.stream.encode())
        self.container.close()

    def info(self) -> dict:
        """The feature `info` block LeRobot's `get_video_info` reports for this file."""
        return {"video.height": self.stream.height, "video.width": self.stream.width, "video.codec": "h264",
                "video.pix_fmt": self.PIX_FMT, "video.is_depth_map": False, "video.fps": int(1 / self.time_base),
                "video.channels": 3, "has_audio": False}
