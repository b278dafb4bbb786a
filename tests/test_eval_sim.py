"""Few-shot closed-loop evaluation on the SO-101 simulator, end to end on CPU (host backend).

One module fixture: demos of two source tasks (scene state), the tiny config (state-only) trained 3
steps on them, then `evaluate` on two held-out tasks. Every environment batch has 14 episodes
(gen-demos of two tasks x 7, the held-out pools, the evaluation batches and the film re-run), so
the environment's jitted pieces compile once.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.common import REPO

TASKS = "tray_purple_cube_b,press_stapler_08cm"
SOURCE = "tray_red_cube_a,press_stapler_06cm"
BATCH, QUERIES = 14, 3


@pytest.fixture(scope="module")
def sim_eval(tmp_path_factory):
    from configs import get_config
    from envs.demos import generate_demos
    from tpflow_jax.eval.runner import evaluate
    from tpflow_jax.train import train

    root = tmp_path_factory.mktemp("sim_eval")
    generate_demos(root / "demos", SOURCE, 7, batch_size=BATCH, shard_size=7, state_obs="scene", progress=False)
    cfg = get_config("tiny", ["model.obs.use_image=false", "model.obs.state_dim=92", "data.source=sim",
                              f"data.root={root / 'demos'}", "train.num_tasks=2", "train.steps=3",
                              "train.log_every=3", "train.checkpoint_every=3", "model.max_demo_len=128",
                              "eval.exec_steps=4"])
    train(cfg, root / "run", progress=False)
    result = evaluate(root / "run", root / "eval", suite=TASKS, shots=(1, 2), queries=QUERIES, seeds=1,
                      batch_size=BATCH, pool=7, progress=False)
    return root, result


def test_end_to_end_results(sim_eval):
    from envs.tasks import get_task
    from tpflow_jax.eval import results

    root, result = sim_eval
    loaded = results.load(root / "eval")
    assert loaded["summary"] == result["summary"]
    p, s = loaded["protocol"], loaded["summary"]
    assert p["tasks"] == TASKS.split(",") and p["shots"] == [1, 2] and p["state_obs"] == "scene"
    # cells: 2 tasks x 2 K (main) + the tray task knocked at K = quality K (the stapler has no object)
    conditions = sorted((c["task"], c["condition"], c["k"]) for c in loaded["cells"])
    assert conditions == sorted([(t, "main", k) for t in TASKS.split(",") for k in (1, 2)]
                                + [("tray_purple_cube_b", "bumped", 2)])
    assert s["episodes"] == 5 * QUERIES
    for c in loaded["cells"]:
        e, horizon = c["episodes"], int(get_task(c["task"]).max_steps)
        for ok, step, n, fault in zip(e["success"], e["success_step"], e["steps"], e["fault"]):
            assert (1 <= step <= n <= horizon) if ok else (step == -1 and (n == horizon or fault))
    for k in ("1", "2"):
        sr = s["sr_at_k"][k]
        assert sr["n"] == 2 * QUERIES and 0 <= sr["ci_low"] <= sr["mean"] <= sr["ci_high"] <= 1
        main = [c for c in loaded["cells"] if c["condition"] == "main" and c["k"] == int(k)]
        assert np.isclose(sr["mean"], np.mean([v for c in main for v in c["episodes"]["success"]]))
    assert s["fs_auc"] == pytest.approx(np.mean([s["sr_at_k"][k]["mean"] for k in ("1", "2")]))
    assert s["quality"]["smoothness"]["mean"] > 0 and s["quality"]["replan_error"]["mean"] > 0
    assert -1 <= s["prototype_stability"]["mean"] <= 1 and np.isfinite(s["gate_noise"]["pearson_r"])
    rough = loaded["probes"]["roughness"]  # one record per target task and evaluation seed
    assert sorted(r["task"] for r in rough) == sorted(TASKS.split(","))
    assert all(r["chunk"] > 0 and r["chunk_eps0"] > 0 and r["prior_mean"] >= 0 and r["sigma"] > 0 for r in rough)
    assert s["prior_roughness"]["chunk"]["mean"] == pytest.approx(np.mean([r["chunk"] for r in rough]))
    assert loaded["latency"]["chunk_ms_b1"] > 0
    report = (root / "eval" / "report.md").read_text()
    assert "## Few-shot success" in report and "tray_purple_cube_b" in report
    assert "## Where chunk roughness comes from" in report


@pytest.mark.parametrize("variant", ["tpflow", "cfm"])
def test_roughness_probe_is_the_samplers_chunk_in_action_units(variant):
    """The probe's chunks are sample_chunk's for the same eps and for eps = 0 at the same ODE step count
    (the rollout's, here 3 instead of the config's), times the action std, and its prior mean is the cache's
    mu; under CFM's standard prior mu = 0 and sigma = 1."""
    import jax
    import jax.numpy as jnp

    from configs import get_config, make_variant
    from tpflow_jax.eval import probes
    from tpflow_jax.model import api
    from tpflow_jax.sampling import sample_chunk

    cfg = make_variant(get_config("tiny", ["model.obs.use_image=false"]), variant, f"tiny_{variant}")
    m, f = cfg.model, 3
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    if "prior" in params:  # its last layer starts at zero (mu = 0): move it so that mu is a real chunk
        leaves, tree = jax.tree.flatten(params["prior"])
        keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
        params = params | {"prior": jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape)
                                                               for x, k in zip(leaves, keys)])}
    encode = jax.jit(lambda p, s: api.encode_support(cfg, p, s))  # one compile each, not op by op
    reference = jax.jit(lambda p, c, o, n: sample_chunk(cfg, p, c, o, None, noise=n, steps=3))
    caches = [encode(params, jax.tree.map(jnp.asarray, cfg.fake_support(2, seed=i)) if m.uses_support else None)
              for i in range(2)]
    obs = [jax.tree.map(jnp.asarray, cfg.fake_obs(f, seed=i)) for i in range(2)]
    eps = jax.random.normal(jax.random.PRNGKey(1), (2, f, m.action_flat_dim))
    std = np.linspace(0.5, 2.0, m.action_dim).astype(np.float32)
    out = probes.make_roughness_probe(cfg, {"action_std": std}, ode_steps=3)(
        params, jax.tree.map(lambda *x: jnp.stack(x), *caches), jax.tree.map(lambda *x: jnp.stack(x), *obs), eps)
    for e in range(2):
        for key, noise in (("chunk", eps[e]), ("chunk_eps0", jnp.zeros_like(eps[e]))):
            ref = reference(params, caches[e], obs[e], noise.reshape(f, m.horizon, m.action_dim))
            np.testing.assert_allclose(out[key][e], ref * std, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out["prior_mean"][e], caches[e]["prior_mu"].reshape(m.horizon, m.action_dim) * std)
    assert float(jnp.abs(out["chunk"] - out["chunk_eps0"]).max()) > 1e-3  # the noise reaches the chunk
    if variant == "cfm":
        assert float(jnp.abs(out["prior_mean"]).max()) == 0.0 and np.allclose(out["sigma"], 1.0)
    else:
        assert float(jnp.abs(out["prior_mean"]).max()) > 0.01
        assert np.all((m.sigma_min <= np.asarray(out["sigma"])) & (np.asarray(out["sigma"]) <= m.sigma_max))
        assert np.ptp(np.asarray(out["sigma"])) > 0  # each support set its own prior


