"""The fused Pallas velocity block (an issue-5 experiment, bench/fused_block.py): the Flax block's numbers, and
kernels that lower for a GPU. On the CPU the kernels run in Pallas' interpreter."""
import json

import jax
import jax.numpy as jnp
import pytest

from tests.helpers.common import bench_module
from tpflow_jax.model.fused_block import fused_block, fused_linear, pack_block

DIM, HEADS, KEYS = 64, 4, 3  # 3 keys: padded to 4 inside the kernels


@pytest.fixture(scope="module")
def bench():
    return bench_module("fused_block")


def test_fused_block_is_the_flax_block(bench):
    module, [(params, folded)] = bench.random_blocks(DIM, HEADS, KEYS, 4, 1)
    y = jax.random.normal(jax.random.PRNGKey(5), (2, DIM))
    packed = pack_block(folded)
    for mask in (None, jnp.array([[True, True, False], [True, False, True]]), jnp.array([True, False, True])):
        want, want_gate = module.apply({"params": params}, y, folded, mask)
        got, gate = fused_block(params, packed, y, mask, interpret=True)
        assert got.shape == want.shape and float(jnp.abs(got - want).max()) < 1e-4 * float(jnp.abs(want).max())
        assert float(jnp.abs(gate - want_gate).max()) < 1e-5
    with pytest.raises(ValueError, match=r"logit_w.shape=\(2, 64, 4, 3\)"):  # a batched (per-query) cache
        pack_block(jax.tree.map(lambda x: jnp.stack([x, x]), folded))
    with pytest.raises(ValueError, match="K=12"):
        fused_linear(jnp.ones((1, 12)), jnp.ones((12, 8)), jnp.ones(8), interpret=True)


def test_fused_block_lowers_to_five_triton_kernels_for_a_gpu(bench):
    """Lowered for CUDA on any machine: the Pallas -> Triton lowering runs here; compiling the kernels needs a GPU."""
    _, [(params, folded)] = bench.random_blocks(DIM, HEADS, KEYS, 4, 1)
    lowered = jax.jit(fused_block).trace(params, pack_block(folded), jnp.zeros((1, DIM))).lower(
        lowering_platforms=("cuda",))
    assert lowered.as_text().count("__gpu$xla.gpu.triton") == 5


def test_fused_block_bench_writes_both_variants(bench, tmp_path, capsys, monkeypatch):
    out = tmp_path / "fused.json"
    assert bench.main(["--dim", str(DIM), "--heads", str(HEADS), "--keys", str(KEYS), "--blocks", "2", "--steps", "2",
                       "--calls", "2", "--dtypes", "float32", "--block-n", "16,32", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["complete"] and [(r["variant"], r["block_n"], r["interpret"]) for r in result["records"]] == [
        ("xla", None, False), ("fused", 16, True), ("fused", 32, True)]
    for r in result["records"]:
        assert r["max_abs_diff"] < 1e-4 * r["output_max_abs"] and r["median_ms"] > 0
    assert "interpreted" in capsys.readouterr().out

    def no_kernels(*args, **kwargs):
        raise RuntimeError("fused_block: this jax has no Pallas Triton backend")

    monkeypatch.setattr(bench, "fused_block", no_kernels)  # a variant that does not build is recorded, not fatal
    assert bench.main(["--dim", str(DIM), "--heads", str(HEADS), "--keys", str(KEYS), "--blocks", "1", "--steps", "1",
                       "--calls", "2", "--dtypes", "float32", "--block-n", "16", "--out", str(out)]) == 0
    xla, fused = json.loads(out.read_text())["records"]
    assert "error" not in xla and fused["error"].startswith("RuntimeError: fused_block: this jax has no Pallas")
    assert "| fused | 16 | float32 | 1 | RuntimeError" in capsys.readouterr().out
    for flag, value in (("--dtypes", "float16"), ("--block-n", "24")):
        with pytest.raises(SystemExit):
            bench.parse_args([flag, value])
        assert f"{flag}={value}" in capsys.readouterr().err


def test_pallas_velocity_kernels_give_the_xla_chunk():
    """ModelConfig.velocity_kernels="pallas": the one-task folded cache also carries the packed blocks, and the
    sampler's chunk (4 queries: fused kernels, interpreted here) is the XLA one's, on the same parameters."""
    import numpy as np

    from configs import get_config
    from tpflow_jax.model import api
    from tpflow_jax.sampling import make_sampler, sample_chunk

    cfg = get_config("tiny", ["model.obs.use_image=false"])
    cfg_pallas = get_config("tiny", ["model.obs.use_image=false", "model.velocity_kernels=pallas"])
    rng = np.random.default_rng(0)  # MLP_gate's fc2 starts at zero, which would hide the modulation
    params = jax.tree.map(lambda x: x + jnp.asarray(0.3 * rng.standard_normal(x.shape), x.dtype),
                          api.init_params(cfg, jax.random.PRNGKey(0)))
    support, obs = (jax.tree.map(jnp.asarray, t) for t in (cfg.fake_support(2), cfg.fake_obs(4)))
    noise = jax.random.normal(jax.random.PRNGKey(3), (4, cfg.model.horizon, cfg.model.action_dim))
    chunks = []
    for c in (cfg, cfg_pallas):
        sampler = make_sampler(c)
        cache = sampler.encode_support(params, support)
        assert all(("pallas" in f) == (c is cfg_pallas) for f in cache["context"]["folded"])
        chunks.append(sampler.sample_actions_with_noise(params, cache, obs, noise))
        program = str(jax.make_jaxpr(lambda p, ca, o, n, c=c: sample_chunk(c, p, ca, o, None, n))(params, cache, obs, noise))
        assert program.count("pallas_call") == (5 * c.model.velocity_blocks if c is cfg_pallas else 0)
    assert float(jnp.abs(chunks[0]).max()) > 0.1
    np.testing.assert_allclose(chunks[1], chunks[0], rtol=1e-4, atol=1e-4)
