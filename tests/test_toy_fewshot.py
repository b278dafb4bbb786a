"""The required toy result: with the same budget, TP-Flow beats CFM on held-out tasks at K=1
by a margin well outside the 95% intervals (fixed seeds, CPU, the toy configs' own budgets)."""
import pytest

from configs import get_config
from tpflow_jax.checkpoint import load_trained
from tpflow_jax.evaluate_toy import evaluate_toy
from tpflow_jax.train import train

QUERIES, SEEDS = 64, 2


def _sr_at_1(name, tmp_path):
    cfg = get_config(name)
    _, history = train(cfg, tmp_path / name, progress=False)
    assert history[-1]["loss"] < history[0]["loss"]
    cfg, params, stats, _ = load_trained(tmp_path / name)  # the stored normaliser, as `tpflow-jax eval` uses
    result = evaluate_toy(cfg, params, stats, shots=(1,), queries=QUERIES,
                          seeds=SEEDS, progress=False)
    return result["sr_at_k"]["1"]


@pytest.mark.slow
def test_tpflow_beats_cfm_at_one_shot(tmp_path):
    tp = _sr_at_1("toy_tpflow", tmp_path)
    cfm = _sr_at_1("toy_cfm", tmp_path)
    print(f"SR@1 toy_tpflow {tp} toy_cfm {cfm}")
    assert tp["ci_low"] > cfm["ci_high"], (tp, cfm)
    assert tp["mean"] - cfm["mean"] >= 0.05, (tp, cfm)
