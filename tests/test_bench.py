"""The benchmark grids and the configs they measure (the timings themselves live in bench/, never in tests)."""
import math

import jax
import pytest

from tests.helpers.common import REPO, bench_module
from tpflow_jax.benchmarks import common, jaxpr_flops, latency, trace_summary, train_throughput


def test_latency_grid_covers_the_issue_axes_without_duplicates():
    points = latency.grid("full")
    assert len({tuple(sorted(p.items())) for p in points}) == len(points)
    assert points[0] == latency.DEFAULT  # the headline configuration is measured first
    for axis, values in {"method": set(latency.METHODS), "num_prototypes": {1, 2, 4, 6, 8},
                         "context_len": {16, 64, 256, 1024}, "ode_steps": {1, 2, 4, 8, 16}, "batch": {1, 64, 1024},
                         "obs": {"state", "rgb"}, "unroll": {False, True}, "text": {"cached", "per_chunk"},
                         "fold": {True, False}}.items():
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


def test_latency_points_of_one_model_config_reuse_its_parameters(monkeypatch):
    """Steps, batch, unroll, text and dtype leave cfg.model, so the PRNGKey(0) parameters, alone: those points
    reuse the first one's; L and M make a new model; the last _MAX_MODELS model configs are kept."""
    import collections

    import jax.numpy as jnp

    inits = []
    monkeypatch.setattr(latency, "_MODELS", collections.OrderedDict())
    monkeypatch.setattr(latency.api, "init_params", lambda cfg, rng: inits.append(cfg.model) or {"w": jnp.zeros(1)})

    def params(**change):
        p, _, reused = latency.model_for(latency.config_for(latency.DEFAULT | change))
        return p, reused

    first, reused = params()
    assert not reused
    for change in ({"ode_steps": 4}, {"batch": 64}, {"unroll": True}, {"text": "per_chunk"}, {"dtype": "bfloat16"}):
        p, reused = params(**change)
        assert p is first and reused, change
    assert not params(context_len=16)[1] and not params(num_prototypes=2)[1]
    for m in (1, 4):  # 5 model configs: DEFAULT's, the least recently used, is dropped
        params(num_prototypes=m)
    assert not params()[1] and len(inits) == 6


def test_latency_cost_of_a_looped_chunk_comes_from_unrolled_programs():
    """XLA counts a loop body once: flops / bytes come from the chunk unrolled, compiled as is up to 4 steps,
    beyond from its 1- and 2-step programs (exact for a cost linear in the steps)."""
    class Compiled:
        def __init__(self, k):
            self.k = k

        def cost_analysis(self):
            return {"flops": 10.0 + 3 * self.k, "bytes accessed": 100.0 + 7 * self.k}

    compiled = []

    def compile_at(k):
        compiled.append(k)
        return Compiled(k)

    assert latency.unrolled_cost(compile_at, 4) == {"flops": 22.0, "bytes_accessed": 128.0} and compiled == [4]
    assert latency.unrolled_cost(compile_at, 16) == {"flops": 58.0, "bytes_accessed": 212.0}
    assert compiled == [4, 1, 2]


