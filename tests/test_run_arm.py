"""run-arm: an exported torch policy drives the simulated SO-101 through LeRobot's robot interface
(envs/sim_robot.py): end to end through the CLI, the state it builds from joint readings, the safe
start, clamping to the joint limits and clean stops."""
import dataclasses
import importlib.util
import json
import subprocess

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from configs.serialize import config_to_dict  # noqa: E402
from envs.sim_robot import SimSO101Follower  # noqa: E402
from envs.so101.constants import JOINT_LIMITS_LEROBOT, JOINT_NAMES  # noqa: E402
from tests.helpers.checkpoints import write_checkpoint, write_demo_dataset  # noqa: E402
from tests.helpers.common import PYTHON, subprocess_env  # noqa: E402
from tests.helpers.export_cases import policies  # noqa: E402
from tpflow_jax.arm.robots import fit_image  # noqa: E402
from tpflow_jax.arm.runner import ArmRunner, ArmSettings, check_interface  # noqa: E402
from tpflow_jax.arm.state import StateBuilder, joints_from_observation  # noqa: E402
from tpflow_jax.cli import main  # noqa: E402
from tpflow_jax.torch_policy import TPFlowTorchPolicy  # noqa: E402

TASK = "tray_red_cube_a"
N_ACTION_STEPS = 3


@pytest.fixture(scope="module")
def arm_policy(tmp_path_factory):
    """A joint-action (LeRobot units) tiny policy exported with a 2-shot support set."""
    jp, _ = policies("no_gate")
    tmp = tmp_path_factory.mktemp("arm")
    workdir = write_checkpoint(jp.cfg, tmp / "run", jp.params, jp.normalizer)
    data = write_demo_dataset(tmp / "demos", jp.fake_support(2, seed=2), "joint", None)
    out = tmp / "policy"
    assert main(["export", "--checkpoint", str(workdir), "--out", str(out), "--support", str(data),
                 "--action-mode", "joint", "--n-action-steps", str(N_ACTION_STEPS)]) == 0
    return out


