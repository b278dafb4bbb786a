"""Training loop: learning, checkpoint round trip, exact resume, config guards, NaN handling.

All training here uses the one state-only tiny config of tests/helpers/common.py (train.steps=8),
so the whole file compiles a single train step (shared with the other files through the
in-process program cache of tpflow_jax.train and the persistent cache). The uninterrupted 8-step
run is the session fixture `state_run8` (tests/conftest.py), shared with test_checkpoint_kill.
"""
from __future__ import annotations

import json
import logging
import shutil

import jax
import numpy as np
import pytest

from tests.helpers.common import assert_trees_equal, leaves, state_cfg
from tpflow_jax import sharding as shd
from tpflow_jax import train as train_mod
from tpflow_jax.checkpoint import (COMMIT_FILE, RunCheckpoints, abstract_like, check_architecture, load_meta,
                                   load_trained, resolve_checkpoint)
from tpflow_jax.data.sources import FakeSource
from tpflow_jax.train import NonFiniteLossError, compile_train_step, init_state, train

CFG = state_cfg()
EMA_MODEL = ("model.context=none", "model.prior=standard", "loss.proto=0", "loss.loc=0", "model.velocity_blocks=1",
             "model.obs.text_mode=none")


@pytest.fixture
def run8(state_run8):
    """One uninterrupted 8-step run: (workdir, final state, history); read-only."""
    return state_run8


def _steps(path) -> list[int]:
    return [json.loads(line)["step"] for line in path.read_text().splitlines() if line.strip()]


class _StopAt(Exception):
    pass


class _FaultySource(FakeSource):
    """FakeSource that raises on (stop) or poisons (nan_from) the batch of a given step."""

    def __init__(self, cfg, stop: int | None = None, nan_from: int | None = None):
        super().__init__(cfg)
        self.stop, self.nan_from = stop, nan_from

    def next(self):
        if self.stop is not None and self.count + 1 == self.stop:
            raise _StopAt(self.count + 1)
        batch = super().next()
        if self.nan_from is not None and self.count >= self.nan_from:
            batch["query"]["actions"] = np.full_like(batch["query"]["actions"], np.nan)
        return batch


def test_loss_decreases_on_fixed_batch():
    mesh = shd.make_mesh()
    abstract = jax.eval_shape(lambda: init_state(CFG))
    sharding = shd.state_shardings(abstract, mesh, CFG.train.param_sharding)
    state = jax.jit(lambda: init_state(CFG), out_shardings=sharding)()
    step = compile_train_step(CFG, mesh, sharding)
    batch = shd.put_batch(CFG.fake_batch(seed=123), mesh)
    key = np.asarray(state.rng)  # host copy: the device state is donated each step
    losses = []
    for _ in range(30):
        # the same step key every time: the same flow times and noise, so the loss is a deterministic
        # function of the params and losses[i] is exactly comparable to losses[0]
        state, metrics = step(state.replace(rng=jax.device_put(key, sharding.rng)), batch)
        losses.append(float(metrics["loss"]))
    assert np.all(np.isfinite(losses)), losses
    assert int(state.step) == 30 and int(state.nonfinite_step) == -1
    assert losses[-1] < 0.75 * losses[0], f"loss did not decrease on a fixed batch: {losses}"
    assert np.mean(losses[-5:]) < np.mean(losses[:5]), losses


def test_checkpoint_round_trip(run8):
    workdir, state, history = run8
    assert int(state.step) == 8
    assert [h["step"] for h in history] == [2, 4, 6, 8]
    assert _steps(workdir / "metrics.jsonl") == [2, 4, 6, 8]
    assert RunCheckpoints(workdir, create=False).all_steps() == [4, 8]
    cfg, params, normalizer, step = load_trained(workdir)
    assert step == 8 and cfg == CFG and normalizer is None
    assert_trees_equal(params, state.params)
    # one step directory resolves too, and gives that step's (different) params
    _, params4, _, step4 = load_trained(workdir / "checkpoints" / "4")
    assert step4 == 4
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(params4), leaves(params)))


