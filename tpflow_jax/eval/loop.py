"""The closed loop: observe -> encode -> sample a chunk -> execute its first n actions -> replan.

A batch of B query episodes (tasks may be mixed) rolls out with the frozen policy in the loop; each
episode conditions on one of the support caches (`set_index`, caches encoded once per support set).
The policy's starting noise is drawn per episode and replan from the episode's own key, so an
episode does not depend on what else is in its batch, nor on the backend's batching.

Backends: `mjx` runs reset, policy and physics in one jitted `lax.scan` over replans (GPU);
`host` steps MuJoCo's C engine (envs/host.py) in a Python loop over control steps around the jitted
policy (CPU) and stops when every episode is done.

Records (numpy) of a batch: "success" (B,) bool, "success_step" (B,) int32 (-1: none), "fault" (B,)
int32, "actions" (B, T, d_a) executed actions, "active" (B, T) bool (the step ran before the episode
ended), "chunks" (B, R, H, d_a) every predicted chunk, "chunk_active" (B, R) bool, "policy_s" (list
of wall seconds per batched policy call; host only) and, with `film`, "film": per control step the
filmed episodes' geometry for envs/render.py (host only). Actions are in the environment's units
(before its clipping).
"""
from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax import sharding as shd
from tpflow_jax.model import api
from tpflow_jax.sampling import sample_chunk

FILM_FIELDS = ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")


def instruction_features(cfg: Config, params, text: jax.Array) -> jax.Array:
    """The instruction of each episode encoded once: byte tokens (B, Lt) -> features (B, d), which the
    policy passes as obs["text_features"] at every replan (other text modes: `text` unchanged)."""
    if cfg.model.obs.text_mode != "bytes":
        return text
    return api.encode_text(cfg, params, {"text_tokens": text})


@functools.lru_cache(maxsize=8)
def instruction_encoder(cfg: Config):
    """jit(params, text tokens (B, Lt)) -> (B, d) of `instruction_features`, one per config."""
    return jax.jit(functools.partial(instruction_features, cfg))


def make_policy(cfg: Config, stats: dict, ode_steps: int | None = None):
    """Pure policy(params, caches, set_index (B,), obs, text (B, d), noise_keys (B, 2), r) -> (B, H, d_a).

    caches: encoded support sets with a leading set axis; obs: the environment's {"state" (B, d_q),
    ["image" (B, S, S, 3)]} in raw units; text: `instruction_features` of the episodes' instructions;
    r: the replan index (folded into each episode's noise key). Returns actions in the environment's units.
    """
    m = cfg.model
    s_mean, s_std = jnp.asarray(stats["state_mean"]), jnp.asarray(stats["state_std"])
    a_mean, a_std = jnp.asarray(stats["action_mean"]), jnp.asarray(stats["action_std"])

    def policy(params, caches, set_index, obs, text, noise_keys, r):
        cache = jax.tree.map(lambda x: x[set_index], caches)
        model_obs = {"state": (obs["state"] - s_mean) / s_std}
        if m.obs.use_image:
            model_obs["image"] = obs["image"]
        if m.obs.text_mode == "bytes":
            model_obs["text_features"] = text
        noise = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, r), (m.horizon, m.action_dim)))(noise_keys)
        chunk = sample_chunk(cfg, params, cache, model_obs, None, noise=noise, steps=ode_steps)
        return chunk * a_std + a_mean

    return policy