def test_film_rerun_reproduces_the_episodes(sim_eval):
    """The frame grid's episodes are re-run in another batch composition: per-episode noise keys make
    them the same episodes as in the evaluation (same success, same length)."""
    root, result = sim_eval
    film = np.load(root / "eval" / "frames.npz")
    assert film["frames"].shape == (2, 4, 96, 96, 3) and film["frames"].dtype == np.uint8
    assert list(film["tasks"]) == TASKS.split(",")
    for j, task in enumerate(film["tasks"]):
        cell = next(c for c in result["cells"] if c["task"] == task and c["condition"] == "main" and c["k"] == 2)
        assert bool(film["success"][j]) == bool(cell["episodes"]["success"][0])
        assert int(film["episode_steps"][j]) == cell["episodes"]["steps"][0]
        assert film["steps"][j, 0] == 0 and film["steps"][j, -1] == cell["episodes"]["steps"][0]
    assert film["frames"].std() > 5  # not a blank image


def test_support_and_query_episodes_are_disjoint(sim_eval):
    """Support demonstrations and query episodes come from disjoint seed streams, and no query episode
    starts where a support demonstration started (scene state: the object layout)."""
    import jax.numpy as jnp

    from envs.dataset import load_demos
    from envs.sim import EnvConfig, make_env
    from envs.tasks import get_task
    from tpflow_jax.eval import loop
    from tpflow_jax.eval import support as sup
    from tpflow_jax.eval.plan import stack_tasks

    root, _ = sim_eval
    pools = load_demos(root / "eval" / "heldout_demos", extras=("seed",))
    host = loop.host_env(make_env(EnvConfig(state_obs="scene")), BATCH)
    for task in TASKS.split(","):
        queries = sup.query_seeds(0, task, BATCH)
        assert not set(queries.tolist()) & set(pools[task]["seed"].tolist())
        keys, _ = sup.episode_keys(queries)
        layout = np.asarray(host.reset(jnp.asarray(keys), stack_tasks([task] * BATCH, [False] * BATCH)).obs["state"])[:, 10:]
        support = pools[task]["state"][:, 0, 10:]
        dist = np.abs(layout[:, None] - support[None]).max(-1)  # (queries, demos)
        assert dist.min() > 1e-4, dist.min()
        task_arrays = get_task(task)
        if task_arrays.obj_active[0]:  # the scene state starts with cube_a's position: inside its start range
            lo, hi = np.asarray(task_arrays.obj_lo)[0, :2], np.asarray(task_arrays.obj_hi)[0, :2]
            assert np.all((layout[:, :2] >= lo - 1e-3) & (layout[:, :2] <= hi + 1e-3))
    with pytest.raises(ValueError, match="reuse the seeds of support demonstrations"):
        sup.check_disjoint({"a": np.array([5, 6])}, {"b": np.array([7, 6])})