def test_exact_resume_after_interruption(run8, tmp_path, monkeypatch):
    _, reference, _ = run8
    workdir = tmp_path / "b"
    # first call dies while fetching step 5's batch, after the step-4 checkpoint
    monkeypatch.setattr(train_mod, "make_source", lambda cfg: _FaultySource(cfg, stop=5))
    with pytest.raises(_StopAt):
        train(CFG, workdir, progress=False)
    monkeypatch.undo()
    assert RunCheckpoints(workdir, create=False).all_steps() == [4]
    assert _steps(workdir / "metrics.jsonl") == [2, 4]
    state, history = train(CFG, workdir, progress=False)
    assert int(state.step) == 8 and [h["step"] for h in history] == [6, 8]
    assert_trees_equal(state.params, reference.params)
    assert_trees_equal(state.opt_state, reference.opt_state)
    np.testing.assert_array_equal(np.asarray(state.rng), np.asarray(reference.rng))
    steps = _steps(workdir / "metrics.jsonl")
    assert steps == [2, 4, 6, 8] and len(steps) == len(set(steps))
    # the losses logged across the resume match the uninterrupted run's log exactly
    ref_log = [json.loads(l)["loss"] for l in (run8[0] / "metrics.jsonl").read_text().splitlines()]
    assert [json.loads(l)["loss"] for l in (workdir / "metrics.jsonl").read_text().splitlines()] == ref_log
    # training again to the same length is a no-op that returns the restored state
    again, history = train(CFG, workdir, progress=False)
    assert history == [] and int(again.step) == 8
    assert_trees_equal(again.params, reference.params)


class _ClockSource(FakeSource):
    """FakeSource whose every batch costs one second of a fake clock (no sleeping)."""

    now = 0.0

    def next(self):
        _ClockSource.now += 1.0
        return super().next()


def test_max_seconds_checkpoints_where_it_stopped_and_resumes_exactly(run8, tmp_path, monkeypatch):
    _, reference, _ = run8
    monkeypatch.setattr(train_mod, "make_source", _ClockSource)
    monkeypatch.setattr(train_mod.time, "perf_counter", lambda: _ClockSource.now)
    state, history = train(CFG, tmp_path / "t", progress=False, max_seconds=2.5)
    assert int(state.step) == 3 and history[-1]["step"] == 3  # batch 3 is fetched at second 3 > 2.5
    assert RunCheckpoints(tmp_path / "t", create=False).all_steps() == [3]
    monkeypatch.undo()
    state, _ = train(CFG, tmp_path / "t", progress=False)
    assert int(state.step) == 8
    assert_trees_equal(state.params, reference.params)
    with pytest.raises(ValueError, match="max_seconds=0"):
        train(CFG, tmp_path / "u", progress=False, max_seconds=0)


def test_resume_trims_metrics_logged_after_the_checkpoint(run8, tmp_path):
    """A run killed after logging step 6 (but before checkpointing it) leaves no duplicate on resume."""
    workdir = tmp_path / "c"
    shutil.copytree(run8[0], workdir)
    shutil.rmtree(workdir / "checkpoints" / "8")
    state, history = train(CFG, workdir, progress=False)
    assert [h["step"] for h in history] == [6, 8]
    assert _steps(workdir / "metrics.jsonl") == [2, 4, 6, 8]
    assert_trees_equal(state.params, run8[1].params)


