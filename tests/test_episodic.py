"""Episodic sampler: shapes, disjoint support/query splits, padding, determinism, validation, normalizer."""
import numpy as np
import pytest

from tpflow_jax.data.episodic import EpisodicSampler, compute_normalizer, denormalize_actions, normalize_batch

LT, DQ, DA, H = 8, 5, 3, 4


def tokenize(text):
    ids = np.frombuffer(text.encode(), np.uint8)[:LT].astype(np.int32) + 1
    return np.pad(ids, (0, LT - ids.size))


def make_tasks(num_tasks=4, num_demos=9, t=12, image=False, seed=0):
    """Demo value encodes (task, demo, frame) so gathered slices can be traced back."""
    rng = np.random.default_rng(seed)
    tasks = {}
    for i in range(num_tasks):
        lengths = rng.integers(H, t + 1, num_demos).astype(np.int32)
        frame = np.arange(t)[None, :, None] < lengths[:, None, None]
        code = 1000 * i + 100 * np.arange(num_demos)[:, None, None] + np.arange(t)[None, :, None]
        d = {
            "state": (code + np.zeros(DQ)) * frame,
            "actions": (code + np.zeros(DA)) * frame,
            "lengths": lengths,
            "instruction": f"task {i}",
        }
        if image:
            pixels = ((code % 251) * frame).astype(np.uint8)[..., None, None]  # (N, T, 1, 1, 1)
            d["image"] = np.broadcast_to(pixels, (num_demos, t, 2, 2, 3)).copy()
        tasks[f"t{i}"] = d
    return tasks


def sampler(tasks=None, **kw):
    args = dict(num_tasks=3, queries_per_task=5, max_shots=4, horizon=H, tokenize=tokenize, seed=0)
    return EpisodicSampler(make_tasks() if tasks is None else tasks, **(args | kw))


def test_shapes_and_dtypes():
    tasks = make_tasks(t=12)
    tasks["t1"] = {**tasks["t1"], **{k: tasks["t1"][k][:, :10] for k in ("state", "actions")}}
    tasks["t1"]["lengths"] = np.minimum(tasks["t1"]["lengths"], 10)
    b = sampler(tasks).sample()
    for view in ("support_a", "support_b"):
        v = b[view]
        assert v["state"].shape == (3, 4, 12, DQ) and v["state"].dtype == np.float32
        assert v["actions"].shape == (3, 4, 12, DA) and v["actions"].dtype == np.float32
        assert v["lengths"].shape == (3, 4) and v["lengths"].dtype == np.int32
        assert v["text_tokens"].shape == (3, LT) and v["text_tokens"].dtype == np.int32
    q = b["query"]
    assert q["state"].shape == (3, 5, DQ) and q["actions"].shape == (3, 5, H, DA)
    assert q["text_tokens"].shape == (3, 5, LT) and q["text_tokens"].dtype == np.int32
    assert b["task_index"].shape == (3,) and b["task_index"].dtype == np.int32
    assert len(set(b["task_index"].tolist())) == 3
    for j, ti in enumerate(b["task_index"]):
        np.testing.assert_array_equal(q["text_tokens"][j, 0], tokenize(f"task {ti}"))


def test_disjoint_views_padding_and_query_windows():
    tasks = make_tasks()
    for d in tasks.values():  # garbage (finite) padding in the input must not leak into support views
        pad = np.arange(12)[None] >= d["lengths"][:, None]
        d["state"][pad], d["actions"][pad] = -5.0, -5.0
    s = sampler(tasks, num_tasks=4, queries_per_task=32)
    for _ in range(20):
        b = s.sample()
        for j, ti in enumerate(b["task_index"]):
            demos = tasks[f"t{ti}"]
            k = int((b["support_a"]["lengths"][j] > 0).sum())
            assert 1 <= k <= 4
            ids = {}
            for view in ("support_a", "support_b"):
                v = b[view]
                idx = (v["state"][j, :k, 0, 0] - 1000 * ti).astype(int) // 100
                ids[view] = set(idx.tolist())
                np.testing.assert_array_equal(v["lengths"][j, :k], demos["lengths"][idx])
                assert np.all(v["lengths"][j, k:] == 0)
                assert np.all(v["state"][j, k:] == 0) and np.all(v["actions"][j, k:] == 0)
                valid = (np.arange(12)[None] < demos["lengths"][idx][:, None])[..., None]
                np.testing.assert_array_equal(v["actions"][j, :k], demos["actions"][idx] * valid)
            codes = b["query"]["actions"][j, :, :, 0] - 1000 * ti  # (Q, H): 100 * demo + frame
            demo, start = codes[:, 0].astype(int) // 100, codes[:, 0].astype(int) % 100
            assert len(ids["support_a"]) == len(ids["support_b"]) == k
            assert not ids["support_a"] & ids["support_b"]
            assert not (ids["support_a"] | ids["support_b"]) & set(demo.tolist())
            # contiguous window from any frame; past the demo's end the last action repeats
            last = demos["lengths"][demo] - 1
            expected = np.minimum(start[:, None] + np.arange(H), last[:, None]) + 100 * demo[:, None]
            np.testing.assert_array_equal(codes, expected)
            assert np.all(start <= last)
            np.testing.assert_array_equal(b["query"]["state"][j, :, 0], codes[:, 0] + 1000 * ti)


def test_fixed_shots_and_images():
    s = sampler(make_tasks(image=True), shots=2)
    b = s.sample()
    assert np.all((b["support_a"]["lengths"] > 0).sum(1) == 2)
    assert b["support_a"]["image"].shape == (3, 4, 12, 2, 2, 3) and b["support_a"]["image"].dtype == np.uint8
    assert b["query"]["image"].shape == (3, 5, 2, 2, 3)
    assert np.all(b["support_a"]["image"][:, 2:] == 0)
    code = b["query"]["state"][..., 0] % 251
    np.testing.assert_array_equal(b["query"]["image"][..., 0, 0, 0], code.astype(np.uint8))