def test_latency_record_of_the_tiny_model(monkeypatch, tmp_path):
    """measure() end to end on the tiny model (no timing asserted): the second point of one model reuses its
    parameters and its support program (traced once), the stages are timed, and the looped chunk's
    extrapolated cost is the unrolled chunk's."""
    import collections

    from configs import get_config

    traces, encode_support = [], latency.api.encode_support
    monkeypatch.setattr(latency, "_MODELS", collections.OrderedDict())
    monkeypatch.setattr(latency, "get_config", lambda name: get_config("tiny"))
    monkeypatch.setattr(latency.api, "encode_support", lambda *a: traces.append(a[-1]) or encode_support(*a))
    ceilings = {"matmul_float32_flops_per_s": 1e11, "matmul_bfloat16_flops_per_s": 1e11, "copy_bytes_per_s": 1e10}
    tiny = {"ode_steps": 5, "num_prototypes": 3, "context_len": 12}  # M and L of tiny: its state-only params' init
    looped = latency.measure(latency.DEFAULT | tiny, 2, ceilings)
    unrolled = latency.measure(latency.DEFAULT | tiny | {"unroll": True}, 2, ceilings, profile_dir=tmp_path)
    assert not looped["params_reused"] and unrolled["params_reused"] and traces == [True]
    assert "profile" not in looped and "profile" in unrolled["stage_s"]
    prof = unrolled["profile"]  # 20 traced chunks of XLA work, under a directory named after the point
    assert prof["kernels_per_call"] >= 1 and prof["top"] and 0 < prof["busy_fraction"] <= 1
    assert len(list(tmp_path.glob("*unroll-True*/plugins/profile/*/perfetto_trace.json.gz"))) == 1
    assert list(looped["stage_s"]) == ["init", "support", "inputs", "chunk_compile", "chunk_time", "call", "obs",
                                       "flow", "cost"]
    assert looped["init_s"] == looped["stage_s"]["init"] and sum(looped["stage_s"].values()) < looped["point_wall_s"]
    for key in ("flops", "bytes_accessed"):  # 5 steps from the 1- and 2-step programs vs the 5-step program
        assert looped[key] == pytest.approx(unrolled[key], rel=1e-2), key
    assert looped["loop_trips"] == 5 and looped["loop_ops"] > 0 and unrolled["loop_ops"] is None
    assert 0 < looped["read_leaves"] < looped["arg_leaves"]  # the folded cache leaves leaves unread
    # timings measured, never compared: 2 calls on a shared CI core order nothing reliably
    for key in ("median_ms", "p90_ms", "full_args_ms", "call_ms", "call_pruned_ms", "call_read_ms"):
        assert looped[key] > 0 and math.isfinite(looped[key]), key
    assert unrolled["entry_ops"] > looped["entry_ops"] + 4 * looped["loop_ops"] // 2  # the steps inlined


def test_launch_ops_counts_the_loop_body_and_its_trips():
    import jax
    import jax.numpy as jnp

    def looped(x):
        return jax.lax.fori_loop(0, 3, lambda i, y: jnp.tanh(y @ y) + 1.0, x)

    x = jnp.ones((4, 4))
    ops = common.launch_ops(jax.jit(looped).lower(x).compile())
    assert ops["loop_trips"] == 3 and ops["loop_ops"] >= 1 and ops["entry_ops"] >= 1
    assert common.launch_ops(jax.jit(lambda y: jnp.tanh(y @ y)).lower(x).compile())["loop_ops"] is None


def test_train_bench_configs():
    cfg = train_throughput.config_for(256, "rgb96")
    assert cfg.train.num_tasks * cfg.train.queries_per_task == 256 and cfg.model.obs.image_size == 96
    assert not train_throughput.config_for(64, "state").model.obs.use_image
    with pytest.raises(ValueError, match="batch=30"):
        train_throughput.config_for(30, "state")
    assert train_throughput.config_for(64, "state", overrides=("train.flat_update=true",)).train.flat_update


def test_train_bench_record_of_the_tiny_config():
    """One record end to end: the step timed, its model flops from the jaxpr (so MFU on every backend), the
    compiled count beside them, the --set overrides recorded and shown, the compile's part handed over first."""
    ceilings = {"matmul_float32_flops_per_s": 1e12, "matmul_bfloat16_flops_per_s": 2e12, "copy_bytes_per_s": 1e11}
    compiled = []
    rec = train_throughput.measure(4, "state", steps=1, repeats=1, ceilings=ceilings, config="tiny",
                                   overrides=("train.log_every=1",), on_compiled=compiled.append)
    (partial,) = compiled  # before the timed steps: the compile's part, marked incomplete
    assert partial["error"].startswith("incomplete") and "steps_per_s" not in partial
    assert {k: v for k, v in partial.items() if k != "error"} == {k: rec[k] for k in partial if k != "error"}
    assert (rec["batch"], rec["num_tasks"], rec["loss_finite"], rec["overrides"]) == (4, 2, True, ["train.log_every=1"])
    assert rec["flops"] > 0 and rec["mfu_fp32"] == pytest.approx(rec["flops"] * rec["steps_per_s"] / 1e12)
    assert rec["mfu_bf16"] == pytest.approx(rec["mfu_fp32"] / 2) and rec["compute_dtype"] == "float32"
    assert "| tiny train.log_every=1 | 1 | 4 | state |" in train_throughput.markdown(
        {"device": "cpu", "platform": "cpu", "jax": "x", "git_commit": "abc", "ceilings": ceilings, "records": [rec]})


