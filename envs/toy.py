"""Pure-JAX 2-D few-shot reaching family ("toy"), the fast test bed of TP-Flow.

A point agent in [-1, 1]^2 must reach one of 4 coloured targets (red, green, blue, yellow)
*from a given approach angle theta*: it has to pass the pre-goal point
`goal + PRE_DIST * (cos theta, sin theta)` before entering the goal, then enter the goal and
stay there. The instruction names only the colour, so theta is visible only in demonstrations.

Observation `state` (d_q = 11): [0:2] agent xy, [2:10] offsets (target - agent) of the red,
green, blue, yellow targets (fixed colour order), [10] time fraction t / T. Offsets instead of
absolute target positions: the same information, easier for a small network to act on precisely.
Action (d_a = 2): velocity command; `pos += GAIN * clip(action, -1, 1)` per step.

Tasks: 8 angles theta_j = j * 45 deg x 4 colours = 32 names "<colour>_<deg:03d>". The target
(held-out) split holds the 8 combos (colour (3j + 1) % 4, angle j): one per angle, each colour
twice; the source split holds the other 24. Every colour and every angle is seen in training.

Deviation from the brief (documented choice): targets lie in [-0.6, 0.6]^2 (not 0.8) so every
pre-goal point, and the expert's detour around the goal, stays inside the [-1, 1]^2 world.
"""
from __future__ import annotations

import difflib
import math
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

T = 48  # control steps per episode
GAIN = 0.15  # displacement per step at |action component| = 1
OBS_DIM = 11
ACTION_DIM = 2
COLOURS = ("red", "green", "blue", "yellow")
NUM_ANGLES = 8
PRE_DIST = 0.35  # pre-goal point distance from the goal
PRE_RADIUS = 0.1  # "passed the pre-goal point"
GOAL_RADIUS = 0.1  # "entered the goal"
FINAL_RADIUS = 0.08  # success: final distance to the goal
AVOID_RADIUS = 0.25  # the expert's detour circle around the goal in phase 1
TARGET_BOX = 0.6
TARGET_MIN_SEP = 0.5
START_BOX = 0.95
START_MIN_DIST = 0.6
T1_FRAC, T2_FRAC = 0.55, 0.85  # nominal arrival at the pre-goal point / goal, fractions of T
_TARGET_CANDIDATES = 512  # rejection sampling in `reset`: ~4.5% of target layouts are valid
_START_CANDIDATES = 256

TASK_NAMES = tuple(f"{c}_{45 * j:03d}" for j in range(NUM_ANGLES) for c in COLOURS)
_TARGET_SPLIT = tuple(f"{COLOURS[(3 * j + 1) % 4]}_{45 * j:03d}" for j in range(NUM_ANGLES))
_SPLITS = {
    "source": tuple(n for n in TASK_NAMES if n not in _TARGET_SPLIT),
    "target": _TARGET_SPLIT,
    "all": TASK_NAMES,
}


@struct.dataclass
class ToyTask:
    """One task (scalar fields) or a batch of tasks (fields with a leading axis)."""

    goal_index: jax.Array  # int32, colour index 0..3
    theta: jax.Array  # float32, approach angle in radians


@struct.dataclass
class ToyState:
    """State of one episode."""

    pos: jax.Array  # (2,) agent xy
    targets: jax.Array  # (4, 2) target xy in colour order
    t: jax.Array  # () int32 steps taken
    task: ToyTask
    min_dist_pre: jax.Array  # () min distance to the pre-goal point so far
    reached_pre: jax.Array  # () bool: within PRE_RADIUS of the pre-goal point before entering the goal
    entered_goal: jax.Array  # () bool: has been within GOAL_RADIUS of the goal
    nan_actions: jax.Array  # () int32 count of actions with a non-finite entry (replaced by 0)
    done: jax.Array  # () bool, t == T; `step` is then a no-op


@struct.dataclass
class ExpertStyle:
    """Per-demonstration style of the scripted expert (scalars, or a leading batch axis)."""

    t1: jax.Array  # arrival step at the pre-goal point
    t2: jax.Array  # arrival step at the goal
    speed: jax.Array  # multiplier of the feedback gain
    noise: jax.Array  # std of the Gaussian action noise


NOMINAL_STYLE = ExpertStyle(
    t1=np.float32(T1_FRAC * T), t2=np.float32(T2_FRAC * T), speed=np.float32(1.0), noise=np.float32(0.0)
)


def task_names(split: str = "all") -> tuple[str, ...]:
    """Task names of a split: 'source' (24), 'target' (8) or 'all' (32)."""
    if split not in _SPLITS:
        raise ValueError(f"split: expected one of {sorted(_SPLITS)}, got {split!r}")
    return _SPLITS[split]


