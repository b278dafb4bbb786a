"""Checkpoint -> torch export: JAX vs torch parity for every variant, the exported folder's round trip
(CLI, support file, a process without jax), the action queue, torch.export, and bad inputs.

Weights are random in every layer (tests/helpers/checkpoints.py), inputs are fake, noise is shared.
"""
import dataclasses
import json
import subprocess

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from configs import VARIANTS, get_config, make_variant  # noqa: E402
from tests.helpers.checkpoints import write_checkpoint, write_demo_dataset  # noqa: E402
from tests.helpers.export_cases import CASES, SAME_AS_TPFLOW, STATE_ONLY, noise_for, policies  # noqa: E402
from tests.helpers.common import PYTHON, subprocess_env  # noqa: E402
from tpflow_jax import export_format as fmt  # noqa: E402
from tpflow_jax import safetensors_io  # noqa: E402
from tpflow_jax.cli import main  # noqa: E402
from tpflow_jax.torch_policy import TPFlowTorch, TPFlowTorchPolicy  # noqa: E402
from tpflow_jax.torch_policy.weights import flax_weights, load_flax_weights  # noqa: E402

TOL = 1e-5  # max |JAX - torch| in float32, the bound


def assert_close(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.shape == y.shape, k
        if x.dtype == bool:
            assert np.array_equal(x, y), k
        else:
            assert np.max(np.abs(x.astype(np.float64) - y)) <= TOL, (k, np.max(np.abs(x - y)))


def test_every_variant_is_covered():
    assert set(CASES) | set(SAME_AS_TPFLOW) == set(VARIANTS)
    base = get_config("tiny")
    for v in SAME_AS_TPFLOW:
        assert make_variant(base, v, v).model == make_variant(base, "tpflow", v).model


@pytest.mark.parametrize("variant", sorted(CASES))
def test_jax_and_torch_agree(variant, tmp_path):
    jp, tp = policies(variant)
    cfg = jp.cfg
    if cfg.model.uses_support:
        demos = jp.fake_support(2, seed=3)
        jp.set_support(demos)
        tp.set_support(demos)
    prototypes_prior = jp.support_tensors()  # prototypes, prior mu/sigma and the velocity blocks' K/V
    assert {"prior_mu", "prior_sigma"} <= set(prototypes_prior)
    assert_close(prototypes_prior, tp.support_tensors())
    batch, noise = jp.fake_batch(2, seed=1), noise_for(cfg, 2)
    chunk = jp.predict_action_chunk(batch, noise)
    assert chunk.shape == (2, cfg.model.horizon, cfg.model.action_dim) and np.all(np.isfinite(chunk))
    assert np.max(np.abs(chunk - tp.predict_action_chunk(batch, torch.from_numpy(noise)).numpy())) <= TOL
    # the comparison is sensitive: other noise (and another support set) move the chunk far more than TOL
    assert np.max(np.abs(chunk - jp.predict_action_chunk(batch, noise_for(cfg, 2, seed=1)))) > 1e-2
    if cfg.model.uses_support:  # a support file loaded back (and folded, for TP-Flow) gives the same chunk
        jp.save_prototypes(tmp_path / "p.safetensors")
        jp.load_prototypes(tmp_path / "p.safetensors")
        gated = cfg.model.context == "prototypes" and cfg.model.modulation == "gated_adaln"
        assert ("folded" in jp.support_cache["context"]) == gated
        assert np.max(np.abs(chunk - jp.predict_action_chunk(batch, noise))) <= TOL
        tp.set_support(tp.fake_support(1, seed=4))
        assert np.max(np.abs(chunk - tp.predict_action_chunk(batch, noise).numpy())) > 1e-3


# ---- the exported folder ----
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """tpflow (image path) checkpoint -> `tpflow-jax export --support` -> folder; the JAX reference chunk."""
    jp, _ = policies("tpflow")
    tmp = tmp_path_factory.mktemp("export")
    workdir = write_checkpoint(jp.cfg, tmp / "run", jp.params, jp.normalizer)
    demos = jp.fake_support(3, seed=7)
    data = write_demo_dataset(tmp / "demos", demos, "ee", jp.cfg.model.obs.image_size)
    out = tmp / "policy"
    code = main(["export", "--checkpoint", str(workdir), "--out", str(out), "--support", str(data),
                 "--shots", "2", "--action-mode", "ee", "--n-action-steps", "3"])
    assert code == 0
    batch, noise = jp.fake_batch(2, seed=1), noise_for(jp.cfg, 2)
    jp.set_support(demos[:2])
    return {"dir": out, "workdir": workdir, "tmp": tmp, "batch": batch, "noise": noise,
            "chunk": jp.predict_action_chunk(batch, noise), "support": jp.support_tensors()}


def test_export_folder_layout(exported):
    out = exported["dir"]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [fmt.CONFIG_FILE, fmt.WEIGHTS_FILE, fmt.NORMALIZATION_FILE, fmt.SUPPORT_FILE])
    config = json.loads((out / fmt.CONFIG_FILE).read_text())
    assert config["format_version"] == fmt.FORMAT_VERSION and config["variant"] == "tiny_tpflow"
    assert (config["chunk_size"], config["n_action_steps"], config["action_mode"]) == (8, 3, "ee")
    assert config["support"]["shots"] == 2 and config["support"]["task"] == exported["batch"]["task"][0]
    jp, _ = policies("tpflow")
    weights, meta = safetensors_io.load_file(out / fmt.WEIGHTS_FILE)
    assert meta["naming"] == "flax" and sorted(weights) == sorted(jp.flat_params)
    assert all(np.array_equal(weights[k], jp.flat_params[k]) for k in weights)
    assert not list(out.parent.glob(f".{out.name}.tmp-*"))


