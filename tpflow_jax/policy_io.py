"""What the JAX policy (tpflow_jax/policy.py) and the torch policy (tpflow_jax/torch_policy) share:
LeRobot batches -> model inputs, demonstrations -> a padded support set, normalisation, the
action queue, fake inputs and support files. Numpy only (imports without jax or torch).

LeRobot batch (B queries): "observation.state" (B, d_q) in the units the policy was trained on,
"observation.images.<camera>" (B, S, S, 3) uint8 as cameras give it or (B, 3, S, S) float in [0, 1]
as LeRobot datasets give it, "task" a str or B strs (or "task_embedding" (B, d_text) for
text_mode="embedding"). A demonstration: {"observation.state" (T, d_q), "action" (T, d_a),
["observation.images.<camera>" (T, S, S, 3) | (T, 3, S, S)], "task" str}.
"""
from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from configs.schema import FAKE_INSTRUCTION, Config
from tpflow_jax import export_format as fmt
from tpflow_jax import safetensors_io
from tpflow_jax.text import tokenize, tokenize_batch
from tpflow_jax.validate import pad_support

STATE_KEY = "observation.state"
ACTION_KEY = "action"
TASK_KEY = "task"
TASK_EMBEDDING_KEY = "task_embedding"
DEFAULT_CAMERA = "front"


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def to_numpy(x) -> np.ndarray:
    """numpy view of a numpy, jax or torch (any device) array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _shape(x) -> tuple:
    return tuple(x.shape) if hasattr(x, "shape") else np.shape(x)


def _all_finite(x) -> bool:
    return bool((abs(x) < float("inf")).all())


TEXT_CACHE_SIZE = 16  # distinct instruction batches whose features a policy keeps


class PolicyBase:
    """LeRobot-style policy interface on top of a framework's `_encode_support` / `_sample`.

    Subclasses set self.cfg, self.camera, self.n_action_steps, self.normalizer (numpy stats or None)
    through `_init_common` and implement:
      _asarray(x, dtype)                framework array (on the policy's device)
      _channels_last(x)                 (B, 3, S, S) -> (B, S, S, 3)
      _cache_from_numpy(x) / _cache_to_numpy(cache)   support cache arrays from / to numpy
      _encode_support(support) -> cache support: numpy dict (pad_support layout), normalised
      _sample(obs, noise) -> actions    normalised (B, H, d_a); noise (B, H, d_a) framework array or None
      _encode_text(tokens) -> features  instruction features (B, d) of text_tokens (B, Lt)
      weights_fingerprint() -> str       sha256 of the flax-layout weights (export_format)
    """

    def _init_common(self, cfg: Config, normalizer: dict | None, camera: str, n_action_steps: int | None) -> None:
        m = cfg.model
        n = cfg.eval.exec_steps if n_action_steps is None else n_action_steps
        if not isinstance(n, (int, np.integer)) or not 1 <= n <= m.horizon:
            raise ValueError(f"n_action_steps={n!r}: expected an int in 1..model.horizon={m.horizon}")
        if not isinstance(camera, str) or not camera:
            raise ValueError(f"camera={camera!r}: expected a non-empty camera name such as 'front'")
        self.cfg, self.camera, self.n_action_steps = cfg, camera, int(n)
        self.normalizer = normalizer
        stats = normalizer or {"state_mean": np.zeros(m.obs.state_dim, np.float32),
                               "state_std": np.ones(m.obs.state_dim, np.float32),
                               "action_mean": np.zeros(m.action_dim, np.float32),
                               "action_std": np.ones(m.action_dim, np.float32)}
        self._stats_np = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        dims = {"state_mean": m.obs.state_dim, "state_std": m.obs.state_dim, "action_mean": m.action_dim,
                "action_std": m.action_dim}
        bad = {k: self._stats_np[k].shape if k in self._stats_np else "missing" for k in dims
               if k not in self._stats_np or self._stats_np[k].shape != (dims[k],)}
        if bad:
            raise ValueError(f"normalizer: {bad}; expected state_mean/state_std of shape ({m.obs.state_dim},) and "
                             f"action_mean/action_std of shape ({m.action_dim},)")
        self._stats = {k: self._asarray(v, np.float32) for k, v in self._stats_np.items()}
        self._queue: collections.deque = collections.deque()
        self._text_cache: dict = {}  # (shape, token bytes) -> features, at most TEXT_CACHE_SIZE entries
        self._cache = self._encode_support(None) if not m.uses_support else None
        self.support_task: str | None = None

    # ---- batch keys ----
    @property
    def input_keys(self) -> list[str]:
        o = self.cfg.model.obs
        keys = [STATE_KEY] + ([image_key(self.camera)] if o.use_image else [])
        return keys + {"bytes": [TASK_KEY], "embedding": [TASK_EMBEDDING_KEY], "none": []}[o.text_mode]

    def _check_keys(self, data, keys: list[str], where: str) -> None:
        if not hasattr(data, "keys"):
            raise ValueError(f"{where}: expected a dict with keys {keys}, got {type(data).__name__}")
        missing = [k for k in keys if k not in data]
        if missing:
            cams = sorted(k for k in data if k.startswith("observation.images."))
            hint = f"; its camera keys are {cams} (this policy reads camera {self.camera!r})" if cams and any(
                k.startswith("observation.images.") for k in missing) else ""
            raise ValueError(f"{where}: missing keys {missing}; expected keys {keys}, got {sorted(data)}{hint}")

    def _image(self, x, lead: tuple, where: str):
        """(lead, S, S, 3) uint8/float in [0, 255] or (lead, 3, S, S) float in [0, 1] -> (lead, S, S, 3)."""
        s = self.cfg.model.obs.image_size
        shape = _shape(x)
        if shape in (lead + (s, s, 3), lead + (3, s, s)):
            image = self._asarray(x, None if shape[-1] == 3 else np.float32)
            if not _all_finite(image):
                raise ValueError(f"{where}: contains NaN or inf; expected pixel values")
            return image if shape[-1] == 3 else self._channels_last(image * 255.0)
        raise ValueError(f"{where}: shape {shape}; expected {lead + (s, s, 3)} uint8 (channels last) or "
                         f"{lead + (3, s, s)} float in [0, 1] (channels first), image size "
                         f"model.obs.image_size={s}")

    def _text(self, task, batch: int, where: str) -> np.ndarray:
        texts = [task] * batch if isinstance(task, str) else list(task)
        if len(texts) != batch or not all(isinstance(t, str) for t in texts):
            raise ValueError(f"{where}: expected a str or a list of {batch} strs (one per batch element), got "
                             f"{type(task).__name__} of length {len(texts)}")
        return tokenize_batch(texts, self.cfg.model.obs.text_max_len)

    def observation(self, batch: dict) -> dict:
        """LeRobot batch -> model observation {state (normalised), image, text_tokens | text_embedding}."""
        o = self.cfg.model.obs
        self._check_keys(batch, self.input_keys, "batch")
        state = batch[STATE_KEY]
        shape = _shape(state)
        if len(shape) != 2 or shape[1] != o.state_dim:
            raise ValueError(f"batch[{STATE_KEY!r}]: shape {shape}; expected (B, {o.state_dim}) "
                             f"(model.obs.state_dim={o.state_dim})")
        state = self._asarray(state, np.float32)
        if not _all_finite(state):
            raise ValueError(f"batch[{STATE_KEY!r}]: contains NaN or inf; expected finite numbers")
        b = shape[0]
        obs = {"state": (state - self._stats["state_mean"]) / self._stats["state_std"]}
        if o.use_image:
            key = image_key(self.camera)
            obs["image"] = self._image(batch[key], (b,), f"batch[{key!r}]")
        if o.text_mode == "bytes":
            obs["text_tokens"] = self._asarray(self._text(batch[TASK_KEY], b, f"batch[{TASK_KEY!r}]"), np.int32)
        elif o.text_mode == "embedding":
            emb = batch[TASK_EMBEDDING_KEY]
            if _shape(emb) != (b, o.text_embed_dim):
                raise ValueError(f"batch[{TASK_EMBEDDING_KEY!r}]: shape {_shape(emb)}; expected "
                                 f"({b}, {o.text_embed_dim}) (model.obs.text_embed_dim)")
            obs["text_embedding"] = self._asarray(emb, np.float32)
        return obs

    def model_observation(self, batch: dict) -> dict:
        """`observation(batch)` with the instruction's tokens replaced by its features ("text_features"),
        encoded once per distinct batch of instructions: the task string is fixed for an episode, so the
        text transformer runs on the first chunk only (what the JAX closed loop does as well)."""
        obs = self.observation(batch)
        if "text_tokens" not in obs:
            return obs
        tokens = obs.pop("text_tokens")
        key = (_shape(tokens), to_numpy(tokens).tobytes())
        features = self._text_cache.get(key)
        if features is None:
            if len(self._text_cache) >= TEXT_CACHE_SIZE:
                self._text_cache.pop(next(iter(self._text_cache)))  # the oldest instruction
            features = self._text_cache[key] = self._encode_text(tokens)
        return obs | {"text_features": features}

    # ---- support set ----
    def support_from_demos(self, demos) -> tuple[dict, str]:
        """List of K demonstrations (module docstring) -> (padded normalised support, instruction)."""
        m = self.cfg.model
        if not isinstance(demos, (list, tuple)) or not demos:
            raise ValueError(f"demos: expected a list of 1..{m.max_shots} demonstrations (dicts), got "
                             f"{type(demos).__name__}{' (empty)' if isinstance(demos, (list, tuple)) else ''}")
        keys = [STATE_KEY, ACTION_KEY] + [k for k in self.input_keys if k != STATE_KEY]
        st = self._stats_np
        parsed, tasks = [], set()
        for i, demo in enumerate(demos):
            self._check_keys(demo, keys, f"demos[{i}]")
            state, actions = to_numpy(demo[STATE_KEY]), to_numpy(demo[ACTION_KEY])
            for key, x, dim in ((STATE_KEY, state, m.obs.state_dim), (ACTION_KEY, actions, m.action_dim)):
                if x.ndim != 2 or x.shape[1] != dim:
                    raise ValueError(f"demos[{i}][{key!r}]: shape {x.shape}; expected (T, {dim})")
                if not np.all(np.isfinite(x)):
                    raise ValueError(f"demos[{i}][{key!r}]: contains NaN or inf; expected finite numbers")
            d = {"state": (state.astype(np.float32) - st["state_mean"]) / st["state_std"],
                 "actions": (actions.astype(np.float32) - st["action_mean"]) / st["action_std"]}
            if m.obs.use_image:
                key = image_key(self.camera)
                d["image"] = _demo_image(to_numpy(demo[key]), len(state), m.obs.image_size, f"demos[{i}][{key!r}]")
            parsed.append(d)
            if m.obs.text_mode == "bytes":
                if not isinstance(demo[TASK_KEY], str):
                    raise ValueError(f"demos[{i}][{TASK_KEY!r}]: expected the task instruction (a str)")
                tasks.add(demo[TASK_KEY])
        if len(tasks) > 1:
            raise ValueError(f"demos: one support set is one task, got instructions {sorted(tasks)}")
        instruction = tasks.pop() if tasks else ""
        text = {}
        if m.obs.text_mode == "bytes":
            text["text_tokens"] = tokenize(instruction, m.obs.text_max_len)
        elif m.obs.text_mode == "embedding":
            emb = to_numpy(demos[0][TASK_EMBEDDING_KEY]).astype(np.float32)
            if emb.shape != (m.obs.text_embed_dim,):
                raise ValueError(f"demos[0][{TASK_EMBEDDING_KEY!r}]: shape {emb.shape}; expected "
                                 f"({m.obs.text_embed_dim},) (model.obs.text_embed_dim)")
            text["text_embedding"] = emb
        return pad_support(self.cfg, parsed, text), instruction

    def set_support(self, demos) -> None:
        """Encode one task's K demonstrations once (prototypes, prior, K/V); clears the action queue."""
        if not self.cfg.model.uses_support:
            raise ValueError(f"set_support: config {self.cfg.name!r} (model.context='none') uses no support set")
        support, instruction = self.support_from_demos(demos)
        self._cache = self._encode_support(support)
        self.support_task, self._shots = instruction, len(demos)
        self.reset()

    @property
    def support_cache(self) -> dict:
        """The encoded support set in the policy's array type (prior, prototypes, velocity context)."""
        self._require_cache("support_cache")
        return self._cache

    @property
    def stats(self) -> dict:
        """Normalisation statistics in the policy's array type: state_mean/std (d_q,), action_mean/std (d_a,)."""
        return self._stats

    def support_tensors(self) -> dict[str, np.ndarray]:
        """The current support cache as named numpy arrays (export_format.cache_to_tensors)."""
        self._require_cache("support_tensors")
        return fmt.cache_to_tensors(self._cache_to_numpy(self._cache))

    def save_prototypes(self, path: str | Path) -> None:
        """Write the current support cache (prototypes, prior, K/V) to a safetensors file."""
        if not self.cfg.model.uses_support or self.support_task is None:
            raise ValueError("save_prototypes: no support set encoded; call set_support(demos) first")
        meta = fmt.support_metadata(self.cfg.name, self.weights_fingerprint(), self.support_task, self._shots)
        safetensors_io.save_file(path, self.support_tensors(), meta)

    def load_prototypes(self, path: str | Path) -> None:
        """Use a support cache written by save_prototypes / `tpflow-jax export --support`; clears the queue."""
        tensors, meta = safetensors_io.load_file(path)
        fmt.check_support_metadata(meta, self.weights_fingerprint(), str(path))
        self._cache = fmt.cache_from_tensors(tensors, self._cache_from_numpy)
        self.support_task, self._shots = meta["task"], int(meta["shots"])
        self.reset()

    def _require_cache(self, what: str) -> None:
        if self._cache is None:
            raise ValueError(f"{what}: no support set; call set_support(demos) or load_prototypes(file) first "
                             f"(config {self.cfg.name!r} conditions on demonstrations)")

    # ---- actions ----
    def predict_action_chunk(self, batch: dict, noise=None):
        """batch (B queries) -> actions (B, H, d_a) in the training data's units.

        noise: optional eps (B, H, d_a) of x_0 = mu + sigma * eps (identical noise gives identical chunks)."""
        self._require_cache("predict_action_chunk")
        obs = self.model_observation(batch)
        if noise is not None:
            m, b = self.cfg.model, _shape(batch[STATE_KEY])[0]
            if _shape(noise) != (b, m.horizon, m.action_dim):
                raise ValueError(f"noise: shape {_shape(noise)}; expected {(b, m.horizon, m.action_dim)} (B, H, d_a)")
            noise = self._asarray(noise, np.float32)
        actions = self._sample(obs, noise)
        return actions * self._stats["action_std"] + self._stats["action_mean"]

    def select_action(self, batch: dict, noise=None):
        """(B, d_a): the next action of the queue, refilled with the first n_action_steps of a new chunk
        (sampled with `noise` (B, H, d_a) when given; ignored while the queue holds actions)."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch, noise)
            self._queue.extend(chunk[:, t] for t in range(self.n_action_steps))
        return self._queue.popleft()

    def warmup(self, batch: dict, calls: int = 3) -> None:
        """Sample `calls` chunks of `batch` with zero noise and drop them, so that compiling (and
        recording CUDA graphs, which torch's reduce-overhead mode does on the second or third call) is
        over before a control loop starts. The action queue and the noise generator are left as they were."""
        m, b = self.cfg.model, _shape(batch[STATE_KEY])[0]
        zeros = np.zeros((b, m.horizon, m.action_dim), np.float32)
        for _ in range(calls):
            self.predict_action_chunk(batch, zeros)

    def reset(self) -> None:
        """Forget queued actions (call at the start of every episode)."""
        self._queue.clear()

    @property
    def queued_actions(self) -> int:
        """Actions left in the queue; the next select_action computes a new chunk when this is 0."""
        return len(self._queue)

    # ---- fake inputs of this policy's shapes, in its input units ----
    def fake_batch(self, n: int, seed: int = 0) -> dict:
        obs = self.cfg.fake_obs(n, seed=seed)
        st = self._stats_np
        batch = {STATE_KEY: obs["state"] * st["state_std"] + st["state_mean"]}
        if "image" in obs:
            batch[image_key(self.camera)] = obs["image"]
        if "text_tokens" in obs:
            batch[TASK_KEY] = [FAKE_INSTRUCTION] * n
        if "text_embedding" in obs:
            batch[TASK_EMBEDDING_KEY] = obs["text_embedding"]
        return batch

    def fake_support(self, k: int, seed: int = 0) -> list[dict]:
        sup = self.cfg.fake_support(k, seed=seed)
        st = self._stats_np
        demos = []
        for i in range(k):
            n = int(sup["lengths"][i])
            d = {STATE_KEY: sup["state"][i, :n] * st["state_std"] + st["state_mean"],
                 ACTION_KEY: sup["actions"][i, :n] * st["action_std"] + st["action_mean"], TASK_KEY: FAKE_INSTRUCTION}
            if "image" in sup:
                d[image_key(self.camera)] = sup["image"][i, :n]
            if "text_embedding" in sup:
                d[TASK_EMBEDDING_KEY] = sup["text_embedding"]
            demos.append(d)
        return demos


def _demo_image(x: np.ndarray, t: int, s: int, where: str) -> np.ndarray:
    if x.shape == (t, s, s, 3):
        return x
    if x.shape == (t, 3, s, s):
        return x.transpose(0, 2, 3, 1).astype(np.float32) * 255.0
    raise ValueError(f"{where}: shape {x.shape}; expected ({t}, {s}, {s}, 3) uint8 or ({t}, 3, {s}, {s}) float in "
                     f"[0, 1] (T frames, model.obs.image_size={s})")