def _check_name(name: str) -> None:
    if name not in TASK_NAMES:
        close = difflib.get_close_matches(str(name), TASK_NAMES, n=4, cutoff=0.4)
        raise ValueError(f"task name: unknown task {name!r}; close matches: {close}, expected '<colour>_<deg:03d>'")


def _parse(name: str) -> tuple[int, float]:
    _check_name(name)
    colour, deg = name.split("_")
    return COLOURS.index(colour), math.radians(int(deg))


def get_task(name: str) -> ToyTask:
    """ToyTask of a task name, e.g. 'red_045'."""
    goal_index, theta = _parse(name)
    return ToyTask(goal_index=jnp.int32(goal_index), theta=jnp.float32(theta))


def stack_tasks(names) -> ToyTask:
    """ToyTask with a leading (len(names),) axis."""
    parsed = {n: _parse(n) for n in set(names)}
    goal_index, theta = zip(*[parsed[n] for n in names])
    return ToyTask(goal_index=jnp.asarray(goal_index, jnp.int32), theta=jnp.asarray(theta, jnp.float32))


def instruction(name: str) -> str:
    """Language instruction: names the colour only, never the angle."""
    _check_name(name)
    return f"reach the {name.split('_')[0]} target"


def _goal_and_pre(targets: jax.Array, task: ToyTask) -> tuple[jax.Array, jax.Array]:
    goal = targets[task.goal_index]
    return goal, goal + PRE_DIST * jnp.stack([jnp.cos(task.theta), jnp.sin(task.theta)])


def _pick(cands: jax.Array, score: jax.Array, threshold: float) -> jax.Array:
    """First candidate with score >= threshold, else the best one."""
    return cands[jnp.argmax(jnp.minimum(score, threshold))]


def reset(rng: jax.Array, task: ToyTask) -> ToyState:
    """Random well-separated targets and a start at least START_MIN_DIST from every target."""
    # One flat RNG draw (compiles much faster on CPU than several or multi-dimensional ones).
    u = jax.random.uniform(rng, ((4 * _TARGET_CANDIDATES + _START_CANDIDATES) * 2,), minval=-1.0, maxval=1.0)
    cands = TARGET_BOX * u[: 8 * _TARGET_CANDIDATES].reshape(_TARGET_CANDIDATES, 4, 2)
    starts = START_BOX * u[8 * _TARGET_CANDIDATES :].reshape(_START_CANDIDATES, 2)
    pair = jnp.linalg.norm(cands[:, :, None] - cands[:, None], axis=-1) + 10.0 * jnp.eye(4)
    sep = pair.min(axis=(1, 2))
    targets = _pick(cands, sep, TARGET_MIN_SEP)
    pos = _pick(starts, jnp.linalg.norm(starts[:, None] - targets[None], axis=-1).min(-1), START_MIN_DIST)
    _, pre = _goal_and_pre(targets, task)
    return ToyState(
        pos=pos,
        targets=targets,
        t=jnp.int32(0),
        task=task,
        min_dist_pre=jnp.linalg.norm(pos - pre),
        reached_pre=jnp.bool_(False),
        entered_goal=jnp.bool_(False),
        nan_actions=jnp.int32(0),
        done=jnp.bool_(False),
    )


def sanitize_action(action: jax.Array) -> jax.Array:
    """(2,) -> (2,): non-finite entries -> 0, then clip to [-1, 1]."""
    return jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), -1.0, 1.0)


def step(state: ToyState, action: jax.Array) -> ToyState:
    """Apply one (2,) velocity command; a finished episode is left unchanged."""
    live = ~state.done
    pos = jnp.where(live, jnp.clip(state.pos + GAIN * sanitize_action(action), -1.0, 1.0), state.pos)
    goal, pre = _goal_and_pre(state.targets, state.task)
    d_pre = jnp.linalg.norm(pos - pre)
    t = state.t + live.astype(jnp.int32)
    return state.replace(
        pos=pos,
        t=t,
        min_dist_pre=jnp.minimum(state.min_dist_pre, d_pre),
        reached_pre=state.reached_pre | ((d_pre < PRE_RADIUS) & ~state.entered_goal),
        entered_goal=state.entered_goal | (jnp.linalg.norm(pos - goal) < GOAL_RADIUS),
        nan_actions=state.nan_actions + (live & ~jnp.all(jnp.isfinite(action))).astype(jnp.int32),
        done=t >= T,
    )


def observe(state: ToyState) -> jax.Array:
    """(11,) observation: pos (2), target offsets target - pos (8), t / T (1)."""
    offsets = (state.targets - state.pos[None]).reshape(-1)
    return jnp.concatenate([state.pos, offsets, (state.t / T)[None]]).astype(jnp.float32)


