"""The jitted sampler: shapes, determinism, noise path, and compile-once across support sets."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import VARIANTS, get_config, make_variant
from tpflow_jax import export_format as fmt
from tpflow_jax.model import api
from tpflow_jax.flow import integrate
from tpflow_jax.sampling import generate, make_sampler


# One function compiled into different programs: bit-identical on CPU; on GPUs float32 matmuls
# run in TF32, so programs that batch differently agree only to ~1e-3.
TOL = 1e-5 if jax.default_backend() == "cpu" else 5e-3


@pytest.fixture(scope="module")
def setup():
    cfg = get_config("tiny", ["model.obs.use_image=false"])
    return cfg, api.init_params(cfg, jax.random.PRNGKey(0))


def _j(tree):
    return jax.tree.map(jnp.asarray, tree)


def test_compiles_once_for_new_support_sets_and_queries(setup):
    cfg, params = setup
    sampler = make_sampler(cfg, max_traces=1)
    for seed in range(3):  # new support sets and new observations of the same shapes
        cache = sampler.encode_support(params, _j(cfg.fake_support(1 + seed % cfg.model.max_shots, seed=seed)))
        actions = sampler.sample_actions(params, cache, _j(cfg.fake_obs(4, seed=seed)), jax.random.PRNGKey(seed))
        assert actions.shape == (4, cfg.model.horizon, cfg.model.action_dim)
        assert bool(jnp.isfinite(actions).all())
    programs = sampler.sample_actions_pruned.programs()  # what sample_actions runs (pruning.py)
    assert sampler.encode_support_jit._cache_size() == 1 and [p._cache_size() for p in programs] == [1]


def _main_args(lowered) -> int:
    """Arguments of a lowered program's entry: the leaves XLA keeps after pruning the unread ones."""
    return lowered.as_text().split("func.func public @main(", 1)[1].split("->", 1)[0].count("%arg")


def test_chunks_hand_over_only_the_leaves_they_read(setup):
    """sample_actions hands the chunk exactly the parameter and cache leaves that XLA keeps in the lowered
    program (far fewer with the folded cache) and gives sample_actions_jit's chunk on every leaf; a new
    support set of the same shapes reuses the program, cached instruction features prune again."""
    cfg, params = setup
    sampler = make_sampler(cfg)
    obs, key = _j(cfg.fake_obs(4)), jax.random.PRNGKey(3)
    features = {k: v for k, v in obs.items() if not k.startswith("text")} | {
        "text_features": api.encode_text(cfg, params, obs)}
    kept = []
    for seed, o in ((0, obs), (1, obs), (2, features)):
        cache = sampler.encode_support(params, _j(cfg.fake_support(2, seed=seed)))
        np.testing.assert_array_equal(sampler.sample_actions(params, cache, o, key),
                                      sampler.sample_actions_jit(params, cache, o, key))
        handle = sampler.sample_actions_pruned.prune((params, cache), (o, key))
        assert handle.num_leaves == len(jax.tree.leaves((params, cache)))
        assert len(handle.kept) + len(jax.tree.leaves((o, key))) == _main_args(
            sampler.sample_actions_jit.lower(params, cache, o, key)), seed
        kept.append(len(handle.kept))
    assert kept[0] == kept[1] > kept[2] and kept[0] < 0.8 * handle.num_leaves, (kept, handle.num_leaves)
    assert [p._cache_size() for p in sampler.sample_actions_pruned.programs()] == [1, 1]


def test_same_key_same_chunk_and_noise_path_matches(setup):
    cfg, params = setup
    m = cfg.model
    sampler = make_sampler(cfg)
    cache = sampler.encode_support(params, _j(cfg.fake_support(2)))
    b = 4  # the batch of test_compiles_once...: its sample_actions program comes from the persistent cache
    obs = _j(cfg.fake_obs(b))
    a1 = sampler.sample_actions(params, cache, obs, jax.random.PRNGKey(7))
    a2 = sampler.sample_actions(params, cache, obs, jax.random.PRNGKey(7))
    np.testing.assert_array_equal(a1, a2)
    eps = jax.random.normal(jax.random.PRNGKey(7), (b, m.action_flat_dim)).reshape(b, m.horizon, m.action_dim)
    np.testing.assert_allclose(sampler.sample_actions_with_noise(params, cache, obs, eps), a1, rtol=TOL, atol=TOL)
    a3 = sampler.sample_actions(params, cache, obs, jax.random.PRNGKey(8))
    assert not np.allclose(a1, a3)


def test_batched_caches_equal_per_task_caches(setup):
    """A batch mixing two tasks' support sets gives each query its own task's chunk."""
    cfg, params = setup
    sampler = make_sampler(cfg)
    s0, s1 = cfg.fake_support(1, seed=0), cfg.fake_support(3, seed=1)
    both = _j({k: np.stack([s0[k], s1[k]]) for k in s0})
    batched = sampler.encode_support(params, both)
    obs = _j(cfg.fake_obs(2))
    eps = jnp.ones((2, cfg.model.horizon, cfg.model.action_dim))
    mixed = sampler.sample_actions_with_noise(params, batched, obs, eps)
    for i, sup in enumerate((s0, s1)):
        single = sampler.sample_actions_with_noise(params, sampler.encode_support(params, _j(sup)),
                                                   jax.tree.map(lambda x: x[i:i + 1], obs), eps[i:i + 1])
        np.testing.assert_allclose(mixed[i], single[0], rtol=TOL, atol=TOL)


