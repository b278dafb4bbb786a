"""Model core: shapes, masks, sigma bounds, gate range, padding invariance, cached context, variants.

Compile budget: one jitted program per (config, function, shape). The jitted wrappers are made
once per config, and every test feeds the same shapes (B queries, the default support length),
so the state-only tests share one encode_support / encode_obs / velocity compilation.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import VARIANTS, get_config, make_variant
from tpflow_jax.model import api
from tpflow_jax.model.layers import attention
from tpflow_jax.model.prior import bound_sigma
from tpflow_jax.model.support import subsample_indices

STATE_ONLY = ["model.obs.use_image=false"]
B = 5  # queries per observation batch: unlike every model size of tiny (3 prototypes/shots, 2 heads, 4 tokens, 8 steps)


@pytest.fixture(scope="module")
def tiny_state():
    cfg = get_config("tiny", STATE_ONLY)
    return cfg, api.init_params(cfg, jax.random.PRNGKey(0))


def _j(tree):
    return jax.tree.map(jnp.asarray, tree)


# jitted wrappers, made once per config: one compilation per function and shape instead of
# op-by-op dispatch, and no re-tracing when a later test calls them with the same shapes
@functools.cache
def _jitted(cfg):
    return {"encode_support": jax.jit(lambda p, s: api.encode_support(cfg, p, s)),
            "encode_obs": jax.jit(lambda p, o: api.encode_obs(cfg, p, o)),
            "velocity": jax.jit(lambda p, *a: api.velocity(cfg, p, *a))}


def _encode_support(cfg, params, support):
    return _jitted(cfg)["encode_support"](params, support)


def _encode_obs(cfg, params, obs):
    return _jitted(cfg)["encode_obs"](params, obs)


def _velocity(cfg, params, x, s, h, context):
    return _jitted(cfg)["velocity"](params, x, s, h, context)


def test_shapes_full_tiny_with_image_and_text(full_tiny_run):
    """The image path's forward, with the params of the session's full-tiny CLI training run
    (tests/conftest.py): its one ResNet init and train-step compile serve both tests."""
    from tpflow_jax.checkpoint import load_trained

    cfg, params, _, _ = load_trained(full_tiny_run[0])
    assert cfg == get_config("tiny", ["train.log_every=1", "train.checkpoint_every=1"])
    m = cfg.model
    assert m.obs.use_image and m.obs.text_mode == "bytes"
    support = _j(cfg.fake_support(2))
    cache = _encode_support(cfg, params, support)
    assert cache["prototypes"].shape == (m.num_prototypes, m.hidden_dim)
    assert cache["prior_mu"].shape == cache["prior_sigma"].shape == (m.action_flat_dim,)
    h = _encode_obs(cfg, params, _j(cfg.fake_obs(B)))
    assert h.shape == (B, m.hidden_dim) and bool(jnp.isfinite(h).all())


def test_shapes_state_only(tiny_state):
    cfg, params = tiny_state
    m = cfg.model
    batch = _j(cfg.fake_support(3))
    z, mask = jax.jit(lambda p, s: api.make_model(m).apply({"params": p}, s, method="support_tokens"))(params, batch)
    assert z.shape == (m.max_shots * m.tokens_per_demo, m.hidden_dim) and mask.shape == z.shape[:1]
    cache = _encode_support(cfg, params, batch)
    kv = cache["context"]["kv"]
    assert len(kv) == m.velocity_blocks
    assert kv[0][0].shape == (m.num_prototypes, m.num_heads, m.hidden_dim // m.num_heads)
    b = B
    c = api.broadcast_cache(cache, b)
    h = _encode_obs(cfg, params, _j(cfg.fake_obs(b)))
    v, aux = _velocity(cfg, params, jnp.zeros((b, m.action_flat_dim)), jnp.full((b,), 0.3), h, c["context"])
    assert v.shape == (b, m.action_flat_dim)
    assert aux["gates"].shape == (m.velocity_blocks, b, m.hidden_dim)


def test_attention_mask_gives_zero_weight_to_masked_keys():
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.standard_normal((2, 1, 4)), jnp.float32)[:, :, None, :]
    k = jnp.asarray(rng.standard_normal((2, 5, 1, 4)), jnp.float32)
    v = jnp.asarray(rng.standard_normal((2, 5, 1, 4)), jnp.float32)
    mask = jnp.array([[True, True, False, False, False], [True, False, True, False, True]])
    out = attention(q, k, v, mask)
    # changing masked values must not change the output
    v2 = jnp.where(mask[:, :, None, None], v, 1e6)
    k2 = jnp.where(mask[:, :, None, None], k, -1e6)
    np.testing.assert_allclose(out, attention(q, k2, v2, mask), rtol=1e-6, atol=1e-6)


def test_subsample_indices_stay_inside_each_demo():
    idx = np.asarray(subsample_indices(jnp.array([40, 17, 16, 0]), 16))
    assert idx.shape == (4, 16)
    assert idx[0, 0] == 0 and idx[0, -1] == 39 and idx[1, -1] == 16 and np.all(idx[2] == np.arange(16))
    assert np.all(idx[3] == 0) and np.all(np.diff(idx[:3], axis=-1) >= 0)


def test_sigma_is_bounded_for_any_raw_value():
    raw = jnp.array([-1e6, -30.0, 0.0, 30.0, 1e6])
    s = np.asarray(bound_sigma(raw, 0.05, 1.0))
    assert np.all(s >= 0.05) and np.all(s <= 1.0)
    np.testing.assert_allclose(s[[0, 2, 4]], [0.05, 0.525, 1.0], rtol=1e-6)


def _random_large(params, scale, seed=0):
    """Every param replaced by scale * N(0, 1) noise (host RNG: no per-shape RNG compiles)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(scale * rng.standard_normal(x.shape), x.dtype), params)


