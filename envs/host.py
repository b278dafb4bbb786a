"""CPU backend: the same environment stepped by MuJoCo's C engine instead of MJX.

MJX on a CPU runs this scene at ~3 ms per physics step per episode; the C engine is ~100x faster,
so demonstrations, expert checks and tests on CPU use this backend. Everything but the physics
is the jitted JAX code of envs/sim.py (`initial_qpos`, `prepare_step`, `finish_step`, the
observation and the predicates), so the two backends differ only in MuJoCo vs MJX dynamics.
Unlike `SO101Env.step` this is stateful (it owns one `mujoco.MjData` per episode) and not jittable.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.sim import SO101Env, State


@struct.dataclass
class HostData:
    """The fields of mujoco.MjData that the environment reads, for a batch (B, ...)."""

    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array
    xpos: jax.Array
    xquat: jax.Array
    site_xpos: jax.Array
    site_xmat: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array
    geom_xpos: jax.Array
    geom_xmat: jax.Array
    cam_xpos: jax.Array
    cam_xmat: jax.Array
    penetration: jax.Array
    unstable: jax.Array


_FIELDS = [f.name for f in HostData.__dataclass_fields__.values() if f.name not in ("penetration", "unstable")]
_BAD = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                         mujoco.mjtWarning.mjWARN_BADQACC)]


class HostEnv:
    """A batch of `batch` episodes of `env` on the C engine: `reset(keys, tasks)`, `step(state, actions)`."""

    def __init__(self, env: SO101Env, batch: int):
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch: expected an int >= 1, got {batch!r}")
        self.env, self.batch = env, batch
        self.model = env.scene.compile()  # own copy: fields change per episode
        self.datas = [mujoco.MjData(self.model) for _ in range(batch)]
        self._size0 = self.model.geom_size.copy()
        self._fric0 = self.model.pair_friction.copy()
        fns = env.batched  # jitted once per environment, shared by every HostEnv of it
        self._init, self._start, self._prepare, self._finish = fns["spawn"], fns["start"], fns["prepare"], fns["finish"]

    def _view(self) -> HostData:
        arrays = {k: np.stack([np.asarray(getattr(d, k), np.float32) for d in self.datas]) for k in _FIELDS}
        pen = [max(0.0, -float(d.contact.dist[: d.ncon].min())) if d.ncon else 0.0 for d in self.datas]
        # MuJoCo resets an episode whose state went non-finite and counts a warning: that is a fault
        unstable = [any(d.warning[w].number > 0 for w in _BAD) for d in self.datas]
        return HostData(**arrays, penetration=np.asarray(pen, np.float32), unstable=np.asarray(unstable))

    def _use_episode_model(self, dr, b: int) -> None:
        self.model.geom_size[:] = dr["geom_size"][b]
        self.model.pair_friction[:] = dr["pair_friction"][b]

    def reset(self, keys: jax.Array, tasks) -> State:
        """keys (B, 2) uint32, tasks: a Task with leading axis B."""
        qpos, mpos, mquat, dr, info_keys = jax.device_get(self._init(keys, tasks))
        for b, d in enumerate(self.datas):
            mujoco.mj_resetData(self.model, d)
            self._use_episode_model(dr, b)
            d.qpos[:] = qpos[b]
            d.ctrl[:] = qpos[b, :6]
            d.mocap_pos[:] = mpos[b]
            d.mocap_quat[:] = mquat[b]
            mujoco.mj_forward(self.model, d)
        return self._start(info_keys, tasks, jnp.asarray(qpos), dr, self._view())

    def step(self, state: State, actions, frozen=None) -> State:
        """actions (B, d_a); episodes with a fault, or where frozen (B,) bool is set (e.g. finished
        ones), are not stepped: their physics stays where it is."""
        q, info, kick = jax.device_get(self._prepare(state, jnp.asarray(actions, jnp.float32)))
        faulted = np.asarray(state.info["fault"]) > 0
        if frozen is not None:
            faulted = faulted | np.asarray(frozen, bool)
        dr = jax.device_get(state.info["dr"])
        for b, d in enumerate(self.datas):
            if faulted[b]:
                continue
            self._use_episode_model(dr, b)
            d.ctrl[:] = q[b]
            d.qvel[:] += kick[b]
            for _ in range(self.env.config.substeps):
                mujoco.mj_step(self.model, d)
        return self._finish(state, self._view(), info)