def _eval(args, capsys):
    from tpflow_jax.cli import main

    code = main(["eval", *args])
    return code, capsys.readouterr().err


def test_bad_input_clear_errors_nothing_written(sim_eval, tmp_path, capsys):
    from envs.sim import EnvConfig
    from tpflow_jax.eval import support as sup

    root, _ = sim_eval
    run = str(root / "run")
    out = tmp_path / "out"
    cases = [
        (["--suite", "tray_red_cube_a"], "source (training) task"),
        (["--suite", " , "], "empty task list"),
        (["--suite", TASKS, "--action-mode", "joint"], "trained with action mode 'ee'"),
        (["--suite", "toy"], "trained on the SO-101 simulator"),
        (["--suite", TASKS, "--shots", "1,4"], "K=4 outside 1..model.max_shots=3"),
        (["--suite", TASKS, "--shots", "1,2", "--pool", "1"], "--pool=1: expected an int >= 2"),
        (["--suite", TASKS, "--devices", "0"], "--devices=0: expected an int >= 1"),
        (["--suite", TASKS, "--devices", "2", "--backend", "mjx"], "--devices=2: only 1 local device(s) (cpu)"),
    ]
    for extra, match in cases:
        code, err = _eval(["--checkpoint", run, "--out", str(out), *extra], capsys)
        assert code == 2 and match in err, (extra, err)
        assert not (out / "results.json").exists()
    with pytest.raises(ValueError, match="K=8 needs 8 successful held-out demonstrations of 'tray_purple_cube_b'"):
        sup.load_pools(root / "eval" / "heldout_demos", TASKS.split(","), EnvConfig(state_obs="scene"), 8)
    with pytest.raises(ValueError, match="state_fields"):
        sup.load_pools(root / "eval" / "heldout_demos", TASKS.split(","), EnvConfig(), 1)