def test_architecture_and_config_mismatch_refused(run8, tmp_path):
    workdir, _, _ = run8
    other_arch = state_cfg("model.hidden_dim=48")
    meta, _, _ = load_meta(workdir)
    with pytest.raises(ValueError, match=r"architecture.*model\.hidden_dim: 32 != 48"):
        check_architecture(meta["config"], other_arch)
    check_architecture(meta["config"], CFG)  # same architecture: fine
    check_architecture(meta["config"], state_cfg("model.obs.image_chunk=8"))  # how images are batched: not architecture
    # train refuses a work dir written with another config, naming the field, before touching it
    before = sorted(p.name for p in (workdir / "checkpoints").iterdir())
    with pytest.raises(ValueError, match=r"model\.hidden_dim: 32 != 48"):
        train(other_arch, workdir, progress=False)
    with pytest.raises(ValueError, match=r"train\.learning_rate: 0\.001 != 0\.002"):
        train(state_cfg("train.learning_rate=0.002"), workdir, progress=False)
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == before
    assert json.loads((workdir / "config.json").read_text())["model"]["hidden_dim"] == 32
    # with config.json gone the architecture check on the checkpoint itself still refuses
    copy = tmp_path / "copy"
    shutil.copytree(workdir, copy)
    (copy / "config.json").unlink()
    with pytest.raises(ValueError, match=r"architecture.*model\.hidden_dim: 32 != 48"):
        train(other_arch, copy, progress=False)