def test_train_bench_model_flops_leave_out_the_recomputed_image_passes():
    """With model.obs.image_chunk the step's jaxpr also holds the image passes recomputed in the backward; the
    bench's model flops are those of the unchunked step (traced on abstract inputs, nothing compiled)."""
    from tpflow_jax import sharding as shd
    from tpflow_jax.train import _programs

    mesh = shd.make_mesh(jax.devices()[:1])
    counts = {}
    for chunk in (0, 8):
        cfg = train_throughput.config_for(8, "rgb64", "tiny", (f"model.obs.image_chunk={chunk}",))
        state = jax.eval_shape(_programs(cfg, mesh)[2])
        data = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), train_throughput.fake_batch(cfg))
        counts[chunk] = train_throughput.model_flops(cfg, mesh, state, data)
    assert counts[8] > 1.2 * counts[0] > 0


def test_train_bench_scaling_efficiency_against_the_one_device_record():
    rec = lambda n, b, cps, obs="state": {"config": "tpflow", "obs": obs, "devices": n, "per_device_batch": b,  # noqa: E731
                                          "chunks_per_s": cps}
    records = [rec(1, 64, 1000.0), rec(8, 64, 7200.0), rec(8, 256, 9000.0), rec(2, 64, 1500.0, "rgb96"),
               {"config": "tpflow", "obs": "state", "devices": 4, "per_device_batch": 64, "error": "OOM"},
               rec(1, 64, 2000.0) | {"overrides": ["train.flat_update=true"]},
               rec(8, 64, 12000.0) | {"overrides": ["train.flat_update=true"]}]
    train_throughput.add_scaling(records)
    assert records[0]["scaling_efficiency"] == pytest.approx(1.0)
    assert records[1]["scaling_efficiency"] == pytest.approx(0.9)  # 7200 / (8 x 1000)
    assert records[2]["scaling_efficiency"] is None  # no 1-device record at 256 per device
    assert records[3]["scaling_efficiency"] is None  # nor for rgb96
    assert "scaling_efficiency" not in records[4]
    assert records[6]["scaling_efficiency"] == pytest.approx(0.75)  # against the 1-device record of its overrides


def test_train_bench_device_counts_are_checked(capsys):
    with pytest.raises(SystemExit):
        train_throughput.main(["--devices", "1,2", "--config", "tiny", "--obs", "state"])
    assert "--devices='1,2': expected counts in 1..1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_throughput.main(["--config", "tiny", "--set", "train.no_such_field=1"])
    assert "no_such_field" in capsys.readouterr().err


