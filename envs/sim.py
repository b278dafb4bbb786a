"""The SO-101 task-suite environment: pure `reset(rng, task)` / `step(state, action)` on MJX.

One scene (envs/so101/tabletop.xml) and one compiled step serve every task: the task is data
(envs/task.py). `EnvConfig(scene_tasks=names)` runs a smaller copy of the scene that holds only what those
tasks use (envs/scene.py; about half the GPU time per physics step for the pick-and-place tasks); its
observations have the full scene's layout. Batch with `jax.vmap(env.reset)(keys, tasks)` and `jax.vmap(env.step)`; a batch
may mix tasks. The physics runs in MJX (`env.step`) or, on CPU, in MuJoCo's C engine through
envs/host.py, which calls the same `prepare_step` / `finish_step` around `mujoco.mj_step`.

Observation `state` (d_q = 10): [0:5] arm joints [rad] (shoulder_pan, shoulder_lift, elbow_flex,
wrist_flex, wrist_roll), [5] gripper opening in [0, 1] (LeRobot gripper / 100), [6:9] tool point
(gripperframe) position [m] in the base frame, [9] episode progress t / max_steps; with
`EnvConfig(state_obs="scene")` followed by the 82 `SCENE_FIELDS` (object, fixture and hinge poses).
Actions: `joint` (6,) absolute joint targets in LeRobot units (5 x deg, gripper 0..100);
`ee` (7,) tool-point position delta [m], rotation delta [rad] (world-frame axis-angle),
gripper target in [0, 1], mapped to joint targets by damped-least-squares IK in the step.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import geometry as G
from envs import predicates
from envs.precision import full_precision
from envs.mjx_import import mjx
from envs.interface import ACTION_DIM, ACTION_FIELDS, STATE_DIM, STATE_FIELDS  # noqa: F401 (re-exported)
from envs.scene import FIXTURES, HINGES, N_FIX, N_OBJ, OBJECTS, SCENE, Scene
from envs.so101 import constants as C
from envs.so101 import kinematics as K

# state_obs="scene": the proprioception followed by the layout of every object, fixture and hinge
SCENE_FIELDS = (tuple(f"{o}_{f}" for o in OBJECTS for f in ("x", "y", "z", "cos4yaw", "sin4yaw", "up_z"))
                + tuple(f"{x}_{f}" for x in FIXTURES for f in ("x", "y", "cosyaw", "sinyaw"))
                + tuple(f"{h}_rad" for h in HINGES))
STATE_OBS = ("proprio", "scene")
FAULTS = ("none", "non_finite", "velocity", "penetration", "not_in_scene")
MAX_QVEL = 100.0  # rad/s or m/s: anything faster is a blown-up simulation
MAX_PENETRATION = 0.02  # m
# MJX on a CPU with jaxlib < 0.11: see envs/cpu_mjx.py (batched LAPACK calls can deadlock XLA's CPU
# thread pool; the CLI and the test pin such processes to one core).
_LAYOUT_CANDIDATES = 32
ARM_LO = jnp.asarray(C.JOINT_LIMITS_RAD[:, 0], jnp.float32)
ARM_HI = jnp.asarray(C.JOINT_LIMITS_RAD[:, 1], jnp.float32)
LEROBOT_LO = jnp.asarray(C.JOINT_LIMITS_LEROBOT[:, 0], jnp.float32)
LEROBOT_HI = jnp.asarray(C.JOINT_LIMITS_LEROBOT[:, 1], jnp.float32)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """action_mode: "joint" | "ee". control_hz: policy rate (physics substeps = 1 / (hz * timestep)).
    image_size: 0 for state-only, else the square RGB resolution (16..224) of `camera`.
    state_obs: "proprio" (the 10-d proprioception, what the real arm reports) or "scene" (the
    proprioception followed by the pose of every object, fixture and hinge, `SCENE_FIELDS`: the
    privileged state that lets a policy without a camera see where things are).
    randomize: domain randomisation (object sizes, friction, colours, light). ik_iters: DLS
    iterations per control step in `ee` mode. ee_max_pos / ee_max_rot: per-step delta clips.
    scene_tasks: task names whose objects and fixtures the simulated scene holds (the others are left
    out of the physics); () holds every task's. An episode of a task that needs an item left out fails at
    its first step with the fault "not_in_scene".
    """

    action_mode: Literal["joint", "ee"] = "ee"
    control_hz: float = 10.0
    image_size: int = 0
    camera: str = "front"
    randomize: bool = True
    ik_iters: int = 8
    ee_max_pos: float = 0.03
    ee_max_rot: float = 0.3
    state_obs: Literal["proprio", "scene"] = "proprio"
    scene_tasks: tuple[str, ...] = ()

    def __post_init__(self):
        if isinstance(self.scene_tasks, str) or not all(isinstance(n, str) for n in self.scene_tasks):
            raise ValueError(f"EnvConfig.scene_tasks: expected a sequence of task names, got {self.scene_tasks!r}")
        object.__setattr__(self, "scene_tasks", tuple(self.scene_tasks))
        scene_for_tasks(self.scene_tasks)  # unknown names fail here
        if self.state_obs not in STATE_OBS:
            raise ValueError(f"EnvConfig.state_obs: expected one of {list(STATE_OBS)}, got {self.state_obs!r}")
        if self.action_mode not in ACTION_DIM:
            raise ValueError(f"EnvConfig.action_mode: expected one of {sorted(ACTION_DIM)}, got {self.action_mode!r}")
        if self.image_size and not 16 <= self.image_size <= 224:
            raise ValueError(f"EnvConfig.image_size: expected 0 (state only) or 16..224, got {self.image_size!r}")
        sub = 1.0 / (self.control_hz * SCENE.model.opt.timestep) if self.control_hz > 0 else 0.0
        if sub < 1 or abs(sub - round(sub)) > 1e-6:
            raise ValueError(f"EnvConfig.control_hz: expected a rate that divides the physics rate "
                             f"{1 / SCENE.model.opt.timestep:g} Hz, got {self.control_hz!r}")

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * SCENE.model.opt.timestep)))

    @property
    def action_dim(self) -> int:
        return ACTION_DIM[self.action_mode]

    @property
    def scene(self) -> Scene:
        return scene_for_tasks(self.scene_tasks)

    @property
    def state_fields(self) -> tuple[str, ...]:
        return STATE_FIELDS + (SCENE_FIELDS if self.state_obs == "scene" else ())


@struct.dataclass
class State:
    """One episode (add a leading axis with vmap). data: mjx.Data (or a host view, envs/host.py);
    obs: {"state" (10,), ["image" (S, S, 3) uint8]}; reward, done: (); metrics: dict of ();
    info: task, step, success, success_step, hold, fault, ctrl (6,) joint target [rad],
    ee_pos (3,) / ee_rot (3, 3) commanded tool pose, dr (per-episode randomisation), rng."""

    data: object
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


@functools.lru_cache(maxsize=16)
def scene_for_tasks(names: tuple[str, ...]) -> Scene:
    """The scene that holds the objects and fixtures the named tasks put in play, in their own episodes and in
    their support demonstrations (a diagnostic's distractor; envs/perturb.py); the full scene for ()."""
    if not names:
        return SCENE
    from envs.perturb import support_task
    from envs.tasks import TASK_NAMES, did_you_mean, get_task

    unknown = [n for n in names if n not in TASK_NAMES]
    if unknown:
        raise ValueError(f"EnvConfig.scene_tasks: unknown task {unknown[0]!r}{did_you_mean(unknown[0])}")
    tasks = [t for n in names for t in (get_task(n), support_task(n))]
    used = np.concatenate([np.any([t.obj_active for t in tasks], 0), np.any([t.fix_active for t in tasks], 0)])
    return Scene(SCENE.xml_path, keep=frozenset(n for n, u in zip(OBJECTS + FIXTURES, used) if u))


def missing_from_scene(task, scene: Scene) -> jax.Array:
    """() bool (or (B,) for a batch of tasks): the task puts in play an object or fixture `scene` leaves out."""
    return jnp.any(task.obj_active & ~scene.obj_present, -1) | jnp.any(task.fix_active & ~scene.fix_present, -1)


def _layout(rng, task):
    """Initial [x, y, yaw] of every object and fixture (N_OBJ + N_FIX, 3): the first of
    _LAYOUT_CANDIDATES uniform draws whose active items keep their footprints apart (else draw 0)."""
    lo = jnp.concatenate([task.obj_lo, task.fix_lo])
    hi = jnp.concatenate([task.obj_hi, task.fix_hi])
    active = jnp.concatenate([task.obj_active, task.fix_active])
    cand = jax.random.uniform(rng, (_LAYOUT_CANDIDATES,) + lo.shape, minval=lo, maxval=hi)
    d = jnp.linalg.norm(cand[:, :, None, :2] - cand[:, None, :, :2], axis=-1)
    need = SCENE.footprint[:, None] + SCENE.footprint[None, :]
    pair = active[:, None] & active[None, :] & ~jnp.eye(lo.shape[0], dtype=bool)
    ok = jnp.all(~pair | (d >= need), axis=(1, 2))
    return cand[jnp.argmax(ok)]


def _randomization(rng, task, randomize: bool, scene: Scene) -> dict:
    m = scene.model
    k = jax.random.split(rng, 4)
    scale = jnp.where(randomize, jax.random.uniform(k[0], (), minval=0.92, maxval=1.08), 1.0)
    geom_size = jnp.asarray(m.geom_size, jnp.float32)
    for i in (0, 1):  # the two cubes: size randomisation
        g = scene.obj_geoms[i]
        geom_size = geom_size.at[g].multiply(scale)
    fric = jnp.where(randomize, jax.random.uniform(k[1], (), minval=0.8, maxval=1.2), 1.0)
    rgba = jnp.asarray(m.geom_rgba, jnp.float32)
    jitter = jnp.where(randomize, jax.random.uniform(k[2], (N_OBJ, 3), minval=-0.06, maxval=0.06), 0.0)
    for i, g in enumerate(scene.obj_geoms):
        main = g[:1]  # the object's first geom carries the task colour
        rgba = rgba.at[main, :3].set(jnp.clip(task.obj_rgba[i, :3] + jitter[i], 0.0, 1.0))
    light = jnp.where(randomize, jax.random.uniform(k[3], (5,), minval=-1.0, maxval=1.0), 0.0)
    return {"geom_size": geom_size, "pair_friction": jnp.asarray(m.pair_friction, jnp.float32) * fric,
            "geom_rgba": rgba, "cube_scale": scale, "light": light}


def initial_qpos(rng, task, randomize: bool = True, scene: Scene = SCENE):
    """(qpos (nq,), mocap_pos (N_FIX, 3), mocap_quat (N_FIX, 4), dr dict) of a fresh episode of `scene`."""
    s = scene
    k_layout, k_arm, k_dr = jax.random.split(rng, 3)
    dr = _randomization(k_dr, task, randomize, scene)
    pose = _layout(k_layout, task)
    obj, fix = pose[:N_OBJ], pose[N_OBJ:]
    z = jnp.asarray(s.obj_half_height) * jnp.where(jnp.arange(N_OBJ) < 2, dr["cube_scale"], 1.0)
    obj_pos = jnp.where(task.obj_active[:, None], jnp.concatenate([obj[:, :2], z[:, None]], 1), s.obj_park)
    obj_quat = jnp.where(task.obj_active[:, None], G.yaw_quat(obj[:, 2]), jnp.array([1.0, 0, 0, 0]))
    qpos = jnp.asarray(s.model.qpos0, jnp.float32)
    arm = jnp.asarray(C.HOME_QPOS_RAD, jnp.float32)
    arm = arm + jnp.where(randomize, jax.random.uniform(k_arm, (6,), minval=-0.03, maxval=0.03), 0.0)
    qpos = qpos.at[:6].set(arm)
    for i in np.flatnonzero(s.obj_present):
        a = int(s.obj_qpos[i])
        qpos = qpos.at[a : a + 3].set(obj_pos[i]).at[a + 3 : a + 7].set(obj_quat[i])
    h = s.hinge_present
    qpos = qpos.at[s.hinge_qpos[h]].set(jnp.asarray(s.hinge_default[h]))
    # the hinged parts travel with their fixtures (slides measured from the parked position)
    base = jnp.where(task.fix_active[:, None], fix[:, :2], s.fix_park[:, :2])[s.hinge_fixture]
    qpos = qpos.at[s.hinge_slide_qpos[h]].set((base - s.fix_park[s.hinge_fixture, :2])[h])
    mocap_pos = jnp.where(task.fix_active[:, None], jnp.concatenate([fix[:, :2], jnp.zeros((N_FIX, 1))], 1),
                          s.fix_park)
    mocap_quat = jnp.where(task.fix_active[:, None], G.yaw_quat(fix[:, 2]), jnp.array([1.0, 0, 0, 0]))
    order = np.argsort(s.fix_mocap)  # mocap arrays are indexed by mocap id
    return qpos, mocap_pos[order], mocap_quat[order], dr


def jittered_light(u: jax.Array):
    """Renderer light for a jitter vector u (5,) in [-1, 1]: direction, ambient, diffuse, colour gain."""
    from envs.render import Light

    return Light(direction=jnp.array([0.3 + 0.15 * u[0], 0.15 * u[1], -1.0]), ambient=0.35 + 0.05 * u[2],
                 diffuse=0.65 + 0.08 * u[3], gain=1.0 + 0.06 * jnp.array([u[4], -u[4], 0.5 * u[4]]))


def sanitize_action(action: jax.Array, mode: str) -> tuple[jax.Array, jax.Array]:
    """(clean action, number of entries that were NaN or outside their range)."""
    action = jnp.asarray(action, jnp.float32)
    if mode == "joint":
        lo, hi = LEROBOT_LO, LEROBOT_HI
    else:
        lo = jnp.array([-1.0] * 6 + [0.0])
        hi = jnp.array([1.0] * 6 + [1.0])
    bad = ~jnp.isfinite(action)
    clean = jnp.clip(jnp.where(bad, 0.0, action), lo, hi)
    return clean, jnp.sum(bad | (clean != jnp.where(bad, clean, action)))


def observation(data, step, max_steps) -> jax.Array:
    """(10,) proprioception (see the module docstring)."""
    lo, hi = C.JOINT_LIMITS_RAD[5]
    grip = (data.qpos[5] - lo) / (hi - lo)
    tool = data.site_xpos[SCENE.tool_site]
    return jnp.concatenate([data.qpos[:5], grip[None], tool, (step / max_steps)[None]]).astype(jnp.float32)


def scene_state(data, scene: Scene = SCENE) -> jax.Array:
    """(len(SCENE_FIELDS),) layout: per object position [m], cos/sin of 4 x yaw (90-degree symmetric
    objects look alike every quarter turn), z of its up axis (tilt); per fixture xy [m] and cos/sin
    of its yaw; the hinge angles [rad]. Parked items keep their constant park poses."""
    f = predicates.scene_features(data, scene)
    yaw4 = 4.0 * f["obj_yaw"]
    obj = jnp.concatenate([f["obj_pos"], jnp.cos(yaw4)[:, None], jnp.sin(yaw4)[:, None], f["obj_up"][:, 2:]], 1)
    fix = jnp.concatenate([f["fix_pos"][:, :2], jnp.cos(f["fix_yaw"])[:, None], jnp.sin(f["fix_yaw"])[:, None]], 1)
    return jnp.concatenate([obj.reshape(-1), fix.reshape(-1), f["hinge_q"]]).astype(jnp.float32)


def _fault(data) -> jax.Array:
    """() int32 index into FAULTS."""
    unstable = jnp.asarray(getattr(data, "unstable", False), bool)  # host view: MuJoCo reset a bad state
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)) & ~unstable
    fast = jnp.max(jnp.abs(jnp.where(jnp.isfinite(data.qvel), data.qvel, 0.0))) > MAX_QVEL
    deep = contact_penetration(data) > MAX_PENETRATION
    return jnp.where(~finite, 1, jnp.where(fast, 2, jnp.where(deep, 3, 0))).astype(jnp.int32)