def test_run_arm_drives_the_jax_policy_too(arm_policy, tmp_path, capsys):
    """--policy may be a training work dir (the JAX policy; its action interface read from its demo dataset)."""
    jp, _ = policies("no_gate")
    data = arm_policy.parent / "demos"
    cfg = dataclasses.replace(jp.cfg, data=dataclasses.replace(jp.cfg.data, source="sim", root=str(data)))
    workdir = write_checkpoint(cfg, tmp_path / "run", jp.params, jp.normalizer)
    (workdir / "config.json").write_text(json.dumps(config_to_dict(cfg)))  # as train() leaves it: not an export
    code = main(["run-arm", "--policy", str(workdir), "--prototypes", str(arm_policy / "support.safetensors"),
                 "--robot", "sim", "--sim-task", TASK, "--max-steps", "4", "--no-realtime", "--start-step", "20"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 4 and summary["chunk_ms"] is not None


class ScriptedSim(SimSO101Follower):
    """The simulated follower, recording what it is sent; raises `error` on the send_action call `fail_at`."""

    def __init__(self, fail_at=None, error=None):
        super().__init__(TASK)
        self.sent, self.fail_at, self.error = [], fail_at, error

    def send_action(self, action):
        self.sent.append(np.asarray([action[f"{j}.pos"] for j in JOINT_NAMES]))
        if len(self.sent) == self.fail_at:
            raise self.error
        return super().send_action(action)


def run(policy, robot, **settings):
    runner = ArmRunner(policy, robot, policy.export_config["robot"], robot.instruction,
                       ArmSettings(realtime=False, **settings))
    return runner, runner.run()


def test_run_arm_cli_drives_the_simulator(arm_policy, tmp_path, capsys):
    log = tmp_path / "steps.jsonl"
    code = main(["run-arm", "--policy", str(arm_policy), "--robot", "sim", "--sim-task", TASK, "--max-steps", "7",
                 "--no-realtime", "--start-step", "20", "--log", str(log)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 7 and summary["stopped"] == "max_steps" and summary["success"] is False
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(7))
    assert [r["new_chunk"] for r in records] == [t % N_ACTION_STEPS == 0 for t in range(7)]  # the action queue
    assert all(r[k] >= 0 for r in records for k in ("obs_ms", "policy_ms", "send_ms", "loop_ms"))


def test_run_arm_compile_flag(arm_policy, tmp_path, monkeypatch, capsys):
    """--compile MODE reaches the torch policy (compiled before the loop: the warm-up chunks); a JAX
    training dir refuses it. torch.compile is a recording pass-through here (a real compile takes minutes)."""
    modes = []
    monkeypatch.setattr(torch, "compile", lambda fn, mode: (modes.append(mode), fn)[1])
    code = main(["run-arm", "--policy", str(arm_policy), "--robot", "sim", "--sim-task", TASK, "--max-steps", "2",
                 "--no-realtime", "--start-step", "20", "--compile", "reduce-overhead"])
    assert code == 0 and modes == ["reduce-overhead"]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 2
    code = main(["run-arm", "--policy", str(tmp_path), "--robot", "sim", "--sim-task", TASK, "--compile", "default"])
    assert code != 0 and "compile mode 'default': only for an exported torch policy" in capsys.readouterr().err


def test_run_arm_threads_flag(arm_policy, tmp_path, monkeypatch, capsys):
    """--threads N sets torch's CPU threads before an exported policy loads; a JAX dir and N < 1 are refused."""
    threads = []
    monkeypatch.setattr(torch, "set_num_threads", threads.append)
    code = main(["run-arm", "--policy", str(arm_policy), "--robot", "sim", "--sim-task", TASK, "--max-steps", "1",
                 "--no-realtime", "--start-step", "20", "--threads", "1"])
    assert code == 0 and threads == [1]
    capsys.readouterr()
    assert main(["run-arm", "--policy", str(tmp_path), "--robot", "sim", "--sim-task", TASK, "--threads", "2"]) != 0
    assert "--threads 2: only for an exported torch policy" in capsys.readouterr().err
    assert main(["run-arm", "--policy", str(arm_policy), "--robot", "sim", "--sim-task", TASK, "--threads", "0"]) != 0
    assert "--threads 0: expected an int >= 1" in capsys.readouterr().err


def test_state_from_joint_readings_matches_the_simulator(arm_policy):
    """The runner rebuilds the policy's state from LeRobot joint readings exactly as the simulator observes it."""
    robot = SimSO101Follower(TASK)
    robot.connect()
    builder = StateBuilder(TPFlowTorchPolicy.from_pretrained(arm_policy).export_config["robot"]["state_fields"])
    rng = np.random.default_rng(0)
    lo, hi = JOINT_LIMITS_LEROBOT[:, 0], JOINT_LIMITS_LEROBOT[:, 1]
    step = 0
    for _ in range(2):
        target = {f"{j}.pos": v for j, v in zip(JOINT_NAMES, lo + (hi - lo) * rng.uniform(0.3, 0.7, 6))}
        for _ in range(10):  # hold the target until the servos settle: the simulator's tool point is
            robot.send_action(target)  # computed before its last 5 ms physics substep, so it lags a moving arm
            step += 1
        state = builder(joints_from_observation(robot.get_observation()), step, robot.max_steps)
        np.testing.assert_allclose(state, robot.sim_state(), atol=1e-4)


def test_safe_start_ramps_slowly_to_the_first_action(arm_policy):
    policy = TPFlowTorchPolicy.from_pretrained(arm_policy)
    robot = ScriptedSim()
    runner, summary = run(policy, robot, max_steps=2, start_step=1.5)
    ramp = np.stack(robot.sent[: summary["ramp_steps"]])
    assert summary["ramp_steps"] > 1
    steps = np.abs(np.diff(ramp, axis=0))
    assert steps.max() <= 1.5 + 1e-9
    assert not robot.is_connected and summary["steps"] == 2


def test_actions_are_clamped_to_the_joint_limits(arm_policy):
    base = TPFlowTorchPolicy.from_pretrained(arm_policy)
    far = dict(base.normalizer, action_mean=np.full(6, 1e4, np.float32))  # every target far beyond the limits
    policy = TPFlowTorchPolicy(base.model, far, n_action_steps=N_ACTION_STEPS, export_config=base.export_config)
    policy.load_prototypes(arm_policy / "support.safetensors")
    robot = ScriptedSim()
    _, summary = run(policy, robot, max_steps=2, start_step=500.0)
    assert summary["clipped"] == 2 * 6
    for sent in robot.sent:
        assert np.all(sent <= JOINT_LIMITS_LEROBOT[:, 1] + 1e-9) and np.all(sent >= JOINT_LIMITS_LEROBOT[:, 0] - 1e-9)
    np.testing.assert_allclose(robot.sent[-1], JOINT_LIMITS_LEROBOT[:, 1])


@pytest.mark.parametrize("error", [RuntimeError("servo bus error"), KeyboardInterrupt()])
def test_exceptions_and_ctrl_c_stop_cleanly(arm_policy, tmp_path, error):
    policy = TPFlowTorchPolicy.from_pretrained(arm_policy)
    robot = ScriptedSim(fail_at=4, error=error)
    log = tmp_path / "steps.jsonl"
    if isinstance(error, KeyboardInterrupt):
        _, summary = run(policy, robot, max_steps=50, start_step=500.0, log_path=log)
        assert summary["stopped"] == "interrupted"
    else:
        with pytest.raises(RuntimeError, match="servo bus error"):
            run(policy, robot, max_steps=50, start_step=500.0, log_path=log)
    assert not robot.is_connected and len(robot.sent) == 4  # nothing sent after the failure, robot released
    assert len(log.read_text().splitlines()) == 2  # ramp (1 send) + 2 logged steps before the failing send


def test_non_finite_action_stops_the_arm(arm_policy):
    base = TPFlowTorchPolicy.from_pretrained(arm_policy)
    bad = dict(base.normalizer, action_std=np.full(6, np.nan, np.float32))
    policy = TPFlowTorchPolicy(base.model, bad, export_config=base.export_config)
    policy.load_prototypes(arm_policy / "support.safetensors")
    robot = ScriptedSim()
    with pytest.raises(RuntimeError, match="expected 6 finite joint targets. Stopping"):
        run(policy, robot, max_steps=5)
    assert not robot.is_connected and robot.sent == []


def test_interface_and_camera_checks():
    with pytest.raises(ValueError, match="outputs action mode 'ee'; the SO-101 runner sends absolute joint targets"):
        check_interface({"action_mode": "ee"}, "the policy")
    with pytest.raises(ValueError, match="records no robot interface"):
        check_interface(None, "the policy")
    with pytest.raises(ValueError, match="the SO-101 runner builds"):
        StateBuilder(["a", "b"])
    frame = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=r"frame of shape \(48, 64\); expected \(H, W, 3\) RGB"):
        fit_image(frame[..., 0], 32, "camera 'front'")
    assert fit_image(frame[:32, :32], 32, "camera 'front'").shape == (32, 32, 3)
    pytest.importorskip("cv2")
    assert fit_image(frame, 32, "camera 'front'").shape == (32, 32, 3)


def test_run_arm_on_the_arm_computer_imports_no_jax(arm_policy):
    """`run-arm --robot so101` loads the exported policy and the runner with torch + mujoco alone; here it stops
    at the missing LeRobot with a clear message."""
    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("lerobot is installed: the command would try to open the serial port")
    script = f"""
import sys
from tpflow_jax.cli import main
code = main(["run-arm", "--policy", {str(arm_policy)!r}, "--robot", "so101", "--port", "/dev/null"])
assert "jax" not in sys.modules, sorted(m for m in sys.modules if m.startswith("jax"))
sys.exit(code)
"""
    out = subprocess.run([PYTHON, "-c", script], env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "run-arm --robot so101 needs LeRobot (pip install lerobot)" in out.stderr
