"""Host-side episodic batches: per task, two disjoint K-shot support views and query chunks.

A task's demos are a dict {"state" (N, T, d_q), "actions" (N, T, d_a), "lengths" (N,) int,
"instruction" str, optional "image" (N, T, S, S, 3) uint8}; frames at or beyond a demo's length
are padding. Each task needs at least 2 * K_max + 1 demos (K_max = `shots` or `max_shots`) so
support view a, support view b and the query set are disjoint and non-empty.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

_FRAME_KEYS = ("state", "actions", "image")


def _check_int(field: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{field}: expected an int >= {low}, got {value!r}")
    return int(value)


def _validate_task(name: str, demos: dict, horizon: int, min_demos: int, shots_field: str) -> None:
    for key in ("state", "actions", "lengths", "instruction"):
        if key not in demos:
            raise ValueError(f"task {name!r}: missing field {key!r}, expected state, actions, lengths, instruction")
    state, actions, lengths = (np.asarray(demos[k]) for k in ("state", "actions", "lengths"))
    if state.ndim != 3 or actions.ndim != 3 or lengths.ndim != 1:
        raise ValueError(
            f"task {name!r}: expected state (N, T, d_q), actions (N, T, d_a), lengths (N,), "
            f"got shapes {state.shape}, {actions.shape}, {lengths.shape}"
        )
    if not (state.shape[:2] == actions.shape[:2] and state.shape[0] == lengths.shape[0]):
        raise ValueError(
            f"task {name!r}: state {state.shape}, actions {actions.shape}, lengths {lengths.shape} disagree on N or T"
        )
    if "image" in demos:
        image = np.asarray(demos["image"])
        if image.dtype != np.uint8 or image.ndim != 5 or image.shape[:2] != state.shape[:2] or image.shape[-1] != 3:
            raise ValueError(
                f"task {name!r}: image expected uint8 (N, T, S, S, 3) matching state {state.shape}, "
                f"got {image.dtype} {image.shape}"
            )
    if not np.issubdtype(lengths.dtype, np.integer):
        raise ValueError(f"task {name!r}: lengths expected an integer array, got dtype {lengths.dtype}")
    if state.shape[0] < min_demos:
        raise ValueError(
            f"task {name!r}: has {state.shape[0]} demos, expected at least 2 * {shots_field} + 1 = {min_demos}"
        )
    short = np.flatnonzero(lengths < horizon)
    if short.size:
        raise ValueError(f"task {name!r}: demo {short[0]} has length {lengths[short[0]]} < horizon {horizon}")
    long = np.flatnonzero(lengths > state.shape[1])
    if long.size:
        raise ValueError(f"task {name!r}: demo {long[0]} has length {lengths[long[0]]} > array length {state.shape[1]}")
    for key, x in (("state", state), ("actions", actions)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"task {name!r}: {key} contains NaN or inf")
    if not isinstance(demos["instruction"], str):
        raise ValueError(f"task {name!r}: instruction expected a str, got {type(demos['instruction']).__name__}")


def _pad_time(x: np.ndarray, length: int) -> np.ndarray:
    return np.pad(x, [(0, 0), (0, length - x.shape[1])] + [(0, 0)] * (x.ndim - 2))


class EpisodicSampler:
    """Samples episodic batches of `num_tasks` distinct tasks; deterministic given `seed`.

    `sample()` returns {"support_a", "support_b": {"state" (B, K_max, T_max, d_q), "actions"
    (B, K_max, T_max, d_a), "lengths" (B, K_max) int32 (0 for padded demos), "text_tokens" (B, Lt)
    int32, ["image" (B, K_max, T_max, S, S, 3) uint8]}, "query": {"state" (B, Q, d_q), "actions"
    (B, Q, H, d_a), "text_tokens" (B, Q, Lt), ["image" (B, Q, S, S, 3)]}, "task_index" (B,) int32
    into sorted task names}. K ~ uniform{1..max_shots} per task unless `shots` fixes it.
    With `tokens_per_demo` (T') the support views hold only the T' frames per demo that the model's
    support tokenizer reads (`subsample_support`), with lengths T' (0 for padded demos): the same
    model inputs at a fraction of the size (T_max -> T' frames; what makes RGB supports affordable).
    Query chunks start at any frame t of a query demo; a chunk running past the demo's end repeats
    its last action (as LeRobot pads chunks), so the end of an episode is in the training data.
    """

    def __init__(
        self,
        tasks: dict,
        *,
        num_tasks: int,
        queries_per_task: int,
        max_shots: int,
        horizon: int,
        tokenize: Callable[[str], np.ndarray],
        seed: int,
        shots: int | None = None,
        tokens_per_demo: int | None = None,
    ):
        self.num_tasks = _check_int("num_tasks", num_tasks, 1)
        self.queries_per_task = _check_int("queries_per_task", queries_per_task, 1)
        self.max_shots = _check_int("max_shots", max_shots, 1)
        self.horizon = _check_int("horizon", horizon, 1)
        _check_int("seed", seed, 0)
        if shots is not None and not 1 <= _check_int("shots", shots, 1) <= self.max_shots:
            raise ValueError(f"shots: expected None or an int in [1, max_shots={self.max_shots}], got {shots!r}")
        self.shots = shots
        self.tokens_per_demo = None if tokens_per_demo is None else _check_int("tokens_per_demo", tokens_per_demo, 1)
        if not isinstance(tasks, dict) or len(tasks) < self.num_tasks:
            got = len(tasks) if isinstance(tasks, dict) else type(tasks).__name__
            raise ValueError(f"tasks: expected a dict of at least num_tasks={self.num_tasks} tasks, got {got}")
        self.names = sorted(tasks)
        min_demos = 2 * (shots or self.max_shots) + 1
        for name in self.names:
            _validate_task(name, tasks[name], self.horizon, min_demos, "shots" if shots else "max_shots")
        self._check_consistent(tasks)
        self.t_max = max(np.shape(tasks[n]["state"])[1] for n in self.names)
        dtypes = {"state": np.float32, "actions": np.float32, "image": np.uint8}
        self._tasks = [
            {k: _pad_time(np.asarray(tasks[n][k], dtypes[k]), self.t_max) for k in _FRAME_KEYS if k in tasks[n]}
            | {"lengths": np.asarray(tasks[n]["lengths"], np.int32)}
            for n in self.names
        ]
        self._tokens = [np.asarray(tokenize(tasks[n]["instruction"]), np.int32) for n in self.names]
        if len({t.shape for t in self._tokens}) != 1 or self._tokens[0].ndim != 1:
            shapes = sorted({t.shape for t in self._tokens})
            raise ValueError(f"tokenize: expected (Lt,) tokens of one length for every task, got shapes {shapes}")
        self._rng = np.random.default_rng(seed)

    def _check_consistent(self, tasks: dict) -> None:
        for key in _FRAME_KEYS:
            present = [n for n in self.names if key in tasks[n]]
            if 0 < len(present) < len(self.names):
                missing = sorted(set(self.names) - set(present))[0]
                raise ValueError(f"task {missing!r}: has no {key} while other tasks have one")
            shapes = {np.shape(tasks[n][key])[2:] for n in present}
            if len(shapes) > 1:
                raise ValueError(f"{key}: inconsistent feature shapes across tasks, got {sorted(shapes)}")

    def state_dict(self) -> dict:
        """Generator state: load it into a sampler of the same tasks to continue the stream."""
        return {"bit_generator": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or not isinstance(state.get("bit_generator"), dict):
            raise ValueError(f"state: expected a dict from state_dict() with a 'bit_generator' dict, got {state!r:.200}")
        self._rng.bit_generator.state = state["bit_generator"]

    def _support(self, demos: dict, idx: np.ndarray, tokens: np.ndarray) -> dict:
        """The K = idx.size demos idx, zero-padded to max_shots; with tokens_per_demo only the T' frames
        the support tokenizer reads are gathered (never the whole (K, T_max, S, S, 3) video)."""
        k, t = idx.size, self.tokens_per_demo
        lengths = np.zeros(self.max_shots, np.int32)
        lengths[:k] = demos["lengths"][idx]
        # (K, T') frames, every one inside its demo; without subsampling all T_max, masked past the end
        frames = subsample_indices(lengths[:k], t) if t else np.broadcast_to(np.arange(self.t_max), (k, self.t_max))
        valid = None if t else frames < lengths[:k, None]
        out = {}
        for key in _FRAME_KEYS:
            if key in demos:
                x = np.zeros((self.max_shots, frames.shape[1]) + demos[key].shape[2:], demos[key].dtype)
                x[:k] = demos[key][idx[:, None], frames]
                if valid is not None:
                    x[:k] *= valid.reshape(valid.shape + (1,) * (x.ndim - 2)).astype(x.dtype)
                out[key] = x
        out["lengths"] = subsampled_lengths(lengths, t) if t else lengths
        return out | {"text_tokens": tokens}

    def _query(self, demos: dict, pool: np.ndarray, tokens: np.ndarray) -> dict:
        q = self.queries_per_task
        d = pool[self._rng.integers(0, pool.size, q)]
        last = demos["lengths"][d] - 1
        t = self._rng.integers(0, last + 1)  # (Q,) any frame, so the policy also learns the episode's end
        window = np.minimum(t[:, None] + np.arange(self.horizon), last[:, None])  # (Q, H): past the end, repeat the last action
        out = {"state": demos["state"][d, t], "actions": demos["actions"][d[:, None], window]}
        if "image" in demos:
            out["image"] = demos["image"][d, t]
        return out | {"text_tokens": np.broadcast_to(tokens, (q, tokens.size)).copy()}

    def sample(self) -> dict:
        """One episodic batch (see the class docstring)."""
        task_ids = self._rng.choice(len(self.names), self.num_tasks, replace=False)
        parts = {"support_a": [], "support_b": [], "query": []}
        for i in task_ids:
            demos, tokens = self._tasks[i], self._tokens[i]
            k = self.shots or int(self._rng.integers(1, self.max_shots + 1))
            perm = self._rng.permutation(demos["lengths"].size)
            parts["support_a"].append(self._support(demos, perm[:k], tokens))
            parts["support_b"].append(self._support(demos, perm[k : 2 * k], tokens))
            parts["query"].append(self._query(demos, perm[2 * k :], tokens))
        batch = {part: {key: np.stack([p[key] for p in ps]) for key in ps[0]} for part, ps in parts.items()}
        return batch | {"task_index": task_ids.astype(np.int32)}


def subsample_indices(lengths, num_tokens: int) -> np.ndarray:
    """NumPy twin of tpflow_jax.model.support.subsample_indices: lengths (..., K) -> (..., K, T') evenly
    spaced frame indices round(linspace(0, 1, T') * (length - 1)) (index 0 for padded demos)."""
    last = np.maximum(np.asarray(lengths) - 1, 0).astype(np.float64)[..., None]
    return np.round(np.linspace(0.0, 1.0, num_tokens) * last).astype(np.int64)


def subsampled_lengths(lengths, num_tokens: int) -> np.ndarray:
    """Demo lengths after subsampling: T' for every real demo, 0 stays 0 (padding)."""
    return np.where(np.asarray(lengths) > 0, num_tokens, 0).astype(np.int32)


def subsample_frames(support: dict, num_tokens: int) -> dict:
    """A support dict (K, T, ...) cut to the T' frames its demos' tokens read, lengths -> T' (0 stays 0).
    The model reads exactly the same frames from the result as from the input."""
    idx = subsample_indices(support["lengths"], num_tokens)
    out = dict(support)
    for key in _FRAME_KEYS:
        if key in support:
            x = np.asarray(support[key])
            out[key] = np.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)
    out["lengths"] = subsampled_lengths(support["lengths"], num_tokens)
    return out


def compute_normalizer(tasks: dict) -> dict:
    """Mean/std of state and actions over all valid frames: {"state_mean", "state_std" (d_q,),
    "action_mean", "action_std" (d_a,)} float32, std floored at 1e-3."""
    if not isinstance(tasks, dict) or not tasks:
        got = "an empty dict" if isinstance(tasks, dict) else type(tasks).__name__
        raise ValueError(f"tasks: expected a non-empty dict of tasks, got {got}")
    stats = {}
    for key, prefix in (("state", "state"), ("actions", "action")):
        frames = []
        for name in sorted(tasks):
            x, lengths = np.asarray(tasks[name][key], np.float64), np.asarray(tasks[name]["lengths"])
            frames.append(x[np.arange(x.shape[1])[None] < lengths[:, None]])
        frames = np.concatenate(frames)
        if not np.all(np.isfinite(frames)):
            raise ValueError(f"tasks: {key} contains NaN or inf")
        stats[f"{prefix}_mean"] = frames.mean(0).astype(np.float32)
        stats[f"{prefix}_std"] = np.maximum(frames.std(0), 1e-3).astype(np.float32)
    return stats


def normalize_batch(batch: dict, stats: dict) -> dict:
    """New batch with every state/actions field mapped to (x - mean) / std; padded support frames stay 0."""
    out = dict(batch)
    for part in ("support_a", "support_b", "query"):
        if part not in batch:
            continue
        fields = dict(batch[part])
        for key, prefix in (("state", "state"), ("actions", "action")):
            x = (fields[key] - stats[f"{prefix}_mean"]) / stats[f"{prefix}_std"]
            if part != "query":  # (B, K, T, d): zero frames beyond each demo's length
                valid = np.arange(x.shape[2]) < fields["lengths"][..., None]
                x = x * valid[..., None]
            fields[key] = x.astype(np.float32)
        out[part] = fields
    return out


def denormalize_actions(actions, stats: dict):
    """Inverse of the action normalisation: (..., d_a) -> (..., d_a); numpy or jax arrays."""
    return actions * stats["action_std"] + stats["action_mean"]
