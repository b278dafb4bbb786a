"""Subprocess for tests/test_arm_success.py: train a small joint-action TP-Flow on one task, export
it, and run the same simulated episodes through `run-arm`'s runner with the JAX policy and with
its torch export.

    python tests/helpers/arm_success_run.py TASK EPISODES WORKDIR

Prints one line `RESULT <json>`: {"jax": [won, ...], "torch": [won, ...]}, one entry per episode.
A subprocess because the work is bound by run time (800 training steps, 2 x EPISODES closed-loop
episodes), so it runs alongside the compile-bound tests (tests/helpers/background.py).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from configs import get_config  # noqa: E402
from envs.demos import generate_demos  # noqa: E402
from envs.sim_robot import SimSO101Follower  # noqa: E402
from tpflow_jax.arm.runner import ArmRunner, ArmSettings, load_policy  # noqa: E402
from tpflow_jax.export import export_policy  # noqa: E402
from tpflow_jax.train import train  # noqa: E402


def main(task: str, episodes: int, root: Path) -> dict:
    """Domain randomisation off (only the task's own initial-pose range varies, so a policy that sees
    no camera can still learn it); both policies get the same x_0 noise (ArmSettings.noise_seed)."""
    generate_demos(root / "demos", task, 32, batch_size=8, shard_size=8, action_mode="joint", randomize=False,
                   progress=False)
    cfg = get_config("tiny", ["model.obs.use_image=false", "model.obs.state_dim=10", "model.action_dim=6",
                              "model.hidden_dim=64", "model.num_heads=4", "model.velocity_blocks=3", "model.horizon=16",
                              "model.max_demo_len=160", "data.source=sim", f"data.root={root / 'demos'}",
                              "train.num_tasks=1", "train.queries_per_task=32", "train.steps=800",
                              "train.log_every=400", "train.checkpoint_every=800"])
    train(cfg, root / "run", progress=False)
    export_policy(root / "run", root / "policy", support=root / "demos")
    support = root / "policy" / "support.safetensors"
    wins = {}
    for name, path in (("jax", root / "run"), ("torch", root / "policy")):
        policy, interface = load_policy(path, prototypes=support)
        wins[name] = []
        for seed in range(episodes):
            robot = SimSO101Follower(task, seed=1000 + seed, randomize=False)
            settings = ArmSettings(max_steps=robot.max_steps, realtime=False, noise_seed=seed)
            wins[name].append(bool(ArmRunner(policy, robot, interface, robot.instruction, settings).run()["success"]))
    return wins


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]))), flush=True)
