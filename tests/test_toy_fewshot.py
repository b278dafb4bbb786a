"""The required toy result: with the same budget, TP-Flow beats CFM on held-out tasks at K=1
by a margin well outside the 95% intervals (fixed seeds, CPU, the toy configs' own budgets).

Each config trains and evaluates in its own subprocess (tests/helpers/toy_fewshot_run.py) with
XLA's default CPU optimisation: this test is bound by run time, the rest of the session by
compile time (tests/conftest.py turns LLVM's optimisation down for those). The two subprocesses
start right after collection and run alongside the other tests (tests/helpers/background.py);
this test runs last and checks their results.
"""

import pytest

from configs import get_config
from tests.helpers import background
from tests.helpers.common import PYTHON, REPO, default_opt_env

HELPER = REPO / "tests" / "helpers" / "toy_fewshot_run.py"
QUERIES, SEEDS = 64, 2
CONFIGS = ("toy_tpflow", "toy_cfm")


def _job(name: str) -> tuple[str, list[str], dict]:
    return f"toy_fewshot_{name}", [PYTHON, str(HELPER), name, "{workdir}", str(QUERIES), str(SEEDS)], default_opt_env()


def start_background_jobs():
    """Both trainings start when the session starts (tests/helpers/background.py) and run concurrently."""
    for name in CONFIGS:
        background.start(*_job(name))


def _result(name: str) -> dict:
    return background.json_result(*_job(name), timeout=3000)[0]


@pytest.mark.slow
def test_tpflow_beats_cfm_at_one_shot():
    start_background_jobs()  # a no-op if the session started them
    results = {name: _result(name) for name in CONFIGS}
    for name, r in results.items():
        assert r["step"] == get_config(name).train.steps, r  # each config's own budget
        assert r["last_loss"] < r["first_loss"], r
    tp, cfm = results["toy_tpflow"]["sr_at_1"], results["toy_cfm"]["sr_at_1"]
    print(f"SR@1 toy_tpflow {tp} toy_cfm {cfm}")
    assert tp["n"] == cfm["n"] == SEEDS * QUERIES * 8
    assert tp["ci_low"] > cfm["ci_high"], (tp, cfm)
    assert tp["mean"] - cfm["mean"] >= 0.05, (tp, cfm)
