"""Subprocess for tests/test_multidevice.py: the shared state-only training on 8 host devices.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/helpers/multidevice_run.py WORKDIR

Trains the shared state-only tiny config (tests/helpers/common.py) data-parallel over the 8
devices, params replicated (WORKDIR/eight) and fsdp-sharded (WORKDIR/fsdp), and prints one line
`RESULT <json>` with, per run: the logged steps and losses, the mesh size, a SHA-256 digest of the
final params, and its latest checkpoint restored on device 0 of this process (devices used, step,
max |difference| to the state in memory); and the evaluation's closed loop split over the 8
devices against the same loop on one (sharded_rollout). The 1-device reference is the test session's own run
of the same config (the `state_run8` fixture), which the test compares with these runs and with
their checkpoints restored in its 1-device process.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

if "--xla_force_host_platform_device_count=8" not in os.environ.get("XLA_FLAGS", ""):
    raise SystemExit("set XLA_FLAGS=--xla_force_host_platform_device_count=8 before starting this script")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from tests.helpers.common import state_cfg  # noqa: E402
from tpflow_jax.checkpoint import load_trained, tree_digest  # noqa: E402
from tpflow_jax.train import train  # noqa: E402

RUNS = {"eight": [], "fsdp": ["train.param_sharding=fsdp", "train.flat_update=false"]}
ROLLOUT_EPISODES, ROLLOUT_HORIZON = 16, 12


class ReachEnv:
    """A pure toy environment for the sharded closed loop: the first 7 state entries move by 0.05 x
    tanh(action); success once they are within 0.4 of the origin; done on success or after `task`
    steps. Cheap to compile, so the test pays for the policy and the loop, not for physics."""

    def reset(self, rng, task):
        from envs.sim import State

        x = jax.random.uniform(rng, (10,), minval=-0.3, maxval=0.3)
        info = {"task": task, "step": jax.numpy.zeros((), jax.numpy.int32), "success": jax.numpy.zeros((), bool),
                "success_step": jax.numpy.full((), -1, jax.numpy.int32), "fault": jax.numpy.zeros((), jax.numpy.int32)}
        return State(data=x, obs={"state": x}, reward=jax.numpy.zeros(()), done=jax.numpy.zeros((), bool),
                     metrics={}, info=info)

    def step(self, state, action):
        jnp = jax.numpy
        x = state.data.at[:7].add(0.05 * jnp.tanh(action))
        t = state.info["step"] + 1
        hit = jnp.linalg.norm(x[:7]) < 0.4
        success = state.info["success"] | hit
        info = state.info | {"step": t, "success": success,
                             "success_step": jnp.where(hit & ~state.info["success"], t, state.info["success_step"])}
        return state.replace(data=x, obs={"state": x}, done=success | (t >= state.info["task"]), info=info)


def sharded_rollout() -> dict:
    """The evaluation's closed loop (tpflow_jax.eval.loop.make_mjx_rollout) with the shared tiny
    config's policy (random weights, two support sets) on ReachEnv, on device 0 and split over all
    8 devices: max |difference| of the records and the devices the outputs live on."""
    from tpflow_jax.eval import loop
    from tpflow_jax.model import api

    cfg = state_cfg()
    m = cfg.model
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    support = jax.tree.map(lambda *x: np.stack(x), cfg.fake_support(2, seed=0), cfg.fake_support(2, seed=1))
    caches = api.encode_support(cfg, params, support)
    stats = {"state_mean": np.zeros(m.obs.state_dim, np.float32), "state_std": np.ones(m.obs.state_dim, np.float32),
             "action_mean": np.zeros(m.action_dim, np.float32), "action_std": np.ones(m.action_dim, np.float32)}
    policy = loop.make_policy(cfg, stats)
    b = ROLLOUT_EPISODES
    keys = jax.random.split(jax.random.PRNGKey(1), 2 * b)
    text = cfg.fake_obs(b)["text_tokens"] if m.obs.text_mode == "bytes" else np.zeros((b, 1), np.float32)
    batch = {"keys": keys[:b], "noise_keys": keys[b:], "set_index": np.arange(b, dtype=np.int32) % 2,
             "text": np.asarray(text), "tasks": np.full(b, ROLLOUT_HORIZON, np.int32)}
    out = {}
    for name, devices in (("one", 1), ("eight", jax.local_device_count())):
        run = loop.make_mjx_rollout(ReachEnv(), policy, cfg, ROLLOUT_HORIZON, cfg.eval.exec_steps, devices)
        rec = run(params, caches, jax.tree.map(jax.numpy.asarray, batch))
        out[f"rollout_devices_{name}"] = len(rec["actions"].sharding.device_set)
        out[name] = jax.device_get(rec)
    out["rollout_max_diff"] = {k: float(np.max(np.abs(np.asarray(out["one"][k], np.float64) -
                                                     np.asarray(out["eight"][k], np.float64))))
                               for k in out["one"]}
    out["rollout_successes"] = int(np.sum(out["one"]["success"]))
    del out["one"], out["eight"]
    return out


def max_diff(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(la, lb))


def main(root: Path) -> dict:
    out: dict = {"num_devices": jax.device_count()}
    for name, extra in RUNS.items():
        state, history = train(state_cfg(*extra), root / name, progress=False)
        leaves = jax.tree.leaves(state.params)
        out[f"losses_{name}"] = [h["loss"] for h in history]
        out[f"steps_{name}"] = [h["step"] for h in history]
        out[f"mesh_size_{name}"] = len(leaves[0].sharding.device_set)
        out[f"sharded_leaves_{name}"] = sum(1 for x in leaves if x.sharding.shard_shape(x.shape) != x.shape)
        out[f"num_param_leaves_{name}"] = len(leaves)
        out[f"digest_{name}"] = tree_digest(state.params)
        _, params, _, step = load_trained(root / name)
        out[f"restored_{name}_step"] = step
        out[f"restored_{name}_devices"] = sorted({d.id for x in jax.tree.leaves(params) for d in x.sharding.device_set})
        out[f"restored_{name}_vs_saved"] = max_diff(jax.device_get(params), jax.device_get(state.params))
    return out | sharded_rollout()


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(Path(sys.argv[1]))), flush=True)