def test_round_trip_matches_jax(exported):
    tp = TPFlowTorchPolicy.from_pretrained(exported["dir"])
    assert tp.n_action_steps == 3 and tp.support_task == exported["batch"]["task"][0]
    assert_close(exported["support"], tp.support_tensors())  # the precomputed support set, loaded
    chunk = tp.predict_action_chunk(exported["batch"], exported["noise"]).numpy()
    assert np.max(np.abs(chunk - exported["chunk"])) <= TOL
    jp, _ = policies("tpflow")
    assert all(np.array_equal(v, jp.flat_params[k]) for k, v in flax_weights(tp.model).items())
    # the torch policy encodes the same demonstrations itself and gets the same cache
    tp.set_support(jp.fake_support(3, seed=7)[:2])
    assert_close(exported["support"], tp.support_tensors())


def test_torch_policy_runs_without_jax(exported, tmp_path):
    """A fresh process loads the folder and samples with torch alone; jax is never imported."""
    np.savez(tmp_path / "in.npz", state=exported["batch"]["observation.state"],
             image=exported["batch"]["observation.images.front"], noise=exported["noise"])
    script = f"""
import sys, numpy as np
from tpflow_jax.torch_policy import TPFlowTorchPolicy
p = TPFlowTorchPolicy.from_pretrained({str(exported["dir"])!r})
x = np.load({str(tmp_path / "in.npz")!r})
batch = {{"observation.state": x["state"], "observation.images.front": x["image"], "task": {exported["batch"]["task"]!r}}}
np.save({str(tmp_path / "out.npy")!r}, p.predict_action_chunk(batch, x["noise"]).numpy())
assert "jax" not in sys.modules and "flax" not in sys.modules, sorted(m for m in sys.modules if "jax" in m)
"""
    subprocess.run([PYTHON, "-c", script], check=True, env=subprocess_env(), timeout=120)
    assert np.max(np.abs(np.load(tmp_path / "out.npy") - exported["chunk"])) <= TOL


