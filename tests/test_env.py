"""The SO-101 task-suite simulator: every task, its expert, the MJX path, faults, the camera.

Most checks share one batched expert rollout of every registered task on the C-engine backend
(fast on CPU); the MJX path pays one compile of reset + step for a batch that mixes all tasks.
"""
from __future__ import annotations

import subprocess

import jax
import numpy as np
import pytest

from envs import tasks as T
from envs.host import HostEnv
from envs.rollout import rollout_expert
from envs.scene import FIXTURES, OBJECTS, SCENE, Scene
from envs.sim import ACTION_DIM, FAULTS, STATE_DIM, EnvConfig, SO101Env
from tests.helpers.common import PYTHON, REPO, subprocess_env

NAMES = T.TASK_NAMES
EPISODES = 2


@pytest.fixture(scope="module")
def expert_runs():
    batch = [n for n in NAMES for _ in range(EPISODES)]
    return rollout_expert(EnvConfig(), T.stack_tasks(batch), jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def idle_runs():
    """Every task with the arm doing nothing (zero ee deltas, gripper closed) for its whole horizon."""
    env = SO101Env(EnvConfig())
    host = HostEnv(env, len(NAMES))
    tasks = T.stack_tasks(NAMES)
    state = host.reset(jax.random.split(jax.random.PRNGKey(1), len(NAMES)), tasks)
    for _ in range(int(np.max(tasks.max_steps))):
        state = host.step(state, np.zeros((len(NAMES), env.action_dim), np.float32))
    return jax.device_get(state)


def _rows(name):
    i = NAMES.index(name)
    return slice(i * EPISODES, (i + 1) * EPISODES)


def test_suite_size_and_splits():
    assert len(T.task_names("source")) >= 24
    assert {T.get_spec(n).group for n in T.task_names("target")} >= {"spatial_transfer", "object_transfer",
                                                                    "goal_transfer"}
    perts = {T.get_spec(n).perturbation for n in T.task_names("diagnostic")}
    assert perts == set(T.SUPPORT_PERTURBATIONS) - {"none"}
    with pytest.raises(ValueError, match="did you mean"):
        T.get_spec("tray_red_cube_z")


@pytest.mark.parametrize("name", NAMES)
def test_task_smoke_and_expert(expert_runs, idle_runs, name):
    """Per task: observations well formed and finite, the expert succeeds, doing nothing fails."""
    r = {k: v[_rows(name)] for k, v in expert_runs.items()}
    horizon = r["state"].shape[1]
    assert r["state"].shape == (EPISODES, horizon, STATE_DIM)
    assert r["actions"].shape == (EPISODES, horizon, ACTION_DIM["ee"])
    assert np.isfinite(r["state"]).all() and np.isfinite(r["actions"]).all()
    assert (r["fault"] == 0).all()
    assert r["success"].sum() >= EPISODES - 1, f"{name}: expert succeeded in {r['success'].sum()}/{EPISODES}"
    ok = r["success"]
    assert (r["success_step"][ok] > 0).all() and (r["lengths"] <= horizon).all()
    i = NAMES.index(name)
    assert not idle_runs.info["success"][i], f"{name}: doing nothing succeeded"
    assert idle_runs.info["fault"][i] == 0


def test_expert_success_over_the_suite(expert_runs):
    """The suite-wide success of the scripted experts on this small batch (256-episode table: check-experts)."""
    assert expert_runs["success"].mean() >= 0.95


def test_phases_recorded(expert_runs):
    ph = expert_runs["phase"]
    assert ph.min() >= 0 and len(np.unique(ph)) >= 6


def test_grasped_cube_stays_grasped(expert_runs):
    """lift tasks end holding the cube up; the expert then holds >= 3 s until the horizon."""
    for name in [n for n in NAMES if n.startswith("lift_")]:
        r = {k: v[_rows(name)] for k, v in expert_runs.items()}
        held_steps = r["state"].shape[1] - r["success_step"]
        assert (held_steps >= 30).all(), (name, held_steps)
        assert (r["final_obj_pos"][:, OBJECTS.index("cube_a"), 2] > 0.05).all(), name  # held ~6.5 cm up


PICK_PLACE = ("tray_red_cube_a", "stack_blue_on_red_mark_a")


def test_scene_of_a_few_tasks_holds_only_what_they_use(expert_runs):
    """EnvConfig(scene_tasks=...): the other items lose their dofs and contact pairs, the observation keeps the full
    scene's layout and values at reset, the expert succeeds where it did in the full scene (same episode keys),
    and a task that needs an item left out fails with not_in_scene (or is refused by rollout_expert)."""
    small = EnvConfig(scene_tasks=PICK_PLACE)
    scene = small.scene
    assert scene.model.nv == 6 + 2 * 6 and scene.model.npair < SCENE.model.npair
    assert scene.obj_present.tolist() == [True, True] + [False] * 4 and (scene.obj_qpos[2:] == -1).all()
    assert (scene.fix_body == SCENE.fix_body).all() and scene.tool_site == SCENE.tool_site
    everything = Scene(keep=set(OBJECTS) | set(FIXTURES)).model  # keeping all is the full scene
    assert (everything.nv, everything.npair, everything.ngeom) == (SCENE.model.nv, SCENE.model.npair, SCENE.model.ngeom)
    kept = {scene.model.geom(int(g)).name for p in range(scene.model.npair)
            for g in (scene.model.pair_geom1[p], scene.model.pair_geom2[p])}
    assert {"cube_a", "cube_b", "table", "fixed_pad"} <= kept and not kept & {"bottle", "marker", "book_cover"}

    rows = [i for n in PICK_PLACE for i in range(NAMES.index(n) * EPISODES, (NAMES.index(n) + 1) * EPISODES)]
    keys = jax.random.split(jax.random.PRNGKey(0), len(NAMES) * EPISODES)[np.array(rows)]
    tasks = T.stack_tasks([n for n in PICK_PLACE for _ in range(EPISODES)])
    out = rollout_expert(small, tasks, keys)
    assert out["success"].all() and out["success"].tolist() == expert_runs["success"][rows].tolist()
    np.testing.assert_allclose(out["state"][:, 0], expert_runs["state"][rows, 0], atol=1e-6)
    parked = ~scene.obj_present
    np.testing.assert_allclose(out["final_obj_pos"][:, parked], expert_runs["final_obj_pos"][rows][:, parked], atol=1e-3)

    one_each = keys[::EPISODES], T.stack_tasks(list(PICK_PLACE))
    full_scene_obs, small_scene_obs = (HostEnv(SO101Env(EnvConfig(state_obs="scene", scene_tasks=t)), 2).reset(
        *one_each).obs["state"] for t in ((), PICK_PLACE))
    np.testing.assert_allclose(np.asarray(small_scene_obs), np.asarray(full_scene_obs), atol=1e-6)

    host = HostEnv(SO101Env(small), 2)
    state = host.step(host.reset(keys[:2], T.stack_tasks(["close_book_far", PICK_PLACE[0]])), np.zeros((2, 7)))
    assert [FAULTS[f] for f in state.info["fault"].tolist()] == ["not_in_scene", "none"]
    assert state.done.tolist() == [True, False]
    with pytest.raises(ValueError, match="scene_tasks"):
        rollout_expert(small, T.stack_tasks(["close_book_far"]), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="scene_tasks.*did you mean"):
        EnvConfig(scene_tasks=("tray_red_cub_a",))
    with pytest.raises(ValueError, match="scene_tasks"):
        EnvConfig(scene_tasks="tray_red_cube_a")
    with pytest.raises(ValueError, match="Scene.keep.*no_such"):
        Scene(keep={"cube_a", "no_such"})


def test_same_seed_same_episode():
    tasks = T.stack_tasks(["tray_red_cube_a"] * 2)
    a = rollout_expert(EnvConfig(), tasks, jax.random.PRNGKey(5))
    b = rollout_expert(EnvConfig(), tasks, jax.random.PRNGKey(5))
    c = rollout_expert(EnvConfig(), tasks, jax.random.PRNGKey(6))
    np.testing.assert_array_equal(a["state"], b["state"])
    assert not np.allclose(a["state"][:, 0], c["state"][:, 0])
    assert not np.allclose(a["state"][0], a["state"][1])  # episodes of one batch differ


def test_language_only_expert_guesses(expert_runs):
    """The language-only expert guesses the hidden parameters: right about 1/k of the time, never more."""
    names = ["tray_red_cube_a", "place_red_cube_front_of_mark", "close_book_left", "press_stapler_06cm"]
    tasks = T.stack_tasks([n for n in names for _ in range(4)])
    lang = rollout_expert(EnvConfig(), tasks, jax.random.PRNGKey(2), language_only=True)
    assert 0.0 < lang["success"].mean() <= 0.6
    assert (T.get_task("place_red_cube_front_of_mark").num_guesses, T.get_task("tray_red_cube_a").num_guesses) == (4, 2)


def test_joint_action_mode():
    cfg = EnvConfig(action_mode="joint")
    out = rollout_expert(cfg, T.stack_tasks(["tray_red_cube_a", "press_stapler_11cm"]), jax.random.PRNGKey(3))
    assert out["actions"].shape[-1] == 6 and out["success"].all()


def test_faults_and_bad_actions():
    env = SO101Env(EnvConfig())
    host = HostEnv(env, 3)
    state = host.reset(jax.random.split(jax.random.PRNGKey(0), 3), T.stack_tasks(["tray_red_cube_a"] * 3))
    host.datas[1].qvel[SCENE.obj_dof[0]] = 500.0  # episode 1: the cube shoots off
    host.datas[2].qpos[SCENE.obj_qpos[0]] = np.nan  # episode 2: a NaN in the state
    actions = np.zeros((3, 7), np.float32)
    actions[0, 0] = np.nan
    actions[0, 1] = 5.0
    state = host.step(state, actions)
    assert state.info["fault"].tolist() == [0, 2, 1]
    assert state.done.tolist() == [False, True, True]
    assert state.info["clipped"].tolist() == [2, 0, 0]
    assert np.isfinite(np.asarray(state.obs["state"])).all()
    with pytest.raises(ValueError, match="action_mode"):
        EnvConfig(action_mode="torque")
    with pytest.raises(ValueError, match="image_size"):
        EnvConfig(image_size=8)
    with pytest.raises(ValueError, match="control_hz"):
        EnvConfig(control_hz=7.0)


def test_camera_shows_objects_where_they_project():
    from envs.render import RenderSpec, project_points, render_data

    env = SO101Env(EnvConfig())
    names = ["tray_red_cube_a", "pour_bottle_into_cup_left" if "pour_bottle_into_cup_left" in NAMES else NAMES[0]]
    host = HostEnv(env, len(names))
    state = host.reset(jax.random.split(jax.random.PRNGKey(0), len(names)), T.stack_tasks(names))
    spec = RenderSpec.from_model(SCENE.model, camera="front", height=96, width=96)
    data = jax.tree.map(lambda x: x[0], state.data)
    out = render_data(spec, data)
    cube = OBJECTS.index("cube_a")
    geom = int(SCENE.obj_geoms[cube][0])
    centre = np.asarray(project_points(spec, data.xpos[SCENE.obj_body[cube]][None], data.cam_xpos[0],
                                       data.cam_xmat[0]))[0]
    rows, cols = np.nonzero(np.asarray(out["geom"]) == geom)
    assert rows.size > 4
    assert abs(cols.mean() - centre[0]) < 2.0 and abs(rows.mean() - centre[1]) < 2.0


def test_support_perturbations():
    from envs import perturb

    rng = np.random.default_rng(0)
    for name in T.task_names("diagnostic"):
        p = T.get_spec(name).perturbation
        base, sup = T.get_task(name), perturb.support_task(name)
        changed = any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(sup)))
        assert changed == (p in perturb.RECORDED), name
    demos = {"state": rng.normal(size=(3, 20, 10)).astype(np.float32), "actions": np.ones((3, 20, 7), np.float32),
             "lengths": np.array([20, 12, 5], np.int32), "image": np.full((3, 20, 16, 16, 3), 200, np.uint8)}
    sub = perturb.degrade_support(demos, "subsample8", rng)
    assert sub["state"].shape == (3, 8, 10) and sub["lengths"].tolist() == [8, 8, 5]
    np.testing.assert_array_equal(sub["state"][0, [0, -1]], demos["state"][0, [0, 19]])
    occ = perturb.degrade_support(demos, "occlusion", rng)
    assert (occ["image"] == 0).any() and (demos["image"] == 200).all()
    failed = {k: v[:1] * 0 for k, v in demos.items() if k != "lengths"} | {"lengths": np.array([7])}
    fd = perturb.degrade_support(demos, "failed_demo", rng, failed=failed)
    assert fd["lengths"][0] == 7 and (fd["state"][0] == 0).all()
    with pytest.raises(ValueError, match="failed"):
        perturb.degrade_support(demos, "failed_demo", rng)


def test_importing_the_simulator_prints_no_warp_notice():
    """mujoco-mjx prints "Failed to import warp: ..." on import where Warp is absent; envs.mjx_import drops it."""
    code = "import envs.sim; print('imported')"
    out = subprocess.run([PYTHON, "-c", code], cwd=REPO, env=subprocess_env(), capture_output=True, text=True,
                         check=True).stdout
    assert out.splitlines() == ["imported"], out
