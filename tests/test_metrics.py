"""Metrics against hand-computed values, and bootstrap CI coverage."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpflow_jax import metrics


def test_smoothness_hand_computed():
    chunk = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [3.0, 1.0]])  # H = 4
    # second differences: (1,0)-2(0,0)... i=1: a2-2a1+a0 = (-1, 1); i=2: a3-2a2+a1 = (2, -1)
    assert np.isclose(metrics.smoothness(chunk), ((1 + 1) + (4 + 1)) / 2)
    line = np.stack([np.linspace(0, 1, 16), np.linspace(2, -1, 16)], axis=-1)
    assert np.isclose(metrics.smoothness(line), 0.0)
    batch = np.stack([chunk, 2 * chunk])  # (2, 4, 2): quadratic in scale
    np.testing.assert_allclose(metrics.smoothness(batch), [3.5, 14.0])
    jitted = jax.jit(metrics.smoothness)(jnp.asarray(batch))
    np.testing.assert_allclose(jitted, [3.5, 14.0], rtol=1e-6)


def test_action_magnitude_hand_computed():
    chunk = np.array([[3.0, 4.0], [0.0, 0.0], [0.0, -2.0]])
    assert np.isclose(metrics.action_magnitude(chunk), (5 + 0 + 2) / 3)
    np.testing.assert_allclose(metrics.action_magnitude(np.ones((2, 5, 3, 4))), np.full((2, 5), 2.0))


def test_chunk_shape_errors():
    with pytest.raises(ValueError, match="chunk: expected shape .* H >= 3, got \\(2, 2\\)"):
        metrics.smoothness(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="chunk"):
        metrics.action_magnitude(np.zeros(4))


def test_fs_auc_and_gain():
    sr = {1: 0.2, 3: 0.5, 6: 0.8}
    assert np.isclose(metrics.fs_auc(sr), 0.5)
    assert np.isclose(metrics.fs_auc([0.1, 0.3]), 0.2)
    assert np.isclose(metrics.gain_at_k(0.7, 0.4), 0.3)
    gains = metrics.gain_at_k(sr, {1: 0.1, 3: 0.5, 6: 0.4})
    assert list(gains) == [1, 3, 6] and np.allclose(list(gains.values()), [0.1, 0.0, 0.4])
    with pytest.raises(ValueError, match="sr_by_k"):
        metrics.fs_auc({})
    with pytest.raises(ValueError, match="sr_by_k"):
        metrics.fs_auc([0.5, 1.5])
    with pytest.raises(ValueError, match="sr_cfm"):
        metrics.gain_at_k(sr, {1: 0.1})
    with pytest.raises(ValueError, match="sr_cfm"):
        metrics.gain_at_k(0.5, float("nan"))


def test_bootstrap_basic_and_deterministic():
    v = np.array([0, 1, 1, 0, 1, 1, 1, 0, 1, 1], float)
    out = metrics.bootstrap_ci(v)
    assert out["n"] == 10 and np.isclose(out["mean"], 0.7)
    assert out["ci_low"] < 0.7 < out["ci_high"] and 0 <= out["ci_low"] and out["ci_high"] <= 1
    assert out == metrics.bootstrap_ci(v)
    assert metrics.bootstrap_ci(np.full(5, 0.25)) == {"mean": 0.25, "ci_low": 0.25, "ci_high": 0.25, "n": 5}
    for kwargs, match in [
        ({"values": []}, "values"),
        ({"values": [[1.0]]}, "values"),
        ({"values": [1.0, np.nan]}, "values"),
        ({"values": v, "num_resamples": 0}, "num_resamples"),
        ({"values": v, "alpha": 1.0}, "alpha"),
        ({"values": v, "groups": np.zeros(3)}, "groups"),
    ]:
        with pytest.raises(ValueError, match=match):
            metrics.bootstrap_ci(**kwargs)


def test_bootstrap_coverage_bernoulli():
    rng = np.random.default_rng(0)
    p, reps = 0.3, 200
    data = rng.random((reps, 100)) < p
    cover = [(lambda o: o["ci_low"] <= p <= o["ci_high"])(metrics.bootstrap_ci(x, seed=i)) for i, x in enumerate(data)]
    rate = float(np.mean(cover))
    print(f"\nbootstrap 95% CI coverage of p=0.3 (n=100, {reps} reps): {rate:.3f}")
    assert 0.90 <= rate <= 0.99


def test_cluster_bootstrap():
    rng = np.random.default_rng(1)
    seeds = np.repeat(np.arange(5), 50)
    v = (rng.random(250) < np.array([0.1, 0.3, 0.5, 0.7, 0.9])[seeds]).astype(float)  # strong seed effect
    iid, cluster = metrics.bootstrap_ci(v), metrics.bootstrap_ci(v, groups=seeds)
    assert np.isclose(cluster["mean"], v.mean()) and cluster["n"] == 250
    assert cluster["ci_high"] - cluster["ci_low"] > 2 * (iid["ci_high"] - iid["ci_low"])
    uneven = metrics.bootstrap_ci(v[:-30], groups=seeds[:-30])  # unequal group sizes
    assert uneven["ci_low"] <= uneven["mean"] <= uneven["ci_high"]
    singletons = metrics.bootstrap_ci(v, groups=np.arange(250), num_resamples=4000)
    assert abs((singletons["ci_high"] - singletons["ci_low"]) - (iid["ci_high"] - iid["ci_low"])) < 0.03


def test_t_interval_over_a_few_replicates():
    """Student-t quantiles against the printed table; the interval of three replicates by hand."""
    for q, df, table in ((0.975, 1, 12.706), (0.975, 2, 4.303), (0.975, 30, 2.042), (0.95, 5, 2.015)):
        assert metrics.student_t_quantile(q, df) == pytest.approx(table, abs=1e-3)
    ci = metrics.t_interval([0.1, 0.2, 0.3])
    assert ci["mean"] == pytest.approx(0.2) and ci["n"] == 3
    assert ci["ci_high"] - 0.2 == pytest.approx(4.303 * 0.1 / np.sqrt(3), abs=1e-3)
    assert 0.2 - ci["ci_low"] == pytest.approx(ci["ci_high"] - 0.2)
    for bad, field in (([0.1], "values"), ([0.1, np.nan], "values")):
        with pytest.raises(ValueError, match=field):
            metrics.t_interval(bad)
    with pytest.raises(ValueError, match="df"):
        metrics.student_t_quantile(0.975, 0)
    with pytest.raises(ValueError, match="q"):
        metrics.student_t_quantile(0.2, 3)