def test_determinism_and_resume():
    s1, s2 = sampler(seed=3), sampler(seed=3)
    for _ in range(3):
        x, y = s1.sample(), s2.sample()
    np.testing.assert_array_equal(x["support_a"]["state"], y["support_a"]["state"])
    np.testing.assert_array_equal(x["query"]["actions"], y["query"]["actions"])
    state = s1.state_dict()
    expected = [s1.sample() for _ in range(2)]
    resumed = sampler(seed=99)
    resumed.load_state_dict(state)
    for e in expected:
        got = resumed.sample()
        for part in ("support_a", "support_b", "query"):
            for key in e[part]:
                np.testing.assert_array_equal(e[part][key], got[part][key])
        np.testing.assert_array_equal(e["task_index"], got["task_index"])
    with pytest.raises(ValueError, match="state: expected a dict"):
        resumed.load_state_dict({"rng": 1})
    other = sampler(seed=4).sample()
    assert not np.array_equal(other["query"]["actions"], sampler(seed=3).sample()["query"]["actions"])


def _with(task_edit):
    tasks = make_tasks()
    task_edit(tasks["t2"])
    return tasks


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_tasks": 5}, "num_tasks=5"),
        ({"num_tasks": 0}, "num_tasks"),
        ({"queries_per_task": 0}, "queries_per_task"),
        ({"max_shots": 5}, "at least 2 \\* max_shots \\+ 1 = 11"),
        ({"horizon": 1.5}, "horizon"),
        ({"shots": 5}, "shots"),
        ({"seed": -1}, "seed"),
        ({"tokenize": lambda s: np.zeros(len(s), np.int32)}, "tokenize"),
    ],
)
def test_bad_arguments(kwargs, match):
    tasks = make_tasks()
    tasks["t3"]["instruction"] = "a much longer instruction"
    with pytest.raises(ValueError, match=match):
        sampler(tasks, **kwargs)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["lengths"].__setitem__(4, H - 1), "task 't2': demo 4 has length 3 < horizon 4"),
        (lambda d: d["lengths"].__setitem__(0, 13), "task 't2': demo 0 has length 13 > array length 12"),
        (lambda d: d["state"].__setitem__((1, 2, 0), np.nan), "task 't2': state contains NaN"),
        (lambda d: d["actions"].__setitem__((1, 2, 0), np.inf), "task 't2': actions contains NaN or inf"),
        (lambda d: d.pop("lengths"), "task 't2': missing field 'lengths'"),
        (lambda d: d.update(state=d["state"][..., 0]), "task 't2': expected state"),
        (lambda d: d.update(actions=d["actions"][:, :5]), "task 't2'.*disagree"),
        (lambda d: d.update(instruction=3), "task 't2': instruction"),
        (lambda d: d.update(lengths=d["lengths"].astype(float)), "task 't2': lengths expected an integer"),
        (lambda d: d.update(image=np.zeros((9, 12, 2, 2, 3), np.float32)), "task 't2': image"),
    ],
)
def test_bad_task_data(edit, match):
    with pytest.raises(ValueError, match=match):
        sampler(_with(edit))


def test_inconsistent_dims_across_tasks():
    tasks = _with(lambda d: d.update(actions=np.zeros((9, 12, DA + 1))))
    with pytest.raises(ValueError, match="actions: inconsistent"):
        sampler(tasks)
    tasks = _with(lambda d: d.update(state=np.zeros((9, 12, DQ + 1))))
    with pytest.raises(ValueError, match="state: inconsistent"):
        sampler(tasks)
    tasks = make_tasks(image=True)
    del tasks["t0"]["image"]
    with pytest.raises(ValueError, match="task 't0': has no image"):
        sampler(tasks)
    with pytest.raises(ValueError, match="tasks: expected a dict"):
        sampler([1, 2, 3])


def test_normalizer_roundtrip():
    tasks = make_tasks()
    stats = compute_normalizer(tasks)
    assert stats["state_mean"].shape == (DQ,) and stats["action_std"].shape == (DA,)
    valid = np.concatenate([t["actions"][np.arange(12)[None] < t["lengths"][:, None]] for t in tasks.values()])
    np.testing.assert_allclose(stats["action_mean"], valid.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["action_std"], valid.std(0), rtol=1e-5)
    const = {"a": {"state": np.ones((2, 5, DQ)), "actions": np.ones((2, 5, DA)), "lengths": np.array([5, 3])}}
    assert np.all(compute_normalizer(const)["state_std"] == np.float32(1e-3))
    b = sampler(tasks).sample()
    n = normalize_batch(b, stats)
    assert n is not b and n["query"] is not b["query"]
    np.testing.assert_allclose(
        n["query"]["actions"], (b["query"]["actions"] - stats["action_mean"]) / stats["action_std"], rtol=1e-5
    )
    np.testing.assert_allclose(denormalize_actions(n["query"]["actions"], stats), b["query"]["actions"], rtol=1e-4)
    valid = (np.arange(12) < b["support_a"]["lengths"][..., None])[..., None]
    expect = (b["support_a"]["state"] - stats["state_mean"]) / stats["state_std"] * valid
    np.testing.assert_allclose(n["support_a"]["state"], expect, rtol=1e-5, atol=1e-6)
    pad = np.arange(12) >= b["support_b"]["lengths"][..., None]
    assert np.all(n["support_b"]["actions"][pad] == 0)
    np.testing.assert_array_equal(n["task_index"], b["task_index"])
    with pytest.raises(ValueError, match="tasks: expected a non-empty dict"):
        compute_normalizer({})
