"""Expert rollouts on either backend: MJX (one jitted `lax.scan`, GPU) or the C engine (CPU).

`rollout_expert` returns per-step records of a batch of episodes (tasks may be mixed):
{"state" (B, T, 10), "actions" (B, T, d_a), "phase" (B, T) int8, ["image" (B, T, S, S, 3) uint8],
"success" (B,) bool, "success_step" (B,) int32 (-1 if none), "lengths" (B,) int32 (steps until
success + a short hold, else T), "fault" (B,) int32, "hidden" (B, NUM_HIDDEN), "final_obj_pos"
(B, N_OBJ, 3)} with T the largest
max_steps of the batch. Episodes run for T steps; after success the expert keeps its last pose.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import expert
from envs.scene import SCENE
from envs.sim import EnvConfig, make_env, missing_from_scene

SETTLE_STEPS = 3  # frames kept after success so demonstrations end at rest


def _programs(tasks, language_only, guess_keys):
    """Per episode, the full program or (language_only) one of the task's guesses drawn uniformly."""
    pick = np.asarray(jax.vmap(lambda k, n: jax.random.randint(k, (), 0, n))(guess_keys, tasks.num_guesses))
    guess = jax.tree.map(lambda g: np.take_along_axis(np.asarray(g), _expand(pick, np.asarray(g)[:, :1]), 1)[:, 0],
                         tasks.guesses)
    return jax.tree.map(lambda a, b: np.where(_expand(language_only, a), b, a), tasks.program, guess)


def _expand(flag, like):
    flag = np.asarray(flag)
    return flag.reshape(flag.shape + (1,) * (np.ndim(like) - flag.ndim))


def _lengths(success_step, horizon):
    return np.where(success_step >= 0, np.minimum(success_step + SETTLE_STEPS, horizon), horizon).astype(np.int32)


def _records(obs, actions, phases, final, horizon) -> dict:
    out = {"state": obs["state"], "actions": actions, "phase": phases.astype(np.int8),
           "success": np.asarray(final.info["success"]), "success_step": np.asarray(final.info["success_step"]),
           "fault": np.asarray(final.info["fault"]), "hidden": np.asarray(final.info["task"].hidden),
           "final_obj_pos": np.asarray(final.data.xpos)[:, SCENE.obj_body]}
    if "image" in obs:
        out["image"] = obs["image"]
    out["lengths"] = _lengths(out["success_step"], horizon)
    return out


def rollout_expert(config: EnvConfig, tasks, key, *, language_only=False, backend: str = "host",
                   style: bool = True) -> dict:
    """Roll out the scripted expert on a batch of tasks (leading axis B). See the module docstring.

    key: one PRNG key for the batch, or (B, 2) keys, one per episode (an episode then does not
    depend on what else is in the batch). language_only: bool or (B,) bool: follow one of the
    task's language-only guesses, drawn per episode. backend: "host" (C MuJoCo, CPU) or "mjx"
    (jitted, for GPUs; compiled once per config, batch shape and horizon). style: per-episode
    speed and waypoint jitter.
    """
    if backend not in ("host", "mjx"):
        raise ValueError(f"backend: expected 'host' or 'mjx', got {backend!r}")
    env = make_env(config)
    b = int(np.shape(tasks.task_id)[0])
    missing = np.flatnonzero(np.asarray(missing_from_scene(tasks, env.scene)))
    if missing.size:
        raise ValueError(f"tasks: episode {int(missing[0])} (task id {int(np.asarray(tasks.task_id)[missing[0]])}) "
                         f"puts in play an object or fixture that EnvConfig.scene_tasks={config.scene_tasks} "
                         "leaves out of the scene")
    horizon = int(np.max(tasks.max_steps))
    keys = jnp.asarray(key)
    if keys.ndim == 1:
        keys = jax.random.split(keys, b)
    if keys.shape != (b, 2):
        raise ValueError(f"key: expected one key or ({b}, 2) keys, got shape {tuple(keys.shape)}")
    env_keys, exp_keys, guess_keys = (jax.vmap(lambda k, i=i: jax.random.fold_in(k, i))(keys) for i in range(3))
    programs = _programs(tasks, np.broadcast_to(np.asarray(language_only), (b,)), guess_keys)
    if backend == "mjx":
        final, obs, acts, phases = jax.device_get(_mjx_rollout(config, horizon, style)(env_keys, exp_keys, tasks,
                                                                                        programs))
        return _records(obs, acts, phases, final, horizon)
    from envs.host import HostEnv

    host = HostEnv(env, b)
    state = host.reset(env_keys, tasks)
    es = _expert_init(config, style)(exp_keys, state, programs)
    act = _expert_act(config)
    obs, acts, phases = [], [], []
    for _ in range(horizon):
        obs.append(jax.device_get(state.obs))
        a, es, ph = act(es, state, programs, tasks.target_obj)
        acts.append(np.asarray(a))
        phases.append(np.asarray(ph))
        state = host.step(state, a)
    obs = {k: np.stack([o[k] for o in obs], 1) for k in obs[0]}
    return _records(obs, np.stack(acts, 1), np.stack(phases, 1), jax.device_get(state), horizon)


@functools.lru_cache(maxsize=8)
def _expert_init(config: EnvConfig, style: bool):
    return jax.jit(jax.vmap(lambda k, s, p: expert.init(k, s, p, style, config.scene)))


@functools.lru_cache(maxsize=8)
def _expert_act(config: EnvConfig):
    return jax.jit(jax.vmap(lambda e, s, p, t: expert.act(e, s, p, t, config)))


@functools.lru_cache(maxsize=8)
def _mjx_rollout(config: EnvConfig, horizon: int, style: bool):
    """jit(vmap(episode)): reset, then `horizon` expert steps in one lax.scan."""
    env = make_env(config)

    def one(env_key, exp_key, task, program):
        state = env.reset(env_key, task)
        es = expert.init(exp_key, state, program, style, config.scene)

        def body(carry, _):
            state, es = carry
            a, es, ph = expert.act(es, state, program, task.target_obj, config)
            return (env.step(state, a), es), (state.obs, a, ph)

        (final, _), (obs, acts, phases) = jax.lax.scan(body, (state, es), None, length=horizon)
        return final, obs, acts, phases

    return jax.jit(jax.vmap(one))