def test_config_written_before_a_field_existed_resumes(run8, tmp_path):
    """A saved config lacking fields added since still matches where they count as what it ran with: a
    model field at its default, train.flat_update as the per-leaf update that predates it (a flat run is
    refused, naming the field). Checked in the work dir and on the checkpoint."""
    import dataclasses

    from configs.schema import ModelConfig

    default = ModelConfig()
    field = next(f.name for f in dataclasses.fields(ModelConfig) if getattr(CFG.model, f.name) == getattr(default, f.name))
    meta, _, _ = load_meta(run8[0])
    old = json.loads(json.dumps(meta["config"]))
    del old["train"]["flat_update"], old["model"][field]
    check_architecture(old, CFG)
    workdir = tmp_path / "run"
    workdir.mkdir()
    (workdir / "config.json").write_text(json.dumps(old))
    train_mod._check_workdir_config(state_cfg("train.flat_update=false"), workdir)
    with pytest.raises(ValueError, match=r"train\.flat_update: False != True"):
        train_mod._check_workdir_config(CFG, workdir)
    old["train"]["velocity_kernels"] = "fused"  # a field that no longer exists is still refused, by name
    (workdir / "config.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"unknown fields \['velocity_kernels'\] for TrainConfig"):
        train_mod._check_workdir_config(CFG, workdir)


def test_resolve_checkpoint_errors(run8, tmp_path):
    workdir, _, _ = run8
    assert resolve_checkpoint(workdir) == (workdir, 8)
    assert resolve_checkpoint(workdir / "checkpoints" / "4") == (workdir, 4)
    with pytest.raises(ValueError, match="does not exist"):
        resolve_checkpoint(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a training work dir"):
        resolve_checkpoint(tmp_path / "plain")
    (tmp_path / "empty" / "checkpoints").mkdir(parents=True)
    with pytest.raises(ValueError, match="no finished checkpoint"):
        resolve_checkpoint(tmp_path / "empty")
    with pytest.raises(ValueError, match="no finished checkpoint"):
        load_trained(tmp_path / "empty")

    # partial steps: an orbax temporary (what a killed save leaves), and a step without its commit marker
    run = tmp_path / "run"
    shutil.copytree(workdir, run)
    tmp_step = run / "checkpoints" / "12.orbax-checkpoint-tmp-1700000000000000"
    shutil.copytree(run / "checkpoints" / "8", tmp_step)
    (tmp_step / COMMIT_FILE).unlink()
    with pytest.raises(ValueError, match="partial or unfinished"):
        resolve_checkpoint(tmp_step)
    assert resolve_checkpoint(run) == (run, 8)  # the temporary is not a step
    assert tmp_step.exists(), "a read-only look at a run must not delete an in-flight save's temporary"
    (run / "checkpoints" / "8" / COMMIT_FILE).unlink()
    with pytest.raises(ValueError, match="partial or unfinished"):
        resolve_checkpoint(run / "checkpoints" / "8")
    # a work dir skips the uncommitted step and uses the newest committed one
    assert resolve_checkpoint(run) == (run, 4)
    assert load_trained(run)[3] == 4
    assert resolve_checkpoint(run / "checkpoints" / "4") == (run, 4)


def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(run8, tmp_path, monkeypatch):
    workdir = tmp_path / "nan"
    # NaN actions from step 5 on; the loop notices at the step-6 log point
    monkeypatch.setattr(train_mod, "make_source", lambda cfg: _FaultySource(cfg, nan_from=5))
    with pytest.raises(NonFiniteLossError, match=r"non-finite at step 5\b.*Last good checkpoint: step 4") as err:
        train(CFG, workdir, progress=False)
    assert str(workdir / "checkpoints") in str(err.value)
    monkeypatch.undo()
    ckpts = RunCheckpoints(workdir, create=False)
    assert ckpts.all_steps() == [4]
    assert _steps(workdir / "metrics.jsonl") == [2, 4]  # nothing logged for the NaN steps
    _, params, _, step = load_trained(workdir)
    assert step == 4
    assert all(np.all(np.isfinite(x)) for x in leaves(params))
    # step 4 of this run is step 4 of the clean run (same data up to there)
    _, clean4, _, _ = load_trained(run8[0] / "checkpoints" / "4")
    assert_trees_equal(params, clean4)
    abstract = jax.eval_shape(lambda: init_state(CFG))
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    state, meta = ckpts.restore(4, abstract_like(abstract, jax.tree.map(lambda _: device, abstract)))
    assert int(state.step) == 4 and int(state.nonfinite_step) == -1 and meta["data_state"] == {"count": 4}


def test_nan_before_first_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(train_mod, "make_source", lambda cfg: _FaultySource(cfg, nan_from=1))
    with pytest.raises(NonFiniteLossError, match=r"non-finite at step 1\b; no checkpoint was written yet"):
        train(CFG, tmp_path / "nan1", progress=False)


def test_trim_metrics_drops_later_and_cut_short_lines(tmp_path):
    from tpflow_jax.train import _trim_metrics

    log = tmp_path / "metrics.jsonl"
    log.write_text('{"step": 2, "loss": 1.0}\n{"step": 4, "loss": 0.9}\n{"step": 6, "loss": 0.8}\n{"step": 8, "lo')
    _trim_metrics(log, 4)
    assert log.read_text() == '{"step": 2, "loss": 1.0}\n{"step": 4, "loss": 0.9}\n'


def _two_small_steps(*extra: str):
    """(config, initial state, state after 1 step, after 2) of the smallest model (CFM path, one velocity
    block, no text encoder: a cheap extra train-step compile) with train.ema_decay=0.5, on one fixed batch."""
    from tpflow_jax.train import train_step

    cfg = state_cfg("train.ema_decay=0.5", *EMA_MODEL, *extra)
    state = init_state(cfg)
    batch = jax.tree.map(jax.numpy.asarray, cfg.fake_batch(seed=5))
    step = jax.jit(lambda s, b: train_step(cfg, s, b))
    s1, m1 = step(state, batch)
    s2, _ = step(s1, batch)
    return cfg, state, (s1, m1), s2


@pytest.fixture(scope="module")
def small_steps():
    return _two_small_steps()  # the default flat update


def test_ema_tracks_the_params(small_steps):
    """With train.ema_decay=d, ema <- d * ema + (1 - d) * params after every update (every param leaf)."""
    _, state, (s1, _), s2 = small_steps
    for e0, p1, p2, e2 in zip(*(jax.tree.leaves(t) for t in (state.ema_params, s1.params, s2.params, s2.ema_params))):
        e1 = 0.5 * e0 + 0.5 * p1
        np.testing.assert_allclose(e2, 0.5 * e1 + 0.5 * p2, rtol=1e-5, atol=1e-7)
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s2.ema_params), jax.tree.leaves(s2.params)))