def test_prototype_files_cross_between_jax_and_torch(exported, tmp_path):
    jp, tp = policies("tpflow")
    jp.set_support(jp.fake_support(2, seed=9))
    jp.save_prototypes(tmp_path / "p.safetensors")
    tp.load_prototypes(tmp_path / "p.safetensors")
    batch, noise = exported["batch"], exported["noise"]
    assert np.max(np.abs(jp.predict_action_chunk(batch, noise) - tp.predict_action_chunk(batch, noise).numpy())) <= TOL
    other = TPFlowTorch(jp.cfg)
    load_flax_weights(other, {k: v + 1e-3 for k, v in jp.flat_params.items()}, "other")
    with pytest.raises(ValueError, match="computed with other weights"):
        TPFlowTorchPolicy(other).load_prototypes(tmp_path / "p.safetensors")


def test_instruction_encoded_once_per_task_on_both_policies(monkeypatch):
    """predict_action_chunk reuses the instruction's features across chunks (one text-encoder call per
    distinct instruction batch) and gives the chunk of the uncached path (tokens into the encoder)."""
    jp, tp = policies("no_gate")
    batch = tp.fake_batch(2)
    other = dict(batch, task=["another instruction"] * 2)
    noise = noise_for(tp.cfg, 2)
    for policy in (jp, tp):
        policy.set_support(policy.fake_support(2))
        policy._text_cache.clear()  # the policies are shared with earlier tests
        calls = []
        encode = policy._encode_text
        monkeypatch.setattr(policy, "_encode_text", lambda tokens: calls.append(1) or encode(tokens))
        chunks = [np.asarray(policy.predict_action_chunk(b, noise)) for b in (batch, batch, other, batch)]
        assert len(calls) == 2  # `batch`'s instruction once, `other`'s once
        np.testing.assert_array_equal(chunks[0], chunks[1])
        np.testing.assert_array_equal(chunks[0], chunks[3])
        assert np.max(np.abs(chunks[2] - chunks[0])) > 1e-4  # the instruction still matters
    with torch.inference_mode():
        uncached = tp.model.sample(tp.support_cache, tp.observation(batch), tp._asarray(noise, np.float32))
    st = tp._stats_np
    expected = uncached.numpy() * st["action_std"] + st["action_mean"]
    assert np.max(np.abs(expected - chunks[0])) <= TOL


def test_select_action_queue_and_reset():
    _, tp = policies("no_gate")
    twin, ref = (TPFlowTorchPolicy(tp.model, tp.normalizer, n_action_steps=3, seed=5) for _ in range(2))
    demos, batch = tp.fake_support(2), tp.fake_batch(2)
    twin.set_support(demos)
    ref.set_support(demos)
    for _ in range(2):  # two chunks, 3 actions each, from the same noise stream (same seed)
        chunk = ref.predict_action_chunk(batch)
        for t in range(3):
            assert torch.equal(twin.select_action(batch), chunk[:, t])
    twin.select_action(batch)  # starts a third chunk, leaves 2 queued
    assert twin.queued_actions == 2
    twin.reset()
    assert twin.queued_actions == 0


def test_compile_mode_samples_through_torch_compile_and_warmup_keeps_the_queue(monkeypatch):
    """compile_mode hands the sampler to torch.compile in that mode. torch.compile is replaced by a
    recording pass-through: a real compile of this model takes minutes on the CI CPU (the compiled and
    CUDA-graph chunks are checked against eager in bench/export_latency.py, 1.2e-4 on an H200)."""
    calls = []

    def recording_compile(fn, mode):
        calls.append(("compile", mode))
        return lambda *args: (calls.append(("call", mode)), fn(*args))[1]

    monkeypatch.setattr(torch, "compile", recording_compile)
    _, tp = policies("no_gate")
    twin = TPFlowTorchPolicy(tp.model, tp.normalizer, n_action_steps=3, seed=5, compile_mode="reduce-overhead")
    ref = TPFlowTorchPolicy(tp.model, tp.normalizer, n_action_steps=3, seed=5)
    assert calls == [("compile", "reduce-overhead")]
    demos, batch = tp.fake_support(2), tp.fake_batch(1)
    twin.set_support(demos)
    ref.set_support(demos)
    twin.warmup(batch)  # three zero-noise chunks through the compiled sampler; queue and generator untouched
    assert calls[1:] == [("call", "reduce-overhead")] * 3 and twin.queued_actions == 0
    assert torch.equal(twin.predict_action_chunk(batch), ref.predict_action_chunk(batch))
    with pytest.raises(ValueError, match=r"compile_mode: 'cuda-graphs'; expected None \(eager\) or one of"):
        TPFlowTorchPolicy(tp.model, tp.normalizer, compile_mode="cuda-graphs")


