"""`tpflow-jax seeds` (tpflow_jax.eval.seeds): SR per training seed from stored results, full or without their cells."""
import json

import numpy as np
import pytest

from tests.helpers.common import REPO
from tpflow_jax import cli
from tpflow_jax.eval import seeds


def _run(tmp_path, name: str, method: str, seed: int, rate: int, cells: bool = True):
    """A copy of the stored small results with training seed `seed` whose main episodes succeed when
    their index mod `rate` is 0; without cells, the summary of that copy."""
    from tpflow_jax.eval import results

    data = json.loads((REPO / "tests" / "data" / "eval_results_small.json").read_text())
    data["method"], data["config"]["train"]["seed"] = method, seed
    for c in data["cells"]:
        c["episodes"]["success"] = [int(i % rate == 0) for i in range(len(c["episodes"]["success"]))]
    d = tmp_path / name
    d.mkdir()
    (d / results.RESULTS_FILE).write_text(json.dumps(data))
    if cells:
        return d
    stored = results.load(d)
    stored.pop("cells")
    (tmp_path / f"{name}_summary.json").write_text(json.dumps(stored))
    return tmp_path / f"{name}_summary.json"


def test_per_seed_rates_t_interval_and_paired_differences(tmp_path, capsys):
    runs = [_run(tmp_path, f"a{s}", "a", s, r) for s, r in ((0, 1), (1, 2), (2, 4))]
    runs += [_run(tmp_path, f"b{s}", "b", s, 1, cells=s != 2) for s in (0, 2)]
    older = json.loads(runs[-1].read_text())  # the older CPU summaries: the seed as "train_seed", no config
    older["train_seed"] = older.pop("config")["train"]["seed"]
    runs[-1].write_text(json.dumps(older))
    out = seeds.aggregate(runs, vs="b")
    queries = json.loads((REPO / "tests" / "data" / "eval_results_small.json").read_text())["protocol"]["queries"]
    a1 = out["a"]["sr_at_k"]["1"]
    expect = [np.mean([i % r == 0 for i in range(queries)]) for r in (1, 2, 4)]
    assert a1["per_seed"] == pytest.approx(expect) and a1["mean"] == pytest.approx(np.mean(expect))
    assert a1["t_interval"]["ci_low"] < a1["mean"] < a1["t_interval"]["ci_high"] and a1["bootstrap"] is not None
    b1 = out["b"]["sr_at_k"]["1"]
    assert b1["per_seed"] == [1.0, 1.0] and b1["bootstrap"] is None  # one run is a summary without cells
    diff = out["a"]["vs"]["diff_at_k"]["1"]
    assert out["a"]["vs"]["training_seeds"] == [0, 2] and diff["per_seed"] == pytest.approx([expect[0] - 1, expect[2] - 1])
    assert cli.main(["seeds", *map(str, runs), "--vs", "b", "--json", str(tmp_path / "agg.json")]) == 0
    md = capsys.readouterr().out
    assert "| a | 0, 1, 2 |" in md and "SR difference against b" in md
    assert json.loads((tmp_path / "agg.json").read_text())["a"]["training_seeds"] == [0, 1, 2]


def test_clear_errors(tmp_path, capsys):
    a0, again = _run(tmp_path, "a0", "a", 0, 1), _run(tmp_path, "a0_again", "a", 0, 2)
    with pytest.raises(ValueError, match=r"training seeds \[0, 0\] repeat"):
        seeds.aggregate([a0, again])
    assert cli.main(["seeds", str(a0), "--vs", "c"]) == 2
    assert "tpflow-jax seeds: error: --vs: method 'c' is not among the runs' methods ['a']" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text('{"summary": {}, "method": "a"}')
    with pytest.raises(ValueError, match="without field 'protocol'"):
        seeds.aggregate([broken])
    broken.write_text('{"summary": {}, "method": "a", "protocol": {}}')
    with pytest.raises(ValueError, match="without field 'config' or 'train_seed'"):
        seeds.aggregate([broken])


def test_noise_drop_per_seed_of_diagnostic_runs(tmp_path, capsys):
    """Summaries of diagnostic-only runs (no main-condition SR) aggregate their noise-drop per seed, paired too."""
    runs = []
    for method, drops in (("a", (0.1, 0.2, 0.3)), ("b", (0.0, 0.1, 0.1))):
        for seed, drop in enumerate(drops):
            path = _run(tmp_path, f"{method}{seed}", method, seed, 1, cells=False)
            data = json.loads(path.read_text())
            data["summary"]["sr_at_k"] = {k: None for k in data["summary"]["sr_at_k"]}
            data["summary"]["noise_drop_mean"] = {"mean": drop, "ci_low": 0.0, "ci_high": 1.0, "n": 48}
            path.write_text(json.dumps(data))
            runs.append(path)
    out = seeds.aggregate(runs, vs="b")
    assert out["a"]["sr_at_k"] == {} and out["a"]["noise_drop"]["per_seed"] == pytest.approx([0.1, 0.2, 0.3])
    assert out["a"]["noise_drop"]["t_interval"]["mean"] == pytest.approx(0.2)
    assert out["a"]["vs"]["noise_drop_diff"]["per_seed"] == pytest.approx([0.1, 0.1, 0.2])
    assert "noise_drop_diff" not in out["b"].get("vs", {})
    md = seeds.markdown(out)
    assert md.startswith("Noise-drop") and "| a | 0, 1, 2 | 10.0 / 20.0 / 30.0; 20.0 [" in md
    assert "minus b's, paired by seed" in md and "SR difference" not in md