def test_corrupted_results_file(sim_eval, tmp_path, capsys):
    from tpflow_jax.cli import main
    from tpflow_jax.eval import results

    root, _ = sim_eval
    text = (root / "eval" / "results.json").read_text()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="corrupted: not valid JSON"):
        results.load(bad)
    data = json.loads(text)
    data["cells"][0]["episodes"]["success"].pop()
    (bad / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"cells\[0\].episodes: list lengths"):
        results.load(bad)
    assert main(["compare", str(bad), "--out", str(tmp_path / "cmp")]) == 2
    assert "cells[0].episodes" in capsys.readouterr().err and not (tmp_path / "cmp").exists()


def test_stored_results_report(tmp_path):
    """The report and compare tables from a stored small results file (tests/data), against values
    computed here from its cells; a copy relabelled as CFM (no support) serves as the baseline."""
    from tpflow_jax.eval import results, tables

    r = results.load(REPO / "tests" / "data" / "eval_results_small.json")
    s = r["summary"]
    main = [c for c in r["cells"] if c["condition"] == "main" and c["task"] not in r["protocol"]["perturbations"]]
    for k in r["protocol"]["shots"]:
        vals = [v for c in main if c["k"] == k for v in c["episodes"]["success"]]
        assert s["sr_at_k"][str(k)]["mean"] == pytest.approx(np.mean(vals))
        assert s["sr_at_k"][str(k)]["n"] == len(vals)
    kq = r["protocol"]["quality_k"]
    pert, task = next((p, t) for t, p in r["protocol"]["perturbations"].items())
    clean = [c for c in r["cells"] if c["task"] == task and c["condition"] == "clean" and c["k"] == kq]
    dirty = [c for c in r["cells"] if c["task"] == task and c["condition"] == "main" and c["k"] == kq]
    drop = np.mean([a - b for c, d in zip(clean, dirty) for a, b in zip(c["episodes"]["success"], d["episodes"]["success"])])
    assert s["noise_drop"][pert][str(kq)]["drop"]["mean"] == pytest.approx(drop)
    # with a known pattern: clean support solves every episode, the perturbed one every other one
    known = json.loads(json.dumps(r))
    for c in known["cells"]:
        if c["task"] == task:
            q = len(c["episodes"]["success"])
            c["episodes"]["success"] = [1] * q if c["condition"] == "clean" else [i % 2 for i in range(q)]
    nd = results.summarise(known)["noise_drop"][pert][str(kq)]
    n = sum(len(c["episodes"]["success"]) for c in dirty)
    assert nd["clean_sr"]["mean"] == 1.0 and nd["drop"]["n"] == n
    assert nd["drop"]["mean"] == pytest.approx(1 - np.mean([i % 2 for c in dirty for i in range(len(c["episodes"]["success"]))]))
    assert nd["drop"]["ci_low"] < nd["drop"]["mean"] < nd["drop"]["ci_high"]
    steps = [st for c in main if c["k"] == kq for ok, st in zip(c["episodes"]["success"], c["episodes"]["success_step"]) if ok]
    assert (s["horizon_at_k"][str(kq)] is None) == (not steps)
    report = tables.run_report(r)
    assert f"{100 * s['sr_at_k'][str(kq)]['mean']:.1f}" in report and pert in report
    base = json.loads(json.dumps(r))
    base["config"]["model"]["context"] = "none"
    for c in base["cells"]:
        c["episodes"]["success"] = [0] * len(c["episodes"]["success"])
    base["summary"] = results.summarise(base)
    md = tables.compare_report([r, base], ["tp", "cfm"])
    gain = tables.paired_gain(r, base, r["protocol"]["shots"][0])
    assert gain["mean"] == pytest.approx(s["sr_at_k"][str(r["protocol"]["shots"][0])]["mean"])
    m = r["config"]["model"]["num_prototypes"]
    assert "| CFM |" in md and f"| TP-Flow (M={m}) |" in md and "## Ablation" not in md
    step = r["checkpoint"]["step"]
    assert f"`tp` (TP-Flow (M={m}), step {step})" in md and "budgets differ" not in md and "share a label" not in md
    seed1 = json.loads(json.dumps(r))
    seed1["config"]["train"]["seed"] = r["config"]["train"]["seed"] + 1
    assert (f"**Runs share a label** (TP-Flow (M={m}): `tp` (training seed {r['config']['train']['seed']}), `tp_s1` "
            f"(training seed {seed1['config']['train']['seed']}))") in tables.compare_report([r, seed1], ["tp", "tp_s1"])
    own = r["protocol"]["ode_steps"]
    assert f"per replan, {own} ODE steps." in md  # the runs agree: one value
    fewer = json.loads(json.dumps(r))
    fewer["protocol"]["ode_steps"] = 1  # an ODE-sweep point: the description names each run's steps
    assert f"per replan, 1 / {own} (by run) ODE steps." in tables.compare_report([fewer, r], ["ode1", "tp"])
    base["checkpoint"]["step"] = step + 365
    assert f"budgets differ**: steps {step} (`tp`), {step + 365} (`cfm`)" in tables.compare_report([r, base], ["tp", "cfm"])
    other_m = json.loads(json.dumps(r))
    other_m["config"]["model"]["num_prototypes"] = m + 2
    assert tables.label(other_m) == f"TP-Flow (M={m + 2})"
    no_gate = json.loads(json.dumps(r))
    no_gate["config"]["model"]["modulation"] = "additive"
    roles = tables.roles([base, no_gate, r])
    assert roles["reference"] is r and roles["baselines"] == {"CFM": base}
    assert roles["ablations"] == {"w/o gated AdaLN": no_gate}
    assert "| w/o gated AdaLN |" in tables.compare_report([base, no_gate, r], ["cfm", "no_gate", "tp"])
    standard, narrow = json.loads(json.dumps(r)), json.loads(json.dumps(r))
    standard["config"]["model"]["prior"] = narrow["config"]["model"]["prior"] = "standard"
    standard["config"]["model"].pop("prior_scale", None)  # results written before the field: the N(0, I) prior
    narrow["config"]["model"]["prior_scale"] = 0.5
    assert tables.roles([standard, narrow, r])["ablations"] == {"w/o adaptive prior": standard,
                                                                "Fixed narrow prior (diagnostic)": narrow}
    assert not s.get("prior_roughness") and "chunk roughness" not in md  # stored before the roughness probe
    probed = json.loads(json.dumps(r))
    probed["probes"]["roughness"] = [{"task": "t", "seed": seed, "chunk": 0.02 + 0.01 * seed, "chunk_eps0": 0.01,
                                      "prior_mean": 0.005, "sigma": 0.6} for seed in range(2)]
    probed["summary"] = results.summarise(probed)
    assert probed["summary"]["prior_roughness"]["chunk"]["mean"] == pytest.approx(0.025)
    md = tables.compare_report([probed, base], ["tp", "cfm"])
    assert "## Where chunk roughness comes from" in md and "| 0.0100 [0.0100, 0.0100] | 5.0e-03 [5.0e-03, 5.0e-03] |" in md


