"""The MJX path of the SO-101 simulator against the C engine, run by tests/test_env_mjx.py in a
subprocess with XLA's default optimisation (the test session's fast-compile flags leave MJX's
programs slow to run; see tests/helpers/common.py) on one CPU core (envs/cpu_mjx.py). Exits
non-zero on any failed check."""
from __future__ import annotations

from envs.cpu_mjx import pin_to_one_core

pin_to_one_core("the MJX check", strict=True)  # before jax starts: jaxlib 0.10's batched LAPACK can deadlock XLA's CPU pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs import tasks as T  # noqa: E402
from envs.host import HostEnv  # noqa: E402
from envs.precision import dot_precisions  # noqa: E402
from envs.scene import SCENE  # noqa: E402
from envs.sim import EnvConfig, SO101Env  # noqa: E402

NAMES = T.TASK_NAMES


def main() -> None:
    """One jitted MJX reset + step serves a batch mixing every task; it tracks the C engine."""
    env = SO101Env(EnvConfig())
    n = len(NAMES)
    tasks = T.stack_tasks(NAMES)
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    s_mjx = jax.block_until_ready(reset(keys, tasks))
    print("mjx reset done", flush=True)  # progress marks: a wedged attempt's output says where it stopped
    host = HostEnv(env, n)
    s_host = host.reset(keys, tasks)
    np.testing.assert_allclose(np.asarray(s_mjx.obs["state"]), np.asarray(s_host.obs["state"]), atol=1e-4)
    action = jnp.zeros((n, 7)).at[:, 2].set(-0.5).at[:, 6].set(0.4)
    s_mjx = jax.block_until_ready(step(s_mjx, action))
    print("mjx step done", flush=True)
    s_host = host.step(s_host, action)
    assert step._cache_size() == 1
    # every float32 dot of the step at full precision (envs/precision.py: no TF32 on GPUs)
    precisions = dot_precisions(step.lower(s_mjx, action).as_text())
    assert precisions and all(p in ("HIGH", "HIGHEST") for pair in precisions for p in pair), sorted(set(precisions))
    print(f"mjx step: {len(precisions)} dots, precisions {sorted(set(precisions))}", flush=True)
    assert (np.asarray(s_mjx.info["step"]) == 1).all()
    a, b = np.asarray(s_mjx.obs["state"]), np.asarray(s_host.obs["state"])
    assert np.isfinite(a).all() and (np.asarray(s_mjx.info["fault"]) == 0).all()
    assert (np.asarray(s_host.info["fault"]) == 0).all()
    np.testing.assert_allclose(a[:, :6], b[:, :6], atol=2e-2)  # joints [rad], gripper [0..1] after 0.1 s
    np.testing.assert_allclose(a[:, 6:9], b[:, 6:9], atol=5e-3)  # tool point [m]
    obj_mjx = np.asarray(s_mjx.data.xpos)[:, SCENE.obj_body]
    obj_host = np.asarray(s_host.data.xpos)[:, SCENE.obj_body]
    np.testing.assert_allclose(obj_mjx, obj_host, atol=3e-3)  # resting objects stay put in both
    # hinged parts (book cover, stapler arm) sit on their fixture in both engines
    hinge_mjx = np.asarray(s_mjx.data.xpos)[:, SCENE.hinge_body, :2]
    fix = np.asarray(s_mjx.data.mocap_pos)[:, SCENE.fix_mocap[SCENE.hinge_fixture], :2]
    np.testing.assert_allclose(hinge_mjx, np.asarray(s_host.data.xpos)[:, SCENE.hinge_body, :2], atol=3e-3)
    offset = SCENE.model.body_pos[SCENE.hinge_body, :2] - SCENE.fix_park[SCENE.hinge_fixture, :2]
    np.testing.assert_allclose(hinge_mjx - fix, np.broadcast_to(offset, hinge_mjx.shape), atol=3e-3)


if __name__ == "__main__":
    main()
    print("mjx check passed")