def test_cached_instruction_features_give_the_same_chunk(setup):
    """obs["text_features"] (the instruction encoded once per episode) replaces the text tokens."""
    cfg, params = setup
    m = cfg.model
    sampler = make_sampler(cfg)
    cache = sampler.encode_support(params, _j(cfg.fake_support(2)))
    obs = _j(cfg.fake_obs(4))
    noise = jax.random.normal(jax.random.PRNGKey(3), (4, m.horizon, m.action_dim))
    features = api.encode_text(cfg, params, {"text_tokens": obs["text_tokens"]})
    assert features.shape == (4, m.hidden_dim)
    cached = {"state": obs["state"], "text_features": features}
    np.testing.assert_allclose(sampler.sample_actions_with_noise(params, cache, cached, noise),
                               sampler.sample_actions_with_noise(params, cache, obs, noise), rtol=TOL, atol=TOL)
    with pytest.raises(ValueError, match=r"obs\['text_features'\]: last dimension"):
        sampler.sample_actions_with_noise(params, cache, {"state": obs["state"], "text_features": features[:, :3]},
                                          noise)


def test_folded_sampler_gives_the_unfolded_chunk_and_export(setup):
    """make_sampler's default (folded) caches: the chunk of fold=False and the same exported tensors."""
    cfg, params = setup
    m = cfg.model
    rng = np.random.default_rng(0)  # MLP_gate's fc2 starts at zero, which would hide the attention
    params = jax.tree.map(lambda x: x + jnp.asarray(0.3 * rng.standard_normal(x.shape), x.dtype), params)
    support, obs = _j(cfg.fake_support(2)), _j(cfg.fake_obs(4))
    noise = jax.random.normal(jax.random.PRNGKey(3), (4, m.horizon, m.action_dim))
    folded, plain = make_sampler(cfg), make_sampler(cfg, fold=False)
    cf, cu = folded.encode_support(params, support), plain.encode_support(params, support)
    assert "folded" in cf["context"] and "folded" not in cu["context"]
    chunk = plain.sample_actions_with_noise(params, cu, obs, noise)
    assert float(jnp.abs(chunk).max()) > 0.1
    np.testing.assert_allclose(folded.sample_actions_with_noise(params, cf, obs, noise), chunk, rtol=TOL, atol=TOL)
    ref, got = (fmt.cache_to_tensors(jax.device_get(c)) for c in (cu, cf))
    assert sorted(got) == sorted(ref)
    for name in ref:
        np.testing.assert_array_equal(got[name], ref[name])


@pytest.mark.parametrize("solver", ["euler", "midpoint", "heun"])
def test_tabulated_time_features_give_the_per_step_velocity_chunk(setup, solver):
    """generate's once-per-chunk table of MLP_s(PE(s)) over the solver's time grid: the chunk of calling the
    velocity with s at every step."""
    cfg, params = setup
    m, steps = cfg.model, 3
    h = api.encode_obs(cfg, params, _j(cfg.fake_obs(4)))
    cache = api.broadcast_cache(api.encode_support(cfg, params, _j(cfg.fake_support(2))), 4)
    eps = jax.random.normal(jax.random.PRNGKey(1), (4, m.action_flat_dim))
    got, x0 = generate(cfg, params, cache, h, eps, steps=steps, solver=solver)
    ref = integrate(lambda x, s: api.velocity(cfg, params, x, jnp.full((4,), s), h, cache["context"])[0], x0, steps,
                    solver)
    assert float(jnp.abs(ref - x0).max()) > 0.1  # the flow moved x0
    np.testing.assert_allclose(got.reshape(4, -1), ref, rtol=TOL, atol=TOL)


@pytest.mark.parametrize("variant,fold", [(v, True) for v in sorted(VARIANTS)] + [("tpflow", False)])
def test_one_task_cache_unbatched_gives_the_broadcast_chunk(setup, variant, fold):
    """generate with a one-task cache (leading ()) contracts the queries against one set of keys; it must
    give the chunk of that cache broadcast to every query (fold: a no-op but for the gated variants)."""
    base, params = setup
    cfg = make_variant(base, variant, f"tiny_{variant}")
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    h = api.encode_obs(cfg, params, _j(cfg.fake_obs(3)))
    cache = api.encode_support(cfg, params, _j(cfg.fake_support(2)) if cfg.model.uses_support else None, fold)
    eps = jax.random.normal(jax.random.PRNGKey(2), (3, cfg.model.action_flat_dim))
    got, x0 = generate(cfg, params, cache, h, eps, steps=2)
    ref, _ = generate(cfg, params, api.broadcast_cache(cache, 3), h, eps, steps=2)
    assert float(jnp.abs(ref.reshape(3, -1) - x0).max()) > 0.1  # the flow moved x0
    np.testing.assert_allclose(got, ref, rtol=TOL, atol=TOL)