def test_torch_export_program(tmp_path):
    """The online path (observation encoder + ODE, support cache baked in) as a .pt2 program, dynamic batch."""
    if not hasattr(torch, "export"):
        pytest.skip(f"torch {torch.__version__} has no torch.export")
    from tpflow_jax.torch_policy.program import export_program, load_program, program_inputs
    from tpflow_jax.torch_policy.weights import random_weights

    cfg = get_config("tiny", STATE_ONLY + ["model.obs.text_mode=none", "flow.ode_steps=2"])
    model = TPFlowTorch(cfg)
    random_weights(model)
    tp = TPFlowTorchPolicy(model)
    tp.set_support(tp.fake_support(2))
    export_program(tp, tmp_path / fmt.PROGRAM_FILE)
    program = load_program(tmp_path / fmt.PROGRAM_FILE)
    for b in (1, 3):
        batch, noise = tp.fake_batch(b, seed=b), torch.from_numpy(noise_for(cfg, b))
        expected = tp.predict_action_chunk(batch, noise)
        assert torch.allclose(program(program_inputs(tp, batch), noise), expected, atol=1e-6, rtol=0)


# ---- bad input ----
def test_bad_batches_name_what_was_expected():
    jp, tp = policies("tpflow")
    tp.set_support(tp.fake_support(1))
    jp.set_support(jp.fake_support(1))
    good = tp.fake_batch(2)
    cases = [
        ({k: v for k, v in good.items() if k != "observation.state"}, r"missing keys \['observation.state'\]"),
        ({**{k: v for k, v in good.items() if k != "observation.images.front"},
          "observation.images.wrist": good["observation.images.front"]}, r"camera keys are \['observation.images.wrist'\]"),
        ({**good, "observation.images.front": np.zeros((2, 48, 48, 3), np.uint8)},
         r"expected \(2, 32, 32, 3\) uint8.*model.obs.image_size=32"),
        ({**good, "observation.state": np.zeros((2, 9), np.float32)}, r"expected \(B, 10\) \(model.obs.state_dim=10\)"),
        ({**good, "observation.state": np.full((2, 10), np.nan, np.float32)}, "NaN or inf"),
        ({**good, "task": ["a"]}, r"a list of 2 strs"),
    ]
    for policy in (jp, tp):
        for batch, match in cases:
            with pytest.raises(ValueError, match=match):
                policy.predict_action_chunk(batch)
        with pytest.raises(ValueError, match=r"noise: shape \(2, 8\); expected \(2, 8, 7\)"):
            policy.predict_action_chunk(good, np.zeros((2, 8), np.float32))
    # torch tensors, and channels-first float images in [0, 1] (LeRobot datasets), give the same chunk
    noise = noise_for(tp.cfg, 2)
    expected = tp.predict_action_chunk(good, noise)
    tensors = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in good.items()}
    assert torch.equal(tp.predict_action_chunk(tensors, torch.from_numpy(noise)), expected)
    chw = {**good, "observation.images.front": good["observation.images.front"].transpose(0, 3, 1, 2) / 255.0}
    assert np.max(np.abs(tp.predict_action_chunk(chw, noise).numpy() - expected.numpy())) < 1e-4