def test_prior_sigma_and_gates_in_range_even_for_large_weights(tiny_state):
    cfg, params = tiny_state
    m = cfg.model
    big = _random_large(params, 3.0)  # drives pre-activations far into saturation
    cache = _encode_support(cfg, big, _j(cfg.fake_support(2)))
    sig = np.asarray(cache["prior_sigma"])
    assert np.all(sig >= m.sigma_min) and np.all(sig <= m.sigma_max)
    c = api.broadcast_cache(cache, B)
    h = _encode_obs(cfg, big, _j(cfg.fake_obs(B)))
    _, aux = _velocity(cfg, big, jnp.ones((B, m.action_flat_dim)), jnp.full((B,), 0.5), h, c["context"])
    gates = np.asarray(aux["gates"])
    assert gates.min() >= 0.0 and gates.max() <= 1.0 and gates.std() > 0.0


def test_padding_never_changes_the_result(tiny_state):
    cfg, params = tiny_state
    m = cfg.model
    sup = cfg.fake_support(2)  # the default demo length T = 16 of the other tests: one compilation
    t = sup["state"].shape[1]
    assert t == 16
    base = _encode_support(cfg, params, _j(sup))
    rng = np.random.default_rng(1)
    # garbage in the padded demo slot and in frames past each demo's length
    noisy = {k: v.copy() for k, v in sup.items()}
    for key in ("state", "actions"):
        noisy[key][2:] = rng.standard_normal(noisy[key][2:].shape) * 100
    noisy["lengths"] = np.array([t, 11, 0], np.int32)
    noisy["state"][1, 11:] = 1e3
    noisy["actions"][1, 11:] = -1e3
    ref = {k: v.copy() for k, v in noisy.items()}
    ref["state"][1, 11:] = 0.0
    ref["actions"][1, 11:] = 0.0
    ref["state"][2:] = 0.0
    ref["actions"][2:] = 0.0
    a, b = _encode_support(cfg, params, _j(noisy)), _encode_support(cfg, params, _j(ref))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
    # longer time padding (more frames after the last demo ends) changes nothing either
    longer = {k: (np.concatenate([v, np.full(v[:, :8].shape, 7.0, v.dtype)], axis=1) if k in ("state", "actions") else v)
              for k, v in ref.items()}
    c = _encode_support(cfg, params, _j(longer))
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(c)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
    # and the content of real frames does matter
    changed = {k: v.copy() for k, v in ref.items()}
    changed["actions"][0, 0] += 3.0  # frame 0 is always one of the T' subsampled tokens
    d = _encode_support(cfg, params, _j(changed))
    assert not np.allclose(d["prototypes"], b["prototypes"])
    assert base["prototypes"].shape == (m.num_prototypes, m.hidden_dim)


