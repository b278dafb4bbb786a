"""A trained policy on the simulated SO-101, driven by the JAX policy and by its torch export.

One module fixture trains a small joint-action, proprioception-only TP-Flow on expert demos of one
task with domain randomisation off (only the task's own 2 x 4 cm book pose range varies, so a policy
that sees no camera can still learn it), exports it with a support set, then runs the same episodes
through `run-arm`'s runner with each policy. Both get the same x_0 noise (ArmSettings.noise_seed),
so the two closed loops see the same observations until float32 differences between the backends
(~1e-6) change an outcome.
"""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tpflow_jax.metrics import bootstrap_ci  # noqa: E402

TASK = "close_book_left"
EPISODES = 16


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    from configs import get_config
    from envs.demos import generate_demos
    from envs.sim_robot import SimSO101Follower
    from tpflow_jax.arm.runner import ArmRunner, ArmSettings, load_policy
    from tpflow_jax.export import export_policy
    from tpflow_jax.train import train

    root = tmp_path_factory.mktemp("arm_success")
    generate_demos(root / "demos", TASK, 32, batch_size=8, shard_size=8, action_mode="joint", randomize=False,
                   progress=False)
    cfg = get_config("tiny", ["model.obs.use_image=false", "model.obs.state_dim=10", "model.action_dim=6",
                              "model.hidden_dim=64", "model.num_heads=4", "model.velocity_blocks=3", "model.horizon=16",
                              "model.max_demo_len=160", "data.source=sim", f"data.root={root / 'demos'}",
                              "train.num_tasks=1", "train.queries_per_task=32", "train.steps=800",
                              "train.log_every=400", "train.checkpoint_every=800"])
    train(cfg, root / "run", progress=False)
    export_policy(root / "run", root / "policy", support=root / "demos")
    support = root / "policy" / "support.safetensors"
    results = {}
    for name, path in (("jax", root / "run"), ("torch", root / "policy")):
        policy, interface = load_policy(path, prototypes=support)
        wins = []
        for seed in range(EPISODES):
            robot = SimSO101Follower(TASK, seed=1000 + seed, randomize=False)
            settings = ArmSettings(max_steps=robot.max_steps, realtime=False, noise_seed=seed)
            wins.append(bool(ArmRunner(policy, robot, interface, robot.instruction, settings).run()["success"]))
        results[name] = np.asarray(wins, np.float64)
    return results


def test_torch_export_succeeds_as_often_as_the_jax_policy(outcomes):
    jax_sr, torch_sr = outcomes["jax"], outcomes["torch"]
    assert 0 < jax_sr.mean() < 1, f"the trained policy should succeed sometimes, not always: {jax_sr.mean():.2f}"
    ci_jax, ci_torch = bootstrap_ci(jax_sr), bootstrap_ci(torch_sr)
    assert ci_jax["ci_low"] <= torch_sr.mean() <= ci_jax["ci_high"], (ci_jax, torch_sr.mean())
    assert ci_torch["ci_low"] <= jax_sr.mean() <= ci_torch["ci_high"], (ci_torch, jax_sr.mean())
    # same noise, same starts: episode by episode the outcomes agree (float32 differences may flip a few)
    assert np.mean(jax_sr == torch_sr) >= 0.9, (jax_sr, torch_sr)