def contact_penetration(data) -> jax.Array:
    """() deepest penetration over the scene's contacts [m] (0 if none)."""
    if hasattr(data, "penetration"):  # host (C MuJoCo) view
        return data.penetration
    contact = getattr(data, "_impl", data).contact
    dist = jnp.where(jnp.isfinite(contact.dist), contact.dist, 0.0)
    return jnp.maximum(-jnp.min(dist, initial=0.0), 0.0)


def _zero_metrics() -> dict:
    return {"success": jnp.zeros(()), "fault": jnp.zeros((), jnp.int32), "clipped": jnp.zeros((), jnp.int32)}


class SO101Env:
    """Batched-by-vmap SO-101 task-suite environment on MJX (see the module docstring)."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.scene = config.scene
        self.mj_model = self.scene.model
        self.mjx_model = mjx.put_model(self.mj_model)
        self._renderer = None
        if config.image_size:
            from envs.render import RenderSpec

            self._renderer = RenderSpec.from_model(self.mj_model, camera=config.camera, height=config.image_size,
                                                   width=config.image_size)

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @functools.cached_property
    def batched(self) -> dict:
        """jit(vmap(.)) of the pieces the host backend calls: spawn, start, prepare_step, finish_step."""
        def start(key, task, qpos, dr, data):
            info = self.start_info(key, task, qpos, dr)
            zero = jnp.zeros(())
            return State(data=data, obs=self.observe(data, info), reward=zero, done=jnp.zeros((), bool),
                         metrics=_zero_metrics(), info=info)

        pieces = {"spawn": self.spawn, "start": start, "prepare": self.prepare_step, "finish": self.finish_step}
        return {name: jax.jit(jax.vmap(full_precision(fn))) for name, fn in pieces.items()}

    # --- pieces shared with the host (C MuJoCo) backend -------------------------------------
    def model_for(self, dr: dict) -> mjx.Model:
        """The MJX model with this episode's randomised fields."""
        return self.mjx_model.replace(geom_size=dr["geom_size"], pair_friction=dr["pair_friction"])

    def spawn(self, rng, task):
        """(qpos, mocap_pos, mocap_quat, dr, info key) of a fresh episode; both backends start here."""
        k_init, k_next = jax.random.split(rng)
        return (*initial_qpos(k_init, task, self.config.randomize, self.scene), k_next)

    def start_info(self, rng, task, qpos, dr) -> dict:
        q6 = qpos[:6]
        pos, rot = K.fk(q6[:5])
        return {"task": task, "step": jnp.zeros((), jnp.int32), "success": jnp.zeros((), bool),
                "success_step": jnp.full((), -1, jnp.int32), "hold": jnp.zeros((), jnp.int32),
                "fault": jnp.where(missing_from_scene(task, self.scene), FAULTS.index("not_in_scene"), 0).astype(
                    jnp.int32), "ctrl": q6, "ee_pos": pos, "ee_rot": rot, "dr": dr,
                "clipped": jnp.zeros((), jnp.int32), "rng": rng,
                "bump_dir": jax.random.uniform(jax.random.fold_in(rng, 1), (), minval=-jnp.pi, maxval=jnp.pi)}

    def observe(self, data, info) -> dict:
        state = observation(data, info["step"], info["task"].max_steps)
        if self.config.state_obs == "scene":
            state = jnp.concatenate([state, scene_state(data, self.scene)])
        obs = {"state": state}
        if self._renderer is not None:
            from envs.render import render_data

            obs["image"] = render_data(self._renderer, data, geom_rgba=info["dr"]["geom_rgba"],
                                       geom_size=info["dr"]["geom_size"], light=jittered_light(info["dr"]["light"]))["rgb"]
        return obs

    def joint_targets(self, info, action) -> tuple[jax.Array, dict]:
        """(joint targets (6,) [rad], updated info) for a sanitised action."""
        if self.config.action_mode == "joint":
            q = jnp.clip(C.lerobot_to_rad(action), ARM_LO, ARM_HI).astype(jnp.float32)
            pos, rot = K.fk(q[:5])
            return q, info | {"ctrl": q, "ee_pos": pos, "ee_rot": rot}
        cfg = self.config
        dpos = action[:3] * cfg.ee_max_pos
        drot = action[3:6] * cfg.ee_max_rot
        target_pos = info["ee_pos"] + dpos
        target_rot = G.axis_angle_to_mat(drot) @ info["ee_rot"]
        arm = K.ik_solve(info["ctrl"][:5], target_pos, target_rot, steps=cfg.ik_iters)
        grip = ARM_LO[5] + action[6] * (ARM_HI[5] - ARM_LO[5])
        q = jnp.concatenate([arm, grip[None]])
        pos, rot = K.fk(arm)
        return q, info | {"ctrl": q, "ee_pos": pos, "ee_rot": rot}

    def prepare_step(self, state: State, action) -> tuple[jax.Array, dict, jax.Array]:
        """(joint targets (6,), info, velocity kick (nv,)) before physics: sanitise the action, count
        clipping, map it to joint targets; the kick is the task's bump of its object, if due now."""
        action, n_bad = sanitize_action(action, self.config.action_mode)
        q, info = self.joint_targets(state.info, action)
        task = state.info["task"]
        due = state.info["step"] == task.bump_step
        d = state.info["bump_dir"]
        dof = jnp.asarray(np.maximum(self.scene.obj_dof, 0))[task.target_obj]
        kick = jnp.zeros(self.mj_model.nv, jnp.float32)
        kick = jax.lax.dynamic_update_slice(kick, jnp.where(due, task.bump_speed, 0.0) * jnp.stack(
            [jnp.cos(d), jnp.sin(d), 0.0]), (dof,))
        return q, info | {"clipped": state.info["clipped"] + n_bad}, kick

    def finish_step(self, state: State, data, info: dict) -> State:
        """State after physics: faults (episode fails, data frozen), success, done, observation."""
        fault = _fault(data)
        failed = (fault > 0) | (state.info["fault"] > 0)
        data = jax.tree.map(lambda new, old: jnp.where(failed, old, new), data, state.data)
        step = state.info["step"] + 1
        in_time = step <= info["task"].max_steps  # a mixed batch may run past a short task's horizon
        ok = predicates.check(predicates.scene_features(data, self.scene), info["task"]) & ~failed & in_time
        hold = jnp.where(ok, state.info["hold"] + 1, 0)
        success = state.info["success"] | (hold >= info["task"].hold_steps)
        success_step = jnp.where(success & (state.info["success_step"] < 0), step, state.info["success_step"])
        fault = jnp.where(state.info["fault"] > 0, state.info["fault"], fault)
        info = info | {"step": step, "hold": hold, "success": success, "success_step": success_step, "fault": fault}
        done = success | (fault > 0) | (step >= info["task"].max_steps)
        metrics = {"success": success.astype(jnp.float32), "fault": fault, "clipped": info["clipped"]}
        return State(data=data, obs=self.observe(data, info), reward=success.astype(jnp.float32), done=done,
                     metrics=metrics, info=info)

    # --- the pure MJX API -------------------------------------------------------------------
    @full_precision
    def reset(self, rng: jax.Array, task) -> State:
        """A fresh episode of `task` (one episode; vmap for a batch)."""
        qpos, mocap_pos, mocap_quat, dr, k_next = self.spawn(rng, task)
        model = self.model_for(dr)
        data = mjx.make_data(model).replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat,
                                            ctrl=qpos[:6])
        data = mjx.forward(model, data)
        info = self.start_info(k_next, task, qpos, dr)
        return State(data=data, obs=self.observe(data, info), reward=jnp.zeros(()), done=jnp.zeros((), bool),
                     metrics=_zero_metrics(), info=info)

    @full_precision
    def step(self, state: State, action: jax.Array) -> State:
        """Apply one control action (held for `substeps` physics steps)."""
        q, info, kick = self.prepare_step(state, action)
        model = self.model_for(state.info["dr"])
        data = state.data.replace(ctrl=q.astype(state.data.ctrl.dtype), qvel=state.data.qvel + kick)
        data = jax.lax.fori_loop(0, self.config.substeps, lambda _, d: mjx.step(model, d), data)
        return self.finish_step(state, data, info)


@functools.lru_cache(maxsize=8)
def make_env(config: EnvConfig = EnvConfig()) -> SO101Env:
    """The environment of `config`, built once per process (its jitted functions are reused)."""
    return SO101Env(config)
