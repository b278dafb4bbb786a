"""Toy reaching family: dynamics, determinism, expert quality, splits and closed-loop rollouts."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import toy

N_PER_TASK = 256


@pytest.fixture(scope="module")
def all_tasks_batch():
    return toy.stack_tasks(np.repeat(toy.TASK_NAMES, N_PER_TASK))


def _per_task(x):
    return np.asarray(x).reshape(len(toy.TASK_NAMES), -1).mean(axis=1)


reset, step, observe = jax.jit(toy.reset), jax.jit(toy.step), jax.jit(toy.observe)


def test_reset_step_shapes_and_finite():
    s = reset(jax.random.PRNGKey(0), toy.get_task("blue_135"))
    obs = observe(s)
    assert obs.shape == (toy.OBS_DIM,) and obs.dtype == jnp.float32
    assert float(obs[10]) == 0.0
    np.testing.assert_allclose(obs[2:10], (np.asarray(s.targets) - np.asarray(s.pos)).reshape(-1), atol=1e-6)
    s2 = step(s, jnp.array([0.5, -0.5]))
    assert s2.pos.shape == (2,) and int(s2.t) == 1
    np.testing.assert_allclose(s2.pos - s.pos, [0.5 * toy.GAIN, -0.5 * toy.GAIN], atol=1e-6)
    assert np.all(np.isfinite(observe(s2)))
    sep = np.linalg.norm(s.targets[:, None] - s.targets[None], axis=-1) + 10 * np.eye(4)
    assert sep.min() >= toy.TARGET_MIN_SEP
    assert np.linalg.norm(s.targets - s.pos, axis=-1).min() >= toy.START_MIN_DIST


def test_expert_and_language_only_success(all_tasks_batch):
    n = len(toy.TASK_NAMES) * N_PER_TASK
    full = toy.rollout_expert(jax.random.PRNGKey(0), all_tasks_batch, num_demos=n)
    lang = toy.rollout_expert(jax.random.PRNGKey(0), all_tasks_batch, num_demos=n, language_only=True)
    sr_full, sr_lang = _per_task(full["success"]), _per_task(lang["success"])
    print("\ntask        expert  language-only")
    for name, a, b in zip(toy.TASK_NAMES, sr_full, sr_lang):
        print(f"{name:<11} {a:6.3f}  {b:6.3f}")
    print(f"{'mean':<11} {sr_full.mean():6.3f}  {sr_lang.mean():6.3f}")
    assert sr_full.min() >= 0.95
    assert sr_lang.mean() < 0.4
    assert float(np.abs(full["actions"]).max()) <= 1.0
    assert float(np.mean(np.abs(full["actions"]) > 0.95)) < 0.01  # the expert barely saturates
    assert float(np.max(full["final_dist"])) < toy.FINAL_RADIUS


def _zero_policy(obs, rng):
    return jnp.zeros((obs.shape[0], 16, 2))


def _expert_chunk_policy(tasks):
    """The nominal expert as a chunk policy: simulate it open loop for 16 steps from each obs."""

    def one(obs, task):
        s = toy.reset(jax.random.PRNGKey(0), task).replace(
            pos=obs[:2], targets=obs[:2] + obs[2:10].reshape(4, 2), t=jnp.round(obs[10] * toy.T).astype(jnp.int32)
        )

        def body(s, _):
            a = toy.expert_action(s, task, jax.random.PRNGKey(0), toy.NOMINAL_STYLE)
            return toy.step(s, a), a

        return jax.lax.scan(body, s, None, length=16)[1]

    return lambda obs, rng: jax.vmap(one)(obs, tasks)


def test_rollout_policy_zero_and_expert():
    names = np.repeat(toy.TASK_NAMES, 8)
    tasks = toy.stack_tasks(names)
    n = len(names)
    for policy, expect in ((_zero_policy, "fail"), (_expert_chunk_policy(tasks), "succeed")):
        out = jax.jit(lambda k: toy.rollout_policy(policy, k, tasks, n))(jax.random.PRNGKey(1))
        assert out["actions"].shape == (n, toy.T, 2)
        assert out["chunks"].shape == (n, toy.T // 8, 16, 2)
        assert out["success"].shape == out["final_dist"].shape == (n,)
        if expect == "fail":
            assert not np.any(out["success"])
            assert np.all(out["final_dist"] >= toy.START_MIN_DIST - 1e-6)
        else:
            sr = _per_task(out["success"])
            print(f"\nclosed-loop expert chunk policy SR: mean {sr.mean():.3f}, min {sr.min():.3f}")
            assert sr.mean() >= 0.95
            np.testing.assert_allclose(out["actions"][:, :8], out["chunks"][:, 0, :8], atol=1e-6)


def test_rollout_policy_validates():
    task = toy.get_task("red_000")
    with pytest.raises(ValueError, match="exec_steps"):
        toy.rollout_policy(_zero_policy, jax.random.PRNGKey(0), task, 2, horizon=16, exec_steps=17)
    with pytest.raises(ValueError, match="policy_chunk_fn output"):
        jax.jit(lambda k: toy.rollout_policy(lambda o, r: jnp.zeros((2, 8, 2)), k, task, 2))(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="task: expected scalar fields or a leading axis of 3"):
        toy.rollout_expert(jax.random.PRNGKey(0), toy.stack_tasks(["red_000", "red_045"]), num_demos=3)
    with pytest.raises(ValueError, match="number of episodes"):
        toy.rollout_expert(jax.random.PRNGKey(0), task, num_demos=0)


def test_nan_actions_counted_and_clipped():
    s = reset(jax.random.PRNGKey(3), toy.get_task("green_090"))
    s1 = step(s, jnp.array([jnp.nan, 5.0]))
    np.testing.assert_allclose(s1.pos - s.pos, [0.0, toy.GAIN], atol=1e-6)
    assert int(s1.nan_actions) == 1
    s2 = step(s1, jnp.array([-jnp.inf, -3.0]))
    np.testing.assert_allclose(s2.pos - s1.pos, [0.0, -toy.GAIN], atol=1e-6)
    assert int(s2.nan_actions) == 2 and np.all(np.isfinite(observe(s2)))


def test_step_after_done_is_noop():
    s = reset(jax.random.PRNGKey(4), toy.get_task("red_000"))
    for _ in range(toy.T):
        s = step(s, jnp.zeros(2))
    assert bool(s.done) and int(s.t) == toy.T and not bool(toy.success(s))
    s2 = step(s, jnp.ones(2))
    np.testing.assert_array_equal(s2.pos, s.pos)
    assert int(s2.t) == toy.T


def test_task_names_and_errors():
    with pytest.raises(ValueError, match="red_045"):
        toy.get_task("red_45")
    with pytest.raises(ValueError, match="close matches"):
        toy.instruction("purple_000")
    with pytest.raises(ValueError, match="split"):
        toy.task_names("train")
    t = toy.get_task("yellow_315")
    assert int(t.goal_index) == 3 and np.isclose(float(t.theta), np.deg2rad(315))
    assert toy.instruction("blue_090") == toy.instruction("blue_270") == "reach the blue target"


def test_splits():
    src, tgt, every = toy.task_names("source"), toy.task_names("target"), toy.task_names("all")
    assert len(src) == 24 and len(tgt) == 8 and len(every) == 32
    assert not set(src) & set(tgt) and set(src) | set(tgt) == set(every)
    angles = lambda names: [n.split("_")[1] for n in names]
    colours = lambda names: [n.split("_")[0] for n in names]
    assert sorted(angles(tgt)) == sorted(set(angles(every)))  # one per angle
    assert all(colours(tgt).count(c) == 2 for c in toy.COLOURS)
    assert set(angles(src)) == set(angles(every)) and set(colours(src)) == set(toy.COLOURS)


def test_make_toy_dataset_shapes_and_determinism():
    data = toy.make_toy_dataset(seed=0, split="target", demos_per_task=3)
    again = toy.make_toy_dataset(seed=0, split="target", demos_per_task=3)
    other = toy.make_toy_dataset(seed=1, split="target", demos_per_task=3)
    assert sorted(data) == sorted(toy.task_names("target"))
    d = data["green_000"]
    assert d["state"].shape == (3, toy.T, 11) and d["state"].dtype == np.float32
    assert d["actions"].shape == (3, toy.T, 2) and d["actions"].dtype == np.float32
    assert d["lengths"].dtype == np.int32 and np.all(d["lengths"] == toy.T)
    assert d["instruction"] == "reach the green target"
    for name in data:
        np.testing.assert_array_equal(data[name]["state"], again[name]["state"])
        np.testing.assert_array_equal(data[name]["actions"], again[name]["actions"])
        assert not np.allclose(data[name]["state"], other[name]["state"])
    assert not np.allclose(d["actions"][0], d["actions"][1])  # demos differ
    with pytest.raises(ValueError, match="demos_per_task"):
        toy.make_toy_dataset(seed=0, split="target", demos_per_task=0)


def test_demo_source_rejects_dimension_mismatch():
    from configs import get_config
    from tpflow_jax.data.sources import DemoSource

    cfg = get_config("toy_tpflow", ["model.obs.state_dim=10"])
    data = toy.make_toy_dataset(0, "source", 13)
    with pytest.raises(ValueError, match=r"demo state has dimension 11.*model.obs.state_dim=10"):
        DemoSource(cfg, data)