def test_cached_context_equals_recomputed_projection(tiny_state):
    cfg, params = tiny_state
    cache = _encode_support(cfg, params, _j(cfg.fake_support(1)))
    model = api.make_model(cfg.model)
    kv = jax.jit(lambda prm, protos: model.apply({"params": prm}, protos,
                                                 method=lambda mdl, p: mdl.velocity_net.project_context(p)))(
        params, cache["prototypes"])
    for x, y in zip(jax.tree.leaves(kv), jax.tree.leaves(cache["context"]["kv"])):
        np.testing.assert_allclose(x, y, rtol=1e-6)


def test_folded_context_gives_the_unfolded_velocity(tiny_state):
    """fold_support's folded blocks (TP-Flow's inference path) give the unfolded velocity and gates, with
    TP-Flow's all-ones mask and with padded prototypes (masked keys get zero weight in both forms)."""
    cfg, params = tiny_state
    m = cfg.model
    params = _random_large(params, 0.5)  # MLP_gate's fc2 starts at zero, which would hide the attention
    cache = _encode_support(cfg, params, _j(cfg.fake_support(2)))
    folded = jax.jit(lambda p, c: api.fold_support(cfg, p, c))(params, cache)
    assert len(folded["context"]["folded"]) == m.velocity_blocks
    for x, y in zip(jax.tree.leaves(folded["context"]["kv"]), jax.tree.leaves(cache["context"]["kv"])):
        np.testing.assert_array_equal(x, y)  # the exported (k, v) stay
    h = _encode_obs(cfg, params, _j(cfg.fake_obs(B)))
    x, s = jnp.ones((B, m.action_flat_dim)), jnp.full((B,), 0.5)
    padded = jnp.array([[1, 1, 1], [1, 0, 1], [0, 0, 1], [1, 1, 0], [0, 1, 0]], bool)
    assert padded.shape == (B, m.num_prototypes)
    for mask in (None, padded):
        (v0, a0), (v1, a1) = (_velocity(cfg, params, x, s, h, api.broadcast_cache(c, B)["context"] | (
            {} if mask is None else {"mask": mask})) for c in (cache, folded))
        assert float(jnp.abs(v0).max()) > 0.1 and float(a0["gates"].std()) > 0.01  # the attention matters
        np.testing.assert_allclose(v1, v0, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(a1["gates"], a0["gates"], rtol=1e-5, atol=1e-5)


def test_folding_follows_the_dtype_and_skips_in_context_flow(tiny_state):
    """bf16 weights and cache fold into bf16 (abstractly: no compile); In-Context Flow's L-token
    context is left unfolded."""
    cfg, params = tiny_state
    m = cfg.model

    def bf16(tree):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.bfloat16)
                            if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)

    cache = jax.eval_shape(lambda p, s: api.encode_support(cfg, p, s), params, _j(cfg.fake_support(2)))
    folded = jax.eval_shape(lambda p, c: api.fold_support(cfg, p, c), bf16(params), bf16(cache))
    assert {x.dtype for x in jax.tree.leaves(folded["context"]["folded"])} == {jnp.dtype(jnp.bfloat16)}
    v, _ = jax.eval_shape(lambda p, c, h: api.velocity(cfg, p, jnp.ones((1, m.action_flat_dim), jnp.bfloat16),
                                                        jnp.full((1,), 0.5, jnp.bfloat16), h,
                                                        api.broadcast_cache(c, 1)["context"]),
                          bf16(params), folded, jax.ShapeDtypeStruct((1, m.hidden_dim), jnp.bfloat16))
    assert v.dtype == jnp.bfloat16
    incontext = make_variant(cfg, "incontext", "tiny_incontext")
    p = api.init_params(incontext, jax.random.PRNGKey(0))
    cache = _encode_support(incontext, p, _j(incontext.fake_support(2)))
    assert "folded" not in api.fold_support(incontext, p, cache)["context"]