def test_bad_support_sets():
    _, tp = policies("no_gate")
    fresh = TPFlowTorchPolicy(tp.model, tp.normalizer)
    with pytest.raises(ValueError, match=r"no support set; call set_support\(demos\) or load_prototypes"):
        fresh.predict_action_chunk(fresh.fake_batch(1))
    demos = fresh.fake_support(2)
    with pytest.raises(ValueError, match="one support set is one task"):
        fresh.set_support([demos[0], {**demos[1], "task": "another task"}])
    with pytest.raises(ValueError, match=r"demos\[1\]: missing keys \['action'\]"):
        fresh.set_support([demos[0], {k: v for k, v in demos[1].items() if k != "action"}])
    with pytest.raises(ValueError, match=r"K=4 demonstrations; expected 1 <= K <= model.max_shots=3"):
        fresh.set_support(fresh.fake_support(3) + demos[:1])
    _, cfm = policies("cfm")
    with pytest.raises(ValueError, match="uses no support set"):
        cfm.set_support(demos)
    with pytest.raises(ValueError, match=r"normalizer: \{'state_mean': \(3,\)\}; expected state_mean/state_std of shape"):
        TPFlowTorchPolicy(tp.model, {**tp.normalizer, "state_mean": np.zeros(3)})


def test_newer_format_version_is_refused(exported, tmp_path):
    import shutil

    copy = tmp_path / "newer"
    shutil.copytree(exported["dir"], copy)
    config = json.loads((copy / fmt.CONFIG_FILE).read_text())
    config["format_version"] = fmt.FORMAT_VERSION + 1
    (copy / fmt.CONFIG_FILE).write_text(json.dumps(config))
    with pytest.raises(ValueError, match=rf"format_version {fmt.FORMAT_VERSION + 1} is newer than this loader, which "
                                         rf"reads up to format_version {fmt.FORMAT_VERSION}"):
        TPFlowTorchPolicy.from_pretrained(copy)
    with pytest.raises(ValueError, match="no config.json"):
        TPFlowTorchPolicy.from_pretrained(tmp_path)


def test_export_refuses_mismatch_unsupported_and_existing_out(exported, tmp_path):
    jp, _ = policies("tpflow")
    assert main(["export", "--checkpoint", str(exported["workdir"]), "--out", str(exported["dir"])]) == 2  # exists
    # a checkpoint whose stored config disagrees with its weights
    meta_config = dataclasses.asdict(dataclasses.replace(jp.cfg, model=dataclasses.replace(jp.cfg.model, hidden_dim=16)))
    bad = write_checkpoint(jp.cfg, tmp_path / "bad", jp.params, None, meta_config=meta_config)
    with pytest.raises(ValueError, match=r"weights do not match the config's architecture: shapes \(found != expected\)"):
        from tpflow_jax.export import export_policy

        export_policy(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.tmp-*"))
    config = dataclasses.asdict(jp.cfg)
    config["model"]["modulation"] = "film"
    with pytest.raises(ValueError, match=r"model.modulation='film' is not supported by the torch policy"):
        fmt.check_supported(config)


def test_safetensors_files_are_standard(tmp_path):
    tensors = {"a.b": np.arange(6, dtype=np.float32).reshape(2, 3), "m": np.array([True, False]),
               "i": np.array([[1, 2]], np.int32), "e": np.zeros((0, 4), np.uint8)}
    safetensors_io.save_file(tmp_path / "t.safetensors", tensors, {"k": "v"})
    back, meta = safetensors_io.load_file(tmp_path / "t.safetensors")
    assert meta == {"k": "v"} and all(np.array_equal(back[k], v) and back[k].dtype == v.dtype for k, v in tensors.items())
    data = (tmp_path / "t.safetensors").read_bytes()
    with pytest.raises(ValueError, match="data section"):
        safetensors_io.deserialize(data[:-4])
    st = pytest.importorskip("safetensors.numpy")  # the reference implementation, when installed
    assert all(np.array_equal(v, tensors[k]) for k, v in st.load_file(str(tmp_path / "t.safetensors")).items())
