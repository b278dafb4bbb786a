"""envs/autoreset.py on a tiny pure environment (the MJX scene is covered by tests/helpers/mjx_env_check.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.autoreset import AutoReset
from envs.sim import State


class CountingEnv:
    """data = (start value drawn at reset, steps taken); done after `task` steps."""

    def reset(self, rng, task):
        data = {"start": jax.random.uniform(rng), "t": jnp.zeros((), jnp.int32)}
        return State(data=data, obs={"state": data["start"][None]}, reward=jnp.zeros(()), done=jnp.zeros((), bool),
                     metrics={"success": jnp.zeros(())}, info={"task": task, "step": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        t = state.data["t"] + 1
        done = t >= state.info["task"]
        data = state.data | {"t": t}
        return State(data=data, obs={"state": data["start"][None] + t}, reward=done.astype(jnp.float32) * action,
                     done=done, metrics={"success": done.astype(jnp.float32)}, info=state.info | {"step": t})


def test_finished_slots_restart_from_their_pool_and_others_run_on():
    env = AutoReset(CountingEnv(), pool=2)
    horizons = jnp.array([2, 3, 100])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.jit(jax.vmap(env.reset))(keys, horizons)
    starts = np.asarray(state.info["reset_pool"][0]["start"])  # (3, pool)
    np.testing.assert_array_equal(np.asarray(state.data["start"]), starts[:, 0])
    assert len(np.unique(starts)) == 6  # independent draws
    step = jax.jit(jax.vmap(env.step))
    dones, rewards = [], []
    for _ in range(6):
        state = step(state, jnp.ones(3))
        dones.append(np.asarray(state.done))
        rewards.append(np.asarray(state.reward))
    dones = np.stack(dones)
    np.testing.assert_array_equal(dones[:, 0], [0, 1, 0, 1, 0, 1])
    np.testing.assert_array_equal(dones[:, 1], [0, 0, 1, 0, 0, 1])
    assert not dones[:, 2].any()
    np.testing.assert_array_equal(np.stack(rewards), dones.astype(np.float32))  # terminal reward is kept
    np.testing.assert_array_equal(np.asarray(state.info["episodes"]), [3, 2, 0])
    # slot 0 ran starts 0, 1, 0 and now runs 1 again; slot 1 ran 0, 1 and runs 0; slot 2 never reset
    np.testing.assert_array_equal(np.asarray(state.data["start"]), [starts[0, 1], starts[1, 0], starts[2, 0]])
    np.testing.assert_array_equal(np.asarray(state.data["t"]), [0, 0, 6])
    np.testing.assert_array_equal(np.asarray(state.info["step"]), [0, 0, 6])
    assert step._cache_size() == 1


def test_pool_size_is_checked():
    with pytest.raises(ValueError, match="AutoReset.pool"):
        AutoReset(CountingEnv(), pool=0)
