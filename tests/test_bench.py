"""The benchmark grids and the configs they measure (the timings themselves live in bench/, never in tests)."""
import pytest

from tpflow_jax.benchmarks import common, latency, train_throughput


def test_latency_grid_covers_the_issue_axes_without_duplicates():
    points = latency.grid("full")
    assert len({tuple(sorted(p.items())) for p in points}) == len(points)
    assert points[0] == latency.DEFAULT  # the headline configuration is measured first
    for axis, values in {"method": set(latency.METHODS), "num_prototypes": {1, 2, 4, 6, 8},
                         "context_len": {16, 64, 256, 1024}, "ode_steps": {1, 2, 4, 8, 16}, "batch": {1, 64, 1024},
                         "obs": {"state", "rgb"}, "unroll": {False, True}, "text": {"cached", "per_chunk"}}.items():
        assert {p[axis] for p in points} == values, axis


def test_latency_configs_map_context_length_to_demos():
    cfg = latency.config_for(latency.DEFAULT | {"method": "incontext", "context_len": 256, "obs": "rgb"})
    assert cfg.model.max_shots * cfg.model.tokens_per_demo == 256 and cfg.model.obs.use_image
    assert latency.online_context_len(cfg) == 256
    cfg = latency.config_for(latency.DEFAULT | {"num_prototypes": 2, "ode_steps": 4})
    assert (cfg.model.num_prototypes, cfg.flow.ode_steps, cfg.model.obs.use_image) == (2, 4, False)
    assert latency.online_context_len(cfg) == 2
    with pytest.raises(ValueError, match="context_len=40"):
        latency.config_for(latency.DEFAULT | {"context_len": 40})


def test_latency_points_are_changes_to_the_default_point():
    assert latency.parse_points('[{}, {"dtype": "bfloat16"}]') == [latency.DEFAULT,
                                                                  latency.DEFAULT | {"dtype": "bfloat16"}]
    for text, match in (("[{", "not JSON"), ('{"batch": 1}', "expected a JSON list of objects"),
                        ('[{"dtyp": "bfloat16"}]', r"unknown field\(s\) \['dtyp'\]")):
        with pytest.raises(ValueError, match=match):
            latency.parse_points(text)


def test_latency_floor_uses_the_points_matmul_rate():
    ceilings = {"matmul_float32_flops_per_s": 1e12, "matmul_bfloat16_flops_per_s": 4e12, "copy_bytes_per_s": 1e15}
    assert common.floor_ms(1e9, 1.0, ceilings) == pytest.approx(1.0)
    assert common.floor_ms(1e9, 1.0, ceilings, "bfloat16") == pytest.approx(0.25)


def test_train_bench_configs():
    cfg = train_throughput.config_for(256, "rgb96")
    assert cfg.train.num_tasks * cfg.train.queries_per_task == 256 and cfg.model.obs.image_size == 96
    assert not train_throughput.config_for(64, "state").model.obs.use_image
    with pytest.raises(ValueError, match="batch=30"):
        train_throughput.config_for(30, "state")


def test_train_bench_scaling_efficiency_against_the_one_device_record():
    rec = lambda n, b, cps, obs="state": {"config": "tpflow", "obs": obs, "devices": n, "per_device_batch": b,  # noqa: E731
                                          "chunks_per_s": cps}
    records = [rec(1, 64, 1000.0), rec(8, 64, 7200.0), rec(8, 256, 9000.0), rec(2, 64, 1500.0, "rgb96"),
               {"config": "tpflow", "obs": "state", "devices": 4, "per_device_batch": 64, "error": "OOM"}]
    train_throughput.add_scaling(records)
    assert records[0]["scaling_efficiency"] == pytest.approx(1.0)
    assert records[1]["scaling_efficiency"] == pytest.approx(0.9)  # 7200 / (8 x 1000)
    assert records[2]["scaling_efficiency"] is None  # no 1-device record at 256 per device
    assert records[3]["scaling_efficiency"] is None  # nor for rgb96
    assert "scaling_efficiency" not in records[4]


def test_train_bench_device_counts_are_checked(capsys):
    with pytest.raises(SystemExit):
        train_throughput.main(["--devices", "1,2", "--config", "tiny", "--obs", "state"])
    assert "--devices='1,2': expected counts in 1..1" in capsys.readouterr().err


def test_floor_is_the_larger_of_compute_and_memory_time():
    ceilings = {"matmul_float32_flops_per_s": 1e12, "copy_bytes_per_s": 1e9}
    assert common.floor_ms(2e9, 1e6, ceilings) == pytest.approx(2.0)  # compute-bound: 2 ms
    assert common.floor_ms(1e6, 5e6, ceilings) == pytest.approx(5.0)  # memory-bound: 5 ms
    assert common.floor_ms(None, 5e6, ceilings) is None


def test_export_latency_runs_the_jax_policy_on_the_torch_weights(tmp_path):
    """bench/export_latency.py --modes eager,jax: same weights, support, batch and noise on both sides,
    so the two chunks agree (float32), and the torch record carries its ratio to the JAX call."""
    import importlib.util
    import json

    pytest.importorskip("torch")
    from tests.helpers.common import REPO

    spec = importlib.util.spec_from_file_location("export_latency", REPO / "bench" / "export_latency.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "export_latency.json"
    assert bench.main(["--config", "tiny", "--set", "model.obs.use_image=false", "--modes", "eager,jax",
                       "--repeats", "2", "--warmup", "1", "--out", str(out)]) == 0
    eager, jax_rec = json.loads(out.read_text())["records"]
    assert (eager["mode"], jax_rec["mode"]) == ("eager", "jax")
    assert jax_rec["max_abs_diff_vs_torch"] <= 1e-5
    assert eager["vs_jax"] == pytest.approx(eager["median_ms"] / jax_rec["median_ms"])
    assert jax_rec["core_ms"] > 0


def test_latency_results_file_keeps_the_finished_points_of_a_run_cut_short(tmp_path, monkeypatch):
    """The results file is rewritten after every point (marked incomplete), so a run killed by its
    timeout leaves the points that finished; the last write marks it complete."""
    import json

    out = tmp_path / "latency.json"
    monkeypatch.setattr(common, "measure_ceilings", lambda: {"matmul_float32_flops_per_s": 1.0})
    seen = []

    def fake_measure(point, calls, ceilings):
        if seen:  # the file as the previous point left it
            kept = json.loads(out.read_text())
            assert kept["complete"] is False and [r["batch"] for r in kept["records"]] == seen
        seen.append(point["batch"])
        return {"bench": "latency", **point, "median_ms": 1.0}

    monkeypatch.setattr(latency, "measure", fake_measure)
    monkeypatch.setattr(latency, "markdown", lambda result: "")
    assert latency.main(["--points", '[{}, {"batch": 64}, {"batch": 1024}]', "--out", str(out)]) == 0
    final = json.loads(out.read_text())
    assert seen == [1, 64, 1024] and final["complete"] is True and len(final["records"]) == 3