def goal_distance(state: ToyState) -> jax.Array:
    """() distance of the agent to its goal target."""
    return jnp.linalg.norm(state.pos - state.targets[state.task.goal_index])


def success(state: ToyState) -> jax.Array:
    """() bool: finished, passed the pre-goal point before entering the goal, ends near the goal."""
    return state.done & state.reached_pre & (goal_distance(state) < FINAL_RADIUS)


def sample_style(rng: jax.Array) -> ExpertStyle:
    """Random demo style: t1 = 0.55 T (+-15%), t2 = 0.85 T (+-5%), speed in [0.9, 1.1], noise 0.05."""
    u = 1.0 + jnp.array([0.15, 0.05, 0.1]) * jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0)
    return ExpertStyle(t1=T1_FRAC * T * u[0], t2=T2_FRAC * T * u[1], speed=u[2], noise=jnp.float32(0.05))


def _rot(v: jax.Array, angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _detour(pos: jax.Array, goal: jax.Array, pre: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Shortest path from pos to pre around the AVOID_RADIUS disc of the goal.

    Returns the unit direction of its first segment (2,) and its remaining length ().
    """
    v = pre - pos
    u = pos - goal
    d1 = jnp.maximum(jnp.linalg.norm(u), AVOID_RADIUS * 1.0001)
    s = jnp.clip(jnp.dot(-u, v) / (jnp.dot(v, v) + 1e-9), 0.0, 1.0)
    blocked = jnp.linalg.norm(u + s * v) < AVOID_RADIUS
    side = jnp.where(-u[0] * v[1] + u[1] * v[0] >= 0, 1.0, -1.0)  # go round on pre's side
    tangent = _rot(-u / d1, side * jnp.arcsin(AVOID_RADIUS / d1))
    dp = jnp.linalg.norm(pre - goal)
    cos_uv = jnp.dot(u, pre - goal) / (d1 * dp)
    arc = jnp.arccos(jnp.clip(cos_uv, -1.0, 1.0)) - jnp.arccos(AVOID_RADIUS / d1) - jnp.arccos(AVOID_RADIUS / dp)
    around = (
        jnp.sqrt(d1**2 - AVOID_RADIUS**2) + AVOID_RADIUS * jnp.maximum(arc, 0.0) + jnp.sqrt(dp**2 - AVOID_RADIUS**2)
    )
    straight = jnp.linalg.norm(v)
    direction = jnp.where(blocked, tangent, v / (straight + 1e-9))
    return direction, jnp.where(blocked, around, straight)


def expert_action(
    state: ToyState, task: ToyTask, noise_rng: jax.Array, style: ExpertStyle, language_only: bool | jax.Array = False
) -> jax.Array:
    """(2,) scripted feedback action of (pos, t / T, targets, task) for a given demo style.

    Phase 1 (t < style.t1): to the pre-goal point around the goal's AVOID_RADIUS disc, covering
    speed / (t1 - t) of the remaining path per step. Phase 2: straight into the goal, arriving by
    style.t2, then hold. `language_only` (bool, may be traced) ignores theta: straight to the goal.
    """
    goal, pre = _goal_and_pre(state.targets, task)
    t = state.t.astype(jnp.float32)
    frac = lambda arrival: jnp.minimum(style.speed / jnp.maximum(arrival - t, 1.0), 1.0)
    into_goal = (goal - state.pos) * frac(style.t2)
    direction, length = _detour(state.pos, goal, pre)
    move = jnp.where((t < style.t1) & ~jnp.asarray(language_only), direction * length * frac(style.t1), into_goal)
    return move / GAIN + style.noise * jax.random.normal(noise_rng, (2,))


def _broadcast_task(task: ToyTask, n: int) -> ToyTask:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"number of episodes: expected an int >= 1, got {n!r}")
    shapes = {jnp.shape(x) for x in (task.goal_index, task.theta)}
    if not shapes <= {(), (n,)}:
        raise ValueError(f"task: expected scalar fields or a leading axis of {n} episodes, got shapes {sorted(shapes)}")
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,)), task)


@partial(jax.jit, static_argnames="num_demos")
def rollout_expert(rng: jax.Array, task: ToyTask, num_demos: int, language_only: bool | jax.Array = False) -> dict:
    """Scripted demonstrations; `task` is one task or a batch of num_demos tasks.

    `language_only` is traced: the full and the language-only expert share one compilation.

    Returns "state" (N, T, 11), "actions" (N, T, 2) (as executed: clipped), "success" (N,),
    "final_dist" (N,), "min_dist_pre" (N,).
    """
    k_reset, k_style, k_noise = jax.random.split(rng, (3, num_demos))
    tasks = _broadcast_task(task, num_demos)
    states = jax.vmap(reset)(k_reset, tasks)
    styles = jax.vmap(sample_style)(k_style)

    def episode(state, task, style, key):
        def body(s, k):
            a = sanitize_action(expert_action(s, task, k, style, language_only))
            return step(s, a), (observe(s), a)

        final, (obs, acts) = jax.lax.scan(body, state, jax.random.split(key, T))
        return obs, acts, success(final), goal_distance(final), final.min_dist_pre

    obs, acts, ok, dist, dpre = jax.vmap(episode)(states, tasks, styles, k_noise)
    return {"state": obs, "actions": acts, "success": ok, "final_dist": dist, "min_dist_pre": dpre}


def rollout_policy(
    policy_chunk_fn: Callable[[jax.Array, jax.Array], jax.Array],
    rng: jax.Array,
    task: ToyTask,
    num_episodes: int,
    horizon: int = 16,
    exec_steps: int = 8,
) -> dict:
    """Closed-loop chunked rollout of num_episodes episodes (jittable; wrap it in jax.jit).

    policy_chunk_fn(obs (N, 11), rng) -> chunks (N, horizon, 2); the first exec_steps actions of
    each chunk are executed, then the policy replans: ceil(T / exec_steps) rounds.
    Returns "success" (N,), "final_dist" (N,), "min_dist_pre" (N,), "nan_actions" (N,),
    "actions" (N, T, 2) executed (sanitized), "chunks" (N, rounds, horizon, 2) as predicted.
    """
    if not 1 <= exec_steps <= horizon:
        raise ValueError(f"exec_steps: expected 1 <= exec_steps <= horizon={horizon}, got {exec_steps}")
    rounds = -(-T // exec_steps)
    keys = jax.random.split(rng, num_episodes + rounds)
    states = jax.vmap(reset)(keys[:num_episodes], _broadcast_task(task, num_episodes))

    def plan(states, key):
        chunk = policy_chunk_fn(jax.vmap(observe)(states), key)
        if chunk.shape != (num_episodes, horizon, ACTION_DIM):
            raise ValueError(
                f"policy_chunk_fn output: expected shape {(num_episodes, horizon, ACTION_DIM)}, got {chunk.shape}"
            )

        def execute(s, a):
            return jax.vmap(step)(s, a), jax.vmap(sanitize_action)(a)

        states, executed = jax.lax.scan(execute, states, jnp.swapaxes(chunk[:, :exec_steps], 0, 1))
        return states, (executed, chunk)

    final, (executed, chunks) = jax.lax.scan(plan, states, keys[num_episodes:])
    actions = jnp.moveaxis(executed, 2, 0).reshape(num_episodes, rounds * exec_steps, ACTION_DIM)[:, :T]
    return {
        "success": jax.vmap(success)(final),
        "final_dist": jax.vmap(goal_distance)(final),
        "min_dist_pre": final.min_dist_pre,
        "nan_actions": final.nan_actions,
        "final_pos": final.pos,
        "targets": final.targets,
        "actions": actions,
        "chunks": jnp.swapaxes(chunks, 0, 1),
    }


def make_toy_dataset(seed: int, split: str, demos_per_task: int) -> dict:
    """Successful expert demos of every task of a split.

    Returns name -> {"state" (N, T, 11) float32, "actions" (N, T, 2) float32,
    "lengths" (N,) int32 (all T), "instruction" str}, N = demos_per_task.
    """
    names = task_names(split)
    if not isinstance(demos_per_task, (int, np.integer)) or demos_per_task < 1:
        raise ValueError(f"demos_per_task: expected an int >= 1, got {demos_per_task!r}")
    extra = demos_per_task + max(4, demos_per_task // 4)  # spare episodes to drop the rare failures
    out = jax.device_get(
        rollout_expert(jax.random.PRNGKey(seed), stack_tasks(np.repeat(names, extra)), num_demos=len(names) * extra)
    )
    data = {}
    for i, name in enumerate(names):
        rows = np.arange(i * extra, (i + 1) * extra)[out["success"][i * extra : (i + 1) * extra]][:demos_per_task]
        if rows.size < demos_per_task:
            raise RuntimeError(f"task {name!r}: only {rows.size} of {extra} expert demos succeeded")
        data[name] = {
            "state": np.asarray(out["state"][rows], np.float32),
            "actions": np.asarray(out["actions"][rows], np.float32),
            "lengths": np.full(demos_per_task, T, np.int32),
            "instruction": instruction(name),
        }
    return data