def test_jaxpr_flops_match_xla_on_matmuls_and_convolutions():
    """MFU's flop count, from the jaxpr on any backend: XLA's count of the lowered CPU program where that has
    only dots and convolutions (padding taps not counted, so a strided SAME convolution's gradients agree too),
    a scan body times its length."""
    import jax
    import jax.numpy as jnp

    def xla(fn, *args):
        cost = jax.jit(fn).lower(*args).cost_analysis()
        return (cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"]

    def ours(fn, *args):
        return jaxpr_flops.matmul_flops(jax.make_jaxpr(fn)(*args))

    a, b = jnp.ones((3, 64, 256)), jnp.ones((256, 512))
    dots = lambda a, b: jnp.einsum("bij,jk->bik", (a @ b) @ b.T, b)  # noqa: E731
    assert ours(dots, a, b) == {"flops": 3 * 2 * 3 * 64 * 256 * 512, "while_loops": 0}
    assert xla(dots, a, b) == 3 * 2 * 3 * 64 * 256 * 512

    def convs(x, w1, w2):
        dn = ("NHWC", "HWIO", "NHWC")
        y = jax.lax.conv_general_dilated(x, w1, (2, 2), "SAME", dimension_numbers=dn)
        return jax.lax.conv_general_dilated(y, w2, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn)

    args = jnp.ones((4, 13, 13, 3)), jnp.ones((7, 7, 3, 16)), jnp.ones((3, 3, 16, 32))
    grads = jax.grad(lambda *a: (convs(*a) ** 2).sum(), argnums=(0, 1, 2))
    dense = 2 * 4 * 7 * 7 * (16 * 7 * 7 * 3 + 32 * 3 * 3 * 16)  # every tap, padding included
    assert ours(convs, *args)["flops"] == xla(convs, *args) < dense
    elementwise = xla(grads, *args) - ours(grads, *args)["flops"]  # XLA also counts the loss's
    assert 0 < elementwise <= 4 * (4 * 7 * 7 * 32)  # square, sum and their derivative: a few per output element

    def loop(x, w):
        return jax.lax.scan(lambda c, _: (c @ w, None), x, None, length=5)[0]

    assert ours(loop, jnp.ones((8, 32)), jnp.ones((32, 32)))["flops"] == 5 * 2 * 8 * 32 * 32


def test_trace_summary_of_device_streams():
    """Kernels on two GPU streams overlap (busy = their union); the profiler's derived lines and host events
    are not counted."""
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
    meta += [{"ph": "M", "name": "thread_name", "pid": 1, "tid": t, "args": {"name": n}}
             for t, n in ((7, "Stream #7"), (8, "Stream #8"), (6, "XLA Modules"))]
    kernels = [{"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "ts": 0, "dur": 10},
               {"ph": "X", "pid": 1, "tid": 8, "name": "fusion", "ts": 5, "dur": 10},
               {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "ts": 20, "dur": 10},
               {"ph": "X", "pid": 1, "tid": 6, "name": "jit_step", "ts": -5, "dur": 40},  # a derived line
               {"ph": "X", "pid": 2, "tid": 9, "name": "python", "ts": 0, "dur": 500}]
    s = trace_summary.summarise({"traceEvents": meta + kernels}, calls=2)
    assert s["kernels_per_call"] == 1.5 and s["kernel_ms_per_call"] == pytest.approx(0.015)
    assert s["busy_ms_per_call"] == pytest.approx(0.0125) and s["window_ms_per_call"] == pytest.approx(0.015)
    assert s["busy_fraction"] == pytest.approx(25 / 30)
    assert [k["name"] for k in s["top"]] == ["gemm", "fusion"] and s["top"][0]["count_per_call"] == 1.0
    assert s["matmul_kernels_per_call"] == 1.0 and s["matmul_ms_per_call"] == pytest.approx(0.010)  # "gemm" only
    assert s["lines"] == ["/device:GPU:0/Stream #7", "/device:GPU:0/Stream #8"]


def test_profile_call_traces_xla_work_on_this_device(tmp_path):
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda a: jnp.tanh(a @ a) @ a)
    a = jnp.ones((128, 128))
    f(a).block_until_ready()
    s = trace_summary.profile_call(lambda: f(a), 3, tmp_path)
    assert s["kernels_per_call"] >= 1 and s["top"] and 0 < s["busy_fraction"] <= 1
    assert 0 < s["busy_ms_per_call"] <= s["window_ms_per_call"] + 1e-9
    assert s["command_buffers_traced"] is trace_summary.command_buffers_traced()


def test_command_buffers_traced_reads_xla_flags(monkeypatch):
    """XLA runs command buffers op by op under the profiler unless this flag is set: the summaries say which."""
    for flags, traced in (("", False), ("--xla_enable_command_buffers_during_profiling=true --x=1", True),
                          ("--xla_enable_command_buffers_during_profiling=false", False)):
        monkeypatch.setenv("XLA_FLAGS", flags)
        assert trace_summary.command_buffers_traced() is traced


def test_a_failed_trace_is_recorded_not_raised(tmp_path):
    def run():
        raise MemoryError()  # no message: the record names the type alone

    assert trace_summary.profile_or_error(run, 2, tmp_path) == {"error": "MemoryError: "}
    assert common.error_text(ValueError("first line\nsecond")) == "ValueError: first line"


def test_floor_is_the_larger_of_compute_and_memory_time():
    ceilings = {"matmul_float32_flops_per_s": 1e12, "copy_bytes_per_s": 1e9}
    assert common.floor_ms(2e9, 1e6, ceilings) == pytest.approx(2.0)  # compute-bound: 2 ms
    assert common.floor_ms(1e6, 5e6, ceilings) == pytest.approx(5.0)  # memory-bound: 5 ms
    assert common.floor_ms(None, 5e6, ceilings) is None


def test_export_latency_runs_the_jax_policy_on_the_torch_weights(tmp_path):
    """bench/export_latency.py --modes eager,jax: same weights, support, batch and noise on both sides,
    so the two chunks agree (float32), and the torch record carries its ratio to the JAX call."""
    import json

    pytest.importorskip("torch")
    bench = bench_module("export_latency")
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


def test_physics_options_change_only_the_scene_option_element(tmp_path):
    """bench/physics_options.py: the variant scene differs from tabletop.xml in its <option> attributes only,
    loads in MuJoCo with them, and a malformed --option is refused naming it."""
    import re

    import mujoco

    bench = bench_module("physics_options")
    xml = (REPO / "envs" / "so101" / "tabletop.xml").read_text()
    changed = bench.with_options(xml, bench.parse_options(["timestep=0.01", "cone=elliptic"]))
    element = re.compile(r"<option\b[^>]*/>")
    new = element.search(changed).group(0)
    assert 'timestep="0.01"' in new and 'cone="elliptic"' in new and 'iterations="6"' in new
    assert element.sub("", changed) == element.sub("", xml)
    model = mujoco.MjModel.from_xml_path(str(bench.variant_scene({"timestep": "0.01"}, tmp_path)))
    assert model.opt.timestep == 0.01 and model.opt.iterations == 6
    for bad in ("timestep", "=0.01", 'timestep="0.01"'):
        with pytest.raises(ValueError, match="--option"):
            bench.parse_options([bad])


def test_env_throughput_on_the_scene_of_its_task(capsys):
    """bench/env_throughput.py --scene task --modes env: only the env record, on the smaller scene it names;
    --modes render: the camera alone."""
    from envs.scene import SCENE

    bench = bench_module("env_throughput")
    args = bench.parse_args(["--batches", "2", "--steps", "1", "--image-sizes", "0", "--backends", "host",
                             "--scene", "task", "--modes", "env", "--repeats", "1"])
    result = bench.run(args)
    assert [r["mode"] for r in result["records"]] == ["env"] and result["records"][0]["control_steps_per_s"] > 0
    assert result["scene"]["tasks"] == ["tray_red_cube_a"] and result["scene"]["nv"] < SCENE.model.nv
    args = bench.parse_args(["--batches", "2", "--steps", "2", "--image-sizes", "0,16", "--backends", "host",
                             "--scene", "task", "--modes", "render", "--repeats", "1"])
    [rec] = bench.run(args)["records"]  # the camera alone, 16x16 only (no render of size 0)
    assert (rec["mode"], rec["image_size"], rec["physics_steps_per_s"]) == ("render", 16, None) and rec["images_per_s"] > 0
    assert "| render |" in bench.markdown({**result, "records": [rec]})
    with pytest.raises(SystemExit):
        bench.parse_args(["--modes", "camera"])
    assert "--modes" in capsys.readouterr().err


def test_scene_cost_rejects_names_that_are_not_in_the_scene(capsys):
    """bench/scene_cost.py --keep names objects and fixtures; anything else is a usage error naming the flag."""
    bench = bench_module("scene_cost")
    with pytest.raises(SystemExit):
        bench.main(["--keep", "cube_a,no_such_body"])
    assert "--keep" in capsys.readouterr().err