def test_support_pair_is_the_two_sets_encoded_apart(tiny_state):
    """Training's one-pass encoding of its two contrastive views gives what encoding each set alone does."""
    cfg, params = tiny_state
    a, b = (_j(jax.tree.map(lambda *x: np.stack(x), *(cfg.fake_support(1 + i, seed=i + 4 * j) for i in range(2))))
            for j in range(2))
    cache, protos_b = jax.jit(lambda p, x, y: api.encode_support_pair(cfg, p, x, y))(params, a, b)
    for x, y in zip(jax.tree.leaves(cache), jax.tree.leaves(_encode_support(cfg, params, a))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(protos_b, _encode_support(cfg, params, b)["prototypes"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_runs_forward(variant, tiny_state):
    base, _ = tiny_state
    cfg = make_variant(base, variant, f"tiny_{variant}")
    m = cfg.model
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    sup = _j(cfg.fake_support(2)) if m.uses_support else None
    cache = api.broadcast_cache(_encode_support(cfg, params, sup), B)
    h = _encode_obs(cfg, params, _j(cfg.fake_obs(B)))
    v, aux = _velocity(cfg, params, jnp.ones((B, m.action_flat_dim)), jnp.full((B,), 0.5), h, cache["context"])
    assert v.shape == (B, m.action_flat_dim) and bool(jnp.isfinite(v).all())
    if m.context == "support_tokens":  # In-Context Flow keeps all L = K_max * T' tokens online
        assert cache["context"]["mask"].shape == (B, m.max_shots * m.tokens_per_demo)
    if m.prior == "standard":
        np.testing.assert_array_equal(cache["prior_sigma"], m.prior_scale)  # 1.0, or a fixed narrow prior
    gated = m.context != "none" and m.modulation == "gated_adaln"
    assert (aux["gates"].shape[0] > 0) == gated
    if variant in ("tpflow", "incontext", "pooled", "cfm"):  # each velocity block type once
        # training's layout: a task's rows (1, B, ...) against its one context (1, 1, ...), not copied per row
        one = jax.tree.map(lambda x: x[:1][None], cache["context"])
        v_task, aux_task = _velocity(cfg, params, jnp.ones((1, B, m.action_flat_dim)), jnp.full((1, B), 0.5), h[None], one)
        np.testing.assert_allclose(v_task[0], v, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux_task["gates"][:, 0], aux["gates"], rtol=1e-5, atol=1e-6)


def test_paper_config_shapes_without_compiling():
    """Every named config builds its parameters (abstractly) at its own sizes."""
    for name in ("tpflow", "cfm", "pooled", "incontext", "concat", "no_structured"):
        cfg = get_config(name)
        shapes = jax.eval_shape(lambda: api.init_params(cfg, jax.random.PRNGKey(0)))
        n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
        assert n > 1_000_000, (name, n)


@pytest.mark.parametrize("mode", ["embedding", "none"])
def test_precomputed_text_embeddings_and_no_text(mode):
    cfg = get_config("tiny", STATE_ONLY + [f"model.obs.text_mode={mode}"])
    obs = cfg.fake_obs(B)
    assert ("text_embedding" in obs) == (mode == "embedding") and "text_tokens" not in obs
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    h = _encode_obs(cfg, params, _j(obs))
    assert h.shape == (B, cfg.model.hidden_dim) and bool(jnp.isfinite(h).all())
    if mode == "embedding":  # the embedding is actually used
        moved = dict(obs, text_embedding=obs["text_embedding"] + 1.0)
        assert not np.allclose(h, _encode_obs(cfg, params, _j(moved)))


def test_bfloat16_weights_run_the_image_branch_in_bfloat16(full_tiny_run):
    """The ResNet's input follows its weights' dtype: bf16 weights give bf16 convolutions (not a float32
    image promoting every conv back to float32), and features close to the float32 ones. The params are
    the full-tiny CLI run's (tests/conftest.py), the float32 encoder the one compiled above."""
    import re

    from tpflow_jax.mixed_precision import cast_floats
    from tpflow_jax.checkpoint import load_trained

    cfg, params, _, _ = load_trained(full_tiny_run[0])
    obs = _j(cfg.fake_obs(B))
    params16, obs16 = cast_floats((params, obs), jnp.bfloat16)

    encode = _jitted(cfg)["encode_obs"]
    for p, o, dtype in ((params, obs, "f32"), (params16, obs16, "bf16")):
        convs = re.findall(r"stablehlo.convolution.*?-> tensor<[0-9x]*(\w+)>", encode.lower(p, o).as_text())
        assert convs and set(convs) == {dtype}
    ref, low = encode(params, obs), encode(params16, obs16)
    assert low.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(low, np.float32), ref, atol=0.05 * float(jnp.abs(ref).max()))


def test_max_pool_as_taps_is_flax_max_pool_with_a_scatter_free_gradient():
    """The ResNet stem's 3x3 / stride-2 max pool: flax's value and gradient exactly (odd and even sizes),
    and a gradient program without reduce_window's select-and-scatter."""
    import flax.linen as nn

    from tpflow_jax.model.encoders import max_pool_3x3_stride2

    def loss(pool, x, ct):
        return jnp.sum(pool(x) * ct)

    flax_pool = lambda x: nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))  # noqa: E731
    for shape in ((1, 7, 9, 3), (2, 12, 12, 4)):
        x = jax.random.normal(jax.random.PRNGKey(0), shape)
        ct = jax.random.normal(jax.random.PRNGKey(1), flax_pool(x).shape)
        grads = {name: jax.jit(jax.value_and_grad(functools.partial(loss, pool)))
                 for name, pool in (("taps", max_pool_3x3_stride2), ("flax", flax_pool))}
        (v1, g1), (v2, g2) = (grads[name](x, ct) for name in ("taps", "flax"))
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_array_equal(g1, g2)
        hlo = {name: fn.lower(x, ct).as_text() for name, fn in grads.items()}
        assert "scatter" not in hlo["taps"] and "select_and_scatter" in hlo["flax"]