def test_compare_plots(tmp_path):
    """compare's PNGs from the stored results (matplotlib is the optional extra `plots`)."""
    pytest.importorskip("matplotlib")
    from tpflow_jax.eval.compare import compare

    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text((REPO / "tests" / "data" / "eval_results_small.json").read_text())
    frames = np.random.default_rng(0).integers(0, 255, (2, 4, 16, 16, 3), dtype=np.uint8)
    np.savez(run / "frames.npz", frames=frames, tasks=np.array(["a", "b"]), steps=np.zeros((2, 4), int),
             success=np.array([True, False]), columns=np.array(["start", "1/3", "2/3", "end"]))
    r = compare([run], tmp_path / "cmp")
    names = sorted(Path(p).name for p in r["plots"])
    assert names == ["fewshot_curves.png", "frame_grid.png", "group_bars.png", "quality_robustness.png",
                     "sensitivity.png"] and r["plots_skipped"] is None
    for p in r["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_of_a_diagnostics_only_run(tmp_path):
    """A run of diagnostic tasks only has noise-drop but no clean-task SR: compare writes its tables
    and the plots that have data, and leaves out the few-shot curves and group bars."""
    pytest.importorskip("matplotlib")
    from tpflow_jax.eval import results, tables
    from tpflow_jax.eval.compare import compare

    r = results.load(REPO / "tests" / "data" / "eval_results_small.json")
    diag = set(r["protocol"]["perturbations"])
    r["cells"] = [c for c in r["cells"] if c["task"] in diag]
    r["summary"] = results.summarise(r)
    assert all(v is None for v in r["summary"]["sr_at_k"].values()) and r["summary"]["noise_drop_mean"]
    run = tmp_path / "diag"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(r))
    out = compare([run], tmp_path / "cmp")
    assert sorted(Path(p).name for p in out["plots"]) == ["quality_robustness.png", "sensitivity.png"]
    assert tables.pct(r["summary"]["noise_drop_mean"]) in out["markdown"]


