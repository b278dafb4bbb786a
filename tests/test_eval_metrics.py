"""Closed-loop evaluation metrics against hand-computed values (no jit, no simulator)."""
import jax.numpy as jnp
import numpy as np
import pytest

from tpflow_jax import metrics
from tpflow_jax.data.episodic import subsample_frames, subsample_indices


def test_replan_error_hand_computed():
    # one episode, H = 4, n = 2: chunk r predicts steps 2r..2r+3; chunks r and r+1 overlap on 2 steps
    c0 = np.array([[0.0], [1.0], [2.0], [3.0]])
    c1 = np.array([[2.0], [5.0], [9.0], [9.0]])  # overlap with c0[2:] = [2, 3]: |2-2| = 0, |5-3| = 2
    c2 = np.array([[8.0], [9.0], [0.0], [0.0]])  # overlap with c1[2:] = [9, 9]: 1, 0
    chunks = np.stack([c0, c1, c2])[None]  # (B=1, R=3, H=4, d=1)
    assert np.isclose(metrics.replan_error(chunks, np.ones((1, 3), bool), 2)[0], (0 + 2 + 1 + 0) / 4)
    # the third chunk never ran: only the first pair counts
    assert np.isclose(metrics.replan_error(chunks, np.array([[True, True, False]]), 2)[0], 1.0)
    # L2 over action dims: diff (3, 4) -> 5
    two = np.zeros((1, 2, 3, 2))
    two[0, 1, 0] = (3.0, 4.0)
    assert np.isclose(metrics.replan_error(two, np.ones((1, 2), bool), 1)[0], (5 + 0) / 2)
    assert np.isnan(metrics.replan_error(chunks, np.array([[True, False, False]]), 2)[0])  # no pair
    assert np.isnan(metrics.replan_error(chunks, np.ones((1, 3), bool), 4)[0])  # n >= H: no overlap


def test_jerk_events_hand_computed():
    a = np.array([[[0.0], [0.0], [1.0], [1.0], [1.0]]])  # second differences 1, -1, 0
    assert metrics.jerk_events(a, np.ones((1, 5), bool), 0.5)[0] == 2
    assert metrics.jerk_events(a, np.ones((1, 5), bool), 1.0)[0] == 0  # strictly above the threshold
    assert metrics.jerk_events(a, np.array([[True, True, True, False, False]]), 0.5)[0] == 1  # t = 1 only
    b = np.zeros((2, 4, 2))
    b[1, 2] = (0.3, 0.4)  # |d2| = 0.5 at t = 1 and 1.0 at t = 2
    np.testing.assert_array_equal(metrics.jerk_events(b, np.ones((2, 4), bool), 0.6), [0, 1])


def test_chunk_quality_masks_chunks_that_did_not_run():
    chunk = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [3.0, 1.0]])  # smoothness 3.5
    chunks = np.stack([chunk, 10 * chunk])[None]
    q = metrics.chunk_quality(chunks, np.array([[True, False]]))
    assert np.isclose(q["smoothness"][0], 3.5)
    assert np.isclose(q["action_norm"][0], (0 + 1 + np.sqrt(2) + np.sqrt(10)) / 4)
    assert np.isnan(metrics.chunk_quality(chunks, np.zeros((1, 2), bool))["smoothness"][0])


def test_completion_horizon_token_cosine_pearson():
    np.testing.assert_array_equal(metrics.completion_horizon([1, 0, 1], [12, -1, 30]), [12.0, 30.0])
    a = np.array([[1.0, 0.0], [0.0, 2.0]])
    b = np.array([[1.0, 0.0], [3.0, 0.0]])  # cosines 1 and 0
    assert np.isclose(metrics.token_cosine(a, b), 0.5)
    assert np.isclose(metrics.token_cosine(a, -a), -1.0)
    assert np.isclose(metrics.pearson([0, 1, 2, 3], [1, 3, 5, 7]), 1.0)
    assert np.isclose(metrics.pearson([0, 1, 2], [2, 0, 1]), -0.5)  # centred: (-1,0,1).(1,-1,0) / 2
    assert np.isnan(metrics.pearson([1, 1, 1], [0, 1, 2]))
    with pytest.raises(ValueError, match="equal length"):
        metrics.pearson([1, 2], [1, 2, 3])


def test_host_subsampling_matches_the_model():
    from tpflow_jax.model.support import subsample_indices as model_indices

    lengths = np.array([[1, 2, 7, 16, 17, 100, 159, 0], [3, 9, 31, 64, 65, 110, 120, 8]])
    for tokens in (1, 4, 5, 8, 9, 16):
        np.testing.assert_array_equal(subsample_indices(lengths, tokens),
                                      np.asarray(model_indices(jnp.asarray(lengths), tokens)))
    demos = {"state": np.arange(2 * 10 * 1, dtype=np.float32).reshape(2, 10, 1), "lengths": np.array([10, 0])}
    out = subsample_frames(demos, 4)
    np.testing.assert_array_equal(out["state"][0, :, 0], [0, 3, 6, 9])  # round(linspace(0, 9, 4))
    np.testing.assert_array_equal(out["lengths"], [4, 0])
    # the model then reads every frame of the cut support: indices 0..T'-1
    np.testing.assert_array_equal(np.asarray(model_indices(jnp.asarray(out["lengths"]), 4))[0], [0, 1, 2, 3])