def test_image_chunks_give_the_same_params_outputs_and_gradients_in_less_memory():
    """model.obs.image_chunk: 24 images in passes of 10 (the last padded) against one pass: the same
    parameter tree and init, the same features and gradients to float rounding, and less peak memory for
    the gradient in XLA's analysis of the compiled program (only one pass's activations live at a time)."""
    from tpflow_jax.model.encoders import ResNet18

    images = jax.random.randint(jax.random.PRNGKey(1), (2, 12, 32, 32, 3), 0, 256).astype(jnp.uint8)
    whole = ResNet18(8, 4, 16)
    params = whole.init(jax.random.PRNGKey(0), images[:, :1])

    def compiled(net):
        fn = jax.value_and_grad(lambda p, x: jnp.sum(jnp.tanh(net.apply(p, x))))
        return jax.jit(fn).lower(params, images).compile()

    ref = compiled(whole)
    ref_value, ref_grad = ref(params, images)
    net = ResNet18(8, 4, 16, chunk=10)
    init = net.init(jax.random.PRNGKey(0), images)
    assert jax.tree.structure(init) == jax.tree.structure(params)
    jax.tree.map(np.testing.assert_array_equal, init, params)
    np.testing.assert_allclose(net.apply(params, images), whole.apply(params, images), atol=1e-5)
    chunked = compiled(net)
    value, grad = chunked(params, images)
    np.testing.assert_allclose(value, ref_value, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4 * float(jnp.abs(b).max())), grad, ref_grad)
    temp, ref_temp = (c.memory_analysis().temp_size_in_bytes for c in (chunked, ref))
    assert temp < 0.75 * ref_temp, (temp, ref_temp)  # 0.53 with jax 0.10.2 on the CPU (3 passes)


def test_image_chunk_reaches_the_image_branch():
    """The config field drives the model's ResNet: with model.obs.image_chunk=2, encoding B = 5 observations
    traces a scan over passes (none without it). Traced only, not compiled."""
    def primitives(overrides):
        cfg = get_config("tiny", overrides)
        params = jax.eval_shape(functools.partial(api.init_params, cfg), jax.random.PRNGKey(0))
        jaxpr = jax.make_jaxpr(functools.partial(api.encode_obs, cfg))(params, _j(cfg.fake_obs(B)))
        return {e.primitive.name for e in jaxpr.jaxpr.eqns}

    assert "scan" in primitives(["model.obs.image_chunk=2"]) and "scan" not in primitives([])