def test_batches_are_of_one_size_and_a_multiple_of_the_devices():
    from tpflow_jax.eval.plan import batches

    rows = np.arange(10)
    assert [(list(r), n) for r, n in batches(rows, 4)] == [([0, 1, 2, 3], 4), ([4, 5, 6, 7], 4), ([8, 9, 8, 8], 2)]
    split = batches(rows, 8, multiple=4)  # 8 per batch; the last 2 rows padded to 8, not 2
    assert [(r.size, n) for r, n in split] == [(8, 8), (8, 2)]
    assert [r.size for r, _ in batches(np.arange(3), 8, multiple=4)] == [4]  # fewer rows than a batch
    assert list(np.concatenate([r[:n] for r, n in split])) == list(rows)
    even = batches(np.arange(3168), 2048)  # one rollout shape for all: not 2048 then 1120
    assert [(r.size, n) for r, n in even] == [(1584, 1584), (1584, 1584)]
    assert [(r.size, n) for r, n in batches(np.arange(9), 4, multiple=2)] == [(4, 4), (4, 4), (4, 1)]


def test_mjx_batches_share_one_shape_and_re_split_after_running_out_of_memory(monkeypatch):
    """The MJX loop runs every batch at one size (one compile) and, when a batch runs out of device
    memory, re-splits the pending episodes at half that size; every episode's outcome lands in its row."""
    from configs import get_config
    from tpflow_jax.eval import loop, runner

    cfg, sizes, horizon, r = get_config("tiny"), [], 8, 2
    m = cfg.model

    def fake_run(params, caches, batch):
        rows = batch["rows"]
        sizes.append(rows.size)
        if len(sizes) == 1:
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate")
        return {"success": rows % 3 == 0, "success_step": rows, "fault": np.zeros(rows.size, np.int32),
                "active": np.ones((rows.size, horizon), bool), "actions": np.zeros((rows.size, horizon, m.action_dim)),
                "chunks": np.zeros((rows.size, r, m.horizon, m.action_dim)), "chunk_active": np.ones((rows.size, r), bool)}

    monkeypatch.setattr(loop, "make_mjx_rollout", lambda *a, **k: fake_run)
    monkeypatch.setattr(runner, "batch_of", lambda ep, rows: {"rows": rows})
    ep = {"cell": np.zeros(10, np.int32), "horizon": np.full(10, horizon)}
    out, _, used = runner._run_batches(ep, None, None, None, cfg, None, lambda *a: None, "mjx", 8, 4, 0.5,
                                       progress=False)
    assert sizes == [5, 2, 2, 2, 2, 2] and used == 2  # 10 at 8: two of 5, not 8 and 2; then halved to 2
    assert list(out["success"]) == [i % 3 == 0 for i in range(10)] and list(out["success_step"]) == list(range(10))
