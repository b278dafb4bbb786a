"""Auto-reset for long batched runs: a finished episode continues as a fresh one inside `step`.

`AutoReset(env, pool=P)` wraps any environment with pure `reset(rng, task)` / `step(state, action)`
returning `envs.sim.State` (batch with vmap as usual). `reset` draws P initial states per episode
slot (P independent keys: layouts, randomisation, arm start) and keeps them in
`info["reset_pool"]`; when an episode is done, `step` swaps in the slot's next pooled state
(cycling, so slot i runs its P starts in turn). The pool exists because composing `reset` (MJX
`make_data` + `forward`) into the jitted step made XLA's CPU executable hang (seen with
jax 0.10.2; most likely the batched-LAPACK deadlock of envs/cpu_mjx.py, which a reset running
its Newton solve beside the step's makes likely); selecting a stored state is a plain `where`.
On a CPU, run MJX auto-reset programs on one core (envs/cpu_mjx.py); the GPU is their place.

The step that finishes an episode returns the terminal `reward`, `done` (True) and `metrics`
(success, fault, ...) with the *new* episode's `data`, `obs` and `info`, as mujoco_playground's
and brax's wrappers do. `info["episodes"]` counts finished episodes of the slot.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.sim import State

POOL_KEY = "reset_pool"


def _select(flag, new, old):
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, old)


class AutoReset:
    """`env` with auto-reset from a pool of `pool` pre-drawn initial states per slot."""

    def __init__(self, env, pool: int = 1):
        if not isinstance(pool, int) or pool < 1:
            raise ValueError(f"AutoReset.pool: expected an integer >= 1, got {pool!r}")
        self.env = env
        self.pool = pool

    def __getattr__(self, name):  # config, action_dim, ... of the wrapped env
        return getattr(self.env, name)

    def reset(self, rng: jax.Array, task) -> State:
        """Episode 0 of this slot; the pool holds starts 0..P-1 (start 0 is the returned state)."""
        starts = jax.vmap(lambda k: self.env.reset(k, task))(jax.random.split(rng, self.pool))
        first = jax.tree.map(lambda x: x[0], starts)
        pool = (starts.data, starts.obs, starts.info)
        return first.replace(info=first.info | {POOL_KEY: pool, "pool_index": jnp.zeros((), jnp.int32),
                                                "episodes": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        """One control step; a finished episode is replaced by the slot's next pooled start."""
        pool = state.info[POOL_KEY]
        keep = {k: state.info[k] for k in (POOL_KEY, "pool_index", "episodes")}
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in keep})
        nxt = self.env.step(inner, action)
        index = (keep["pool_index"] + 1) % self.pool
        data, obs, info = jax.tree.map(lambda x: x[index], pool)
        done = nxt.done
        merged = State(data=_select(done, data, nxt.data), obs=_select(done, obs, nxt.obs),
                       reward=nxt.reward, done=done, metrics=nxt.metrics, info=_select(done, info, nxt.info))
        return merged.replace(info=merged.info | {
            POOL_KEY: pool, "pool_index": jnp.where(done, index, keep["pool_index"]),
            "episodes": keep["episodes"] + done.astype(jnp.int32)})
