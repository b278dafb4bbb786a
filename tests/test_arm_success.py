"""A trained policy on the simulated SO-101, driven by the JAX policy and by its torch export.

tests/helpers/arm_success_run.py trains a small joint-action, proprioception-only TP-Flow on expert
demos of one task with domain randomisation off, exports it with a support set, then runs the same
episodes through `run-arm`'s runner with each policy. Both get the same x_0 noise, so the two closed
loops see the same observations until float32 differences between the backends (~1e-6) change an
outcome. The subprocess starts right after collection and runs alongside the other tests
(tests/helpers/background.py); this test runs at the end of the session and checks its result.
"""
import numpy as np
import pytest

pytest.importorskip("torch")

from tests.helpers import background  # noqa: E402
from tests.helpers.common import PYTHON, REPO, default_opt_env  # noqa: E402
from tpflow_jax.metrics import bootstrap_ci  # noqa: E402

TASK = "close_book_left"
EPISODES = 16


def _job() -> tuple[str, list[str], dict]:
    return ("arm_success", [PYTHON, str(REPO / "tests" / "helpers" / "arm_success_run.py"), TASK, str(EPISODES),
                            "{workdir}"], default_opt_env())


def start_background_jobs():
    background.start(*_job())


def test_torch_export_succeeds_as_often_as_the_jax_policy():
    wins, _ = background.json_result(*_job(), timeout=3000)
    jax_sr, torch_sr = (np.asarray(wins[k], np.float64) for k in ("jax", "torch"))
    assert jax_sr.shape == torch_sr.shape == (EPISODES,)
    assert 0 < jax_sr.mean() < 1, f"the trained policy should succeed sometimes, not always: {jax_sr.mean():.2f}"
    ci_jax, ci_torch = bootstrap_ci(jax_sr), bootstrap_ci(torch_sr)
    assert ci_jax["ci_low"] <= torch_sr.mean() <= ci_jax["ci_high"], (ci_jax, torch_sr.mean())
    assert ci_torch["ci_low"] <= jax_sr.mean() <= ci_torch["ci_high"], (ci_torch, jax_sr.mean())
    # same noise, same starts: episode by episode the outcomes agree (float32 differences may flip a few)
    assert np.mean(jax_sr == torch_sr) >= 0.9, (jax_sr, torch_sr)