def test_flat_update_takes_the_tree_updates_steps(small_steps):
    """train.flat_update (clip + AdamW over one raveled vector) gives the per-leaf update's params, EMA and
    gradient norm; only its optimizer state is laid out flat."""
    _, _, (f1, fm1), f2 = small_steps
    assert small_steps[0].train.flat_update
    _, _, (t1, tm1), t2 = _two_small_steps("train.flat_update=false")
    np.testing.assert_allclose(float(fm1["grad_norm"]), float(tm1["grad_norm"]), rtol=1e-5)
    for tree, flat in ((t2.params, f2.params), (t2.ema_params, f2.ema_params)):
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(flat)):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-7)
    n = sum(x.size for x in jax.tree.leaves(f2.params))
    assert {x.shape for x in jax.tree.leaves(f2.opt_state) if x.ndim} == {(n,)}  # AdamW's moments: one vector each
    assert len(jax.tree.leaves(t2.opt_state)) > len(jax.tree.leaves(f2.opt_state))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(t1.params), jax.tree.leaves(t2.params)))


def test_bfloat16_compute_dtype_runs_the_model_in_bfloat16_around_float32_params():
    """train.compute_dtype=bfloat16 (mixed precision): the model's dots run in bf16, the loss and the
    gradients stay close to float32's on the same params and batch, and the gradients, the updated params
    and the optimizer state stay float32, and so do the embedding tables whose gradient is a scatter-add
    (the tiny config's full TP-Flow path)."""
    import re

    from tpflow_jax.model import api
    from tpflow_jax.objective import compute_loss
    from tpflow_jax.train import train_step

    cfgs = {dt: state_cfg(f"train.compute_dtype={dt}") for dt in ("float32", "bfloat16")}
    params = api.init_params(CFG, jax.random.PRNGKey(0))
    batch = jax.tree.map(jax.numpy.asarray, CFG.fake_batch(seed=3))
    grad = {dt: jax.value_and_grad(lambda p, b, c=c: compute_loss(c, p, b, jax.random.PRNGKey(1)), has_aux=True)
            for dt, c in cfgs.items()}
    both = jax.jit(lambda p, b: {dt: fn(p, b) for dt, fn in grad.items()})
    hlo = jax.jit(grad["bfloat16"]).lower(params, batch).as_text()
    dots = re.findall(r"stablehlo.dot_general.*?-> tensor<[0-9x]*(\w+)>", hlo)
    assert dots.count("bf16") > 0.9 * len(dots), dots  # the rest: the losses' and MLP_s's float32 ones
    scatters = re.findall(r'"stablehlo.scatter".*?-> tensor<[0-9x]*(\w+)>', hlo, re.S)
    assert scatters and set(scatters) == {"f32"}  # the embedding gradients (slow in bf16 on GPUs)
    out = both(params, batch)
    (l32, _), g32 = out["float32"]
    (l16, _), g16 = out["bfloat16"]
    assert abs(float(l16) - float(l32)) < 1e-2 * abs(float(l32))
    assert {x.dtype for x in jax.tree.leaves(g16)} == {np.dtype(np.float32)}
    a, b = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (g32, g16))
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99
    stepped, _ = jax.eval_shape(lambda s, b: train_step(cfgs["bfloat16"], s, b), init_state(CFG), batch)
    assert {x.dtype for x in jax.tree.leaves((stepped.params, stepped.opt_state)) if x.ndim} == {np.dtype(np.float32)}


def test_opening_a_run_read_only_logs_no_warning(tmp_path, caplog):
    """Evaluations open runs read-only several times each; orbax's two notices about it are not shown."""
    run = RunCheckpoints(tmp_path, keep=1)
    run.save(1, {"w": np.zeros(2, np.float32)}, {"step": 1})
    with caplog.at_level(logging.WARNING):
        assert RunCheckpoints(tmp_path, create=False).all_steps() == [1]
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