def num_replans(horizon: int, exec_steps: int) -> int:
    return -(-horizon // exec_steps)


def _empty_records(b: int, horizon: int, r: int, m) -> dict:
    return {"actions": np.zeros((b, horizon, m.action_dim), np.float32), "active": np.zeros((b, horizon), bool),
            "chunks": np.zeros((b, r, m.horizon, m.action_dim), np.float32), "chunk_active": np.zeros((b, r), bool)}


def rollout_host(host, policy_jit, params, caches, batch: dict, horizon: int, exec_steps: int, cfg: Config,
                 film: tuple[int, ...] = ()) -> dict:
    """One batch on the C engine. host: envs.host.HostEnv of batch size B; batch: {"keys" (B, 2),
    "tasks" (Task, leading B), "set_index" (B,), "text" (B, Lt), "noise_keys" (B, 2)}; film: rows
    whose geometry is recorded at every control step (initial state first)."""
    b = host.batch
    rec = _empty_records(b, horizon, num_replans(horizon, exec_steps), cfg.model)
    state = host.reset(batch["keys"], batch["tasks"])
    text = instruction_encoder(cfg)(params, batch["text"])
    done = np.zeros(b, bool)
    frames = [_film_rows(host, film)] if film else []
    policy_s, chunk = [], None
    for t in range(horizon):
        if t % exec_steps == 0:
            r = t // exec_steps
            start = time.perf_counter()
            chunk = np.asarray(policy_jit(params, caches, batch["set_index"], state.obs, text, batch["noise_keys"], r))
            policy_s.append(time.perf_counter() - start)
            rec["chunks"][:, r] = chunk
            rec["chunk_active"][:, r] = ~done
        action = chunk[:, t % exec_steps]
        rec["actions"][:, t] = action
        rec["active"][:, t] = ~done
        state = host.step(state, action, frozen=done)
        if film:
            frames.append(_film_rows(host, film))
        done = done | np.asarray(state.done)
        if done.all():
            break
    info = jax.device_get(state.info)
    out = rec | {"success": np.asarray(info["success"]), "success_step": np.asarray(info["success_step"]),
                 "fault": np.asarray(info["fault"]), "policy_s": policy_s}
    if film:
        out["film"] = {k: np.stack([f[k] for f in frames], 1) for k in frames[0]}  # (F, steps + 1, ...)
        out["film_dr"] = jax.tree.map(lambda x: np.asarray(x)[list(film)], info["dr"])
    return out


def _film_rows(host, rows) -> dict:
    view = host._view()
    return {k: np.asarray(getattr(view, k))[list(rows)] for k in FILM_FIELDS}


@functools.lru_cache(maxsize=4)
def host_env(env, batch: int):
    """One HostEnv per (environment, batch size), reused across batches (it owns B MjData)."""
    from envs.host import HostEnv

    return HostEnv(env, batch)


def make_mjx_rollout(env, policy, cfg: Config, horizon: int, exec_steps: int, devices: int = 1):
    """jit(params, caches, batch) -> records of one batch (see the module docstring), all on device.

    The whole episode is one lax.scan over num_replans(horizon, exec_steps) replans, each an inner
    scan over exec_steps control steps of vmap(env.step); compiled once per batch size. With
    devices > 1 the episodes are split over the first `devices` local devices along the batch axis
    (B a multiple of the device count), params and caches replicated: episodes are independent, so
    each device rolls out its own slice and the records equal the one-device run's.
    """
    r_total = num_replans(horizon, exec_steps)

    def run(params, caches, batch):
        state = jax.vmap(env.reset)(batch["keys"], batch["tasks"])
        text = instruction_features(cfg, params, batch["text"])
        b = batch["set_index"].shape[0]

        def replan(carry, r):
            state, done = carry
            chunk = policy(params, caches, batch["set_index"], state.obs, text, batch["noise_keys"], r)

            def control(c, i):
                st, dn = c
                t = r * exec_steps + i
                live = (t < horizon) & ~dn
                st = jax.vmap(env.step)(st, chunk[:, i])  # a finished episode's success stays latched
                return (st, dn | (live & st.done)), (chunk[:, i], live)

            (state, new_done), (acts, live) = jax.lax.scan(control, (state, done), jnp.arange(exec_steps))
            return (state, new_done), (chunk, ~done, acts, live)

        (final, _), (chunks, chunk_active, acts, live) = jax.lax.scan(
            replan, (state, jnp.zeros(b, bool)), jnp.arange(r_total))
        steps = r_total * exec_steps
        return {"success": final.info["success"], "success_step": final.info["success_step"],
                "fault": final.info["fault"], "chunks": jnp.moveaxis(chunks, 0, 1), "chunk_active": chunk_active.T,
                "actions": jnp.moveaxis(acts.reshape(steps, b, -1), 0, 1)[:, :horizon],
                "active": live.reshape(steps, b).T[:, :horizon]}

    if devices == 1:
        return jax.jit(run)
    mesh = shd.make_mesh(jax.local_devices()[:devices])
    return jax.jit(run, in_shardings=(shd.replicated(mesh), shd.replicated(mesh), shd.batch_sharding(mesh)),
                   out_shardings=shd.batch_sharding(mesh))
