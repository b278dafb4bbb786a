"""Task listing, expert checks and demonstration generation: the simulator's `tpflow-jax` commands.

Usage (`tpflow-jax <command> --help` for every flag):

    tpflow-jax tasks [--suite all] [--json]
        every registered task: split, group, instruction, support perturbation, max steps
    tpflow-jax check-experts [--suite quick] [--episodes 8] [--json experts.json] [--backend host|mjx]
                             [--scene full|suite]
        per task, success rate of the full expert and of the language-only expert (which knows only
        the instruction, not the hidden parameters); exit code 1 if an expert SR < --min-sr (0.95)
    tpflow-jax gen-demos [--suite source] --episodes-per-task 64 --out DIR [--image-size 0]
                         [--action-mode ee|joint] [--state-obs proprio|scene] [--backend host|mjx]
                         [--seed 0] [--scene full|suite] [--resume]
        expert demonstrations in the `tpflow-sim-demos` format (docs/DATASET.md); train on them
        with `data.source=sim data.root=DIR`

Suites (`--suite`): a split (`source`, `target`, `diagnostic`), `all`, `quick` (`QUICK_SUITE`:
4 source + 2 target tasks, for CPU runs), or task names separated by commas. Backends: `host` runs the physics in MuJoCo's C engine
(CPU, fast there), `mjx` in one jitted `lax.scan` (GPU). `--scene suite` (both commands) simulates a copy of
the scene that holds only the suite's objects and fixtures (`EnvConfig.scene_tasks`; envs/README.md): a suite
of one family runs several times faster on MJX; a dataset records it in `generator.env_config.scene`.

Batches and seeds: episodes run through `envs.rollout.rollout_expert`, several tasks per call
(at most --batch-size episodes; tasks sorted longest first so a call's horizon fits its tasks).
A call's PRNG key comes from a deterministic batch seed, `batch_seed(seed, name)` (SHA-256, a
multiple of 2**16); the episode at position p of the call records the int64 seed
`batch_seed + p`. gen-demos: the suite's tasks are cut into fixed groups of batch_size //
shard_size tasks (`shard_groups`); call (i, k) runs shard i (episodes i * shard_size ...) of every
task of group k with `batch_seed(seed, "demo/i/k")`, and each task's slice becomes its shard i
(shard.json `info` names the call's tasks and the slice's offset, which with the seed reproduces
it). A resumed run skips every shard listed in dataset.json and reruns a call whose shards are
only partly written in full, so the missing shards come out exactly as in an uninterrupted run;
the stored `generator` metadata (checked on resume) pins seed, shard size, batch size and backend.
Growing `--episodes-per-task` on resume adds shards. With `--backend mjx` every call is padded to
the same batch size and horizon (extra episodes of the longest task, dropped), so its compiled
rollout (cached per config and horizon in `envs.rollout`) is reused.

What is stored (gen-demos): every episode, failed ones too, with `success` (the reader drops
failures by default), `phase`, `hidden` (the task's NUM_HIDDEN hidden parameters) and `seed`;
arrays of a shard are cut to the task's `max_steps`. Diagnostic tasks store their support
demonstrations: those whose perturbation changes the recording (clutter, pose_shift,
shifted_press; `envs.perturb.support_task`) are recorded with it, the others (subsample8,
failed_demo, occlusion) are applied to the stored demos at evaluation time
(`envs.perturb.degrade_support`). The perturbation of each
such task is recorded in the dataset metadata, `meta.generator.perturbations` ({task: name}); the
task's `group` stays the registry's group ("diagnostics").

Episodes are judged within the task's own `max_steps`: in a batch that mixes tasks, the rollout
runs for the longest task's horizon, and a success after a task's `max_steps` does not count
(`success_step` > max_steps is cleared here).
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

SPLIT_SUITES = ("source", "target", "diagnostic")
SUITES = SPLIT_SUITES + ("all", "quick")
# Small suite for CPU: one task of each of four source families and two held-out targets.
QUICK_SUITE = ("lift_red_cube_left", "tray_red_cube_a", "place_red_cube_front_of_mark", "press_stapler_06cm",
               "tray_purple_cube_b", "press_stapler_08cm")
MIN_EXPERT_SR = 0.95
DEFAULT_BATCH = 256
DEFAULT_SHARD = 64
GENERATOR_VERSION = 1


# ------------------------------------------------------------------------------------------------
# suites and the task table


def suite_tasks(suite: str) -> tuple[str, ...]:
    """Task names of a suite: a split name, "all", "quick", or task names separated by commas
    (ValueError listing the valid ones)."""
    from envs.tasks import TASK_NAMES, get_spec, task_names

    if suite not in SUITES and ("," in suite or suite in TASK_NAMES):
        return tuple(get_spec(n.strip()).name for n in suite.split(",") if n.strip())
    if suite in SPLIT_SUITES:
        return task_names(suite)
    if suite == "all":
        return tuple(TASK_NAMES)
    if suite == "quick":
        for n in QUICK_SUITE:
            get_spec(n)  # fails loudly if the registry renamed one
        return QUICK_SUITE
    raise ValueError(f"suite: unknown suite {suite!r}; valid: {', '.join(SUITES)}, or task names separated by "
                     "commas (representative, paper and quickstart are evaluation suites: `tpflow-jax eval --suite`)")


SCENES = ("full", "suite")


def scene_tasks(scene: str, names) -> tuple[str, ...]:
    """EnvConfig.scene_tasks for --scene: "full" the task-suite scene (()), "suite" only what `names` use."""
    if scene not in SCENES:
        raise ValueError(f"--scene={scene!r}: expected one of {', '.join(SCENES)}")
    return tuple(names) if scene == "suite" else ()


def task_table(suite: str = "all") -> list[dict]:
    """One row per task of the suite: name, split, group, instruction, perturbation, max_steps."""
    from envs.tasks import get_spec

    rows = []
    for name in suite_tasks(suite):
        spec = get_spec(name)
        rows.append({"name": name, "split": spec.split, "group": spec.group, "instruction": spec.instruction,
                     "perturbation": spec.perturbation, "max_steps": int(spec.build().max_steps)})
    return rows


def format_task_table(rows: list[dict]) -> str:
    cols = ("name", "split", "group", "perturbation", "max_steps", "instruction")
    return _table(cols, [[str(r[c]) for c in cols] for r in rows])


def _table(header, rows) -> str:
    widths = [max(len(str(h)), *(len(r[i]) for r in rows)) if rows else len(str(h)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


# ------------------------------------------------------------------------------------------------
# seeds and batched rollouts


def batch_seed(seed: int, namespace: str) -> int:
    """Deterministic seed of one rollout batch: SHA-256 of (run seed, namespace), 47 bits, times 2**16.

    The episode at position p of the batch records seed `batch_seed + p` (p < 2**16), so the
    batch's seed is `seed & ~0xffff` of any of its episodes; its PRNG key is `episode_key(batch_seed)`.
    """
    digest = hashlib.sha256(f"{int(seed)}/{namespace}".encode()).digest()
    return (int.from_bytes(digest[:8], "little") & (2**47 - 1)) << 16


def episode_key(seed) -> np.ndarray:
    """Threefry PRNG key(s) (..., 2) uint32 of int64 seed(s): [seed >> 32, seed & 0xffffffff] (what
    `jax.random.PRNGKey` gives for a 64-bit seed when x64 is on; with x64 off it would truncate)."""
    s = np.asarray(seed, np.int64).astype(np.uint64)
    return np.stack([(s >> np.uint64(32)).astype(np.uint32), (s & np.uint64(0xFFFFFFFF)).astype(np.uint32)], -1)


def run_batch(config, names, seed: int, *, language_only=False, backend: str = "host", pad_to: int | None = None,
              pad_task: str | None = None, support: bool = False) -> dict:
    """`envs.rollout.rollout_expert` on tasks `names` with the key of batch seed `seed`.

    pad_to / pad_task: append episodes of `pad_task` up to `pad_to` episodes (the same shapes every
    call, so the persistent compilation cache serves MJX calls after the first; padding with the
    longest task fixes the horizon too) and drop them from the result. support: roll out the tasks
    that record the support demonstrations (`envs.perturb.support_task`: a diagnostic task's
    distractor, shifted pose or shifted press point) instead of the tasks themselves
    (JAX's partitionable threefry split and NumPy's sequential draws make the real episodes
    independent of the padding). Successes after a task's own max_steps (mixed batches run for the
    longest task's horizon) are cleared and lengths recomputed per task. Adds "max_steps" (B,).
    """
    from envs import rollout
    from envs.tasks import stack_tasks

    names = list(names)
    n = len(names)
    if n == 0:
        raise ValueError("run_batch: expected at least one episode")
    pad = max(0, (pad_to or n) - n)
    lang = np.broadcast_to(np.asarray(language_only, bool), (n,))
    names_all = names + [pad_task or names[0]] * pad
    if support:
        from envs.perturb import support_task
        from envs.task import stack

        built = {n: support_task(n) for n in dict.fromkeys(names_all)}
        tasks = stack([built[n] for n in names_all])
    else:
        tasks = stack_tasks(names_all)
    rec = rollout.rollout_expert(config, tasks, jnp.asarray(episode_key(seed)),
                                 language_only=np.concatenate([lang, np.zeros(pad, bool)]), backend=backend)
    rec = {k: np.asarray(v)[:n] for k, v in rec.items()}
    max_steps = np.asarray(tasks.max_steps)[:n].astype(np.int32)
    step = rec["success_step"]
    ok = rec["success"] & (step >= 1) & (step <= max_steps)
    rec["success"] = ok
    rec["success_step"] = np.where(ok, step, -1).astype(np.int32)
    rec["lengths"] = np.where(ok, np.minimum(step + rollout.SETTLE_STEPS, max_steps), max_steps).astype(np.int32)
    rec["max_steps"] = max_steps
    return rec


# ------------------------------------------------------------------------------------------------
# check-experts


def check_experts(suite: str = "quick", episodes: int = 8, *, backend: str = "host", seed: int = 0,
                  action_mode: str = "ee", batch_size: int = DEFAULT_BATCH, min_sr: float = MIN_EXPERT_SR,
                  progress: bool = True, language_only_episodes: int | None = None,
                  on_partial=None, scene: str = "full") -> dict:
    """Success rates of the full and the language-only expert per task of the suite
    (`episodes` full-expert and `language_only_episodes`, default `episodes`, language-only episodes).

    Episodes of several tasks share one rollout call (<= batch_size episodes, longest tasks first).
    *_faults count the episodes that faulted, *_fault_kinds name their faults ({fault: episodes}, envs.sim.FAULTS).
    Returns {"tasks": {name: {split, group, expert_sr, language_only_sr, episodes, expert_faults,
    language_only_faults, expert_fault_kinds, language_only_fault_kinds}}, "groups": {group: {expert_sr,
    language_only_sr, tasks}}, "splits": {...},
    "failed": [tasks with expert_sr < min_sr], "config": {...}}.
    on_partial(result), if given, is called after every rollout call but the last with the same layout
    over the tasks whose episodes have all run, plus "partial": {"calls_done", "calls", "tasks_pending"}
    (so a run cut short still leaves what it finished).
    """
    from envs.sim import FAULTS, EnvConfig
    from envs.tasks import get_spec
    from tpflow_jax.progress import progress_bar

    _check_int("--episodes", episodes, 1)
    lo_episodes = episodes if language_only_episodes is None else language_only_episodes
    _check_int("--language-only-episodes", lo_episodes, 1)
    _check_int("--batch-size", batch_size, 1)
    names = suite_tasks(suite)
    config = EnvConfig(action_mode=action_mode, scene_tasks=scene_tasks(scene, names))
    max_steps = {n: int(get_spec(n).build().max_steps) for n in names}
    order = sorted(names, key=lambda n: -max_steps[n])
    entries = [(n, lo) for n in order for lo in (False, True) for _ in range(lo_episodes if lo else episodes)]
    chunks = [entries[i:i + batch_size] for i in range(0, len(entries), batch_size)]
    pad_to = _mjx_size(len(chunks[0])) if backend == "mjx" else None
    success = {(n, lo): [] for n in names for lo in (False, True)}
    faults = {(n, lo): {} for n in names for lo in (False, True)}  # fault name -> episodes
    t0 = time.perf_counter()

    def summary(done: list) -> dict:
        tasks = {}
        for n in done:
            spec = get_spec(n)
            tasks[n] = {"split": spec.split, "group": spec.group, "expert_sr": float(np.mean(success[(n, False)])),
                        "language_only_sr": float(np.mean(success[(n, True)])), "episodes": episodes,
                        "language_only_episodes": lo_episodes,
                        "expert_faults": sum(faults[(n, False)].values()),
                        "language_only_faults": sum(faults[(n, True)].values()),
                        "expert_fault_kinds": dict(faults[(n, False)]), "language_only_fault_kinds": dict(faults[(n, True)])}
        return {"tasks": tasks, "groups": _means(tasks, "group"), "splits": _means(tasks, "split"),
                "failed": [n for n, t in tasks.items() if t["expert_sr"] < min_sr],
                "config": {"suite": suite, "episodes": episodes, "language_only_episodes": lo_episodes,
                           "backend": backend, "seed": seed, "action_mode": action_mode, "batch_size": batch_size,
                           "scene": scene, "min_sr": min_sr, "wall_s": round(time.perf_counter() - t0, 3)}}

    bar = progress_bar(len(entries), f"check-experts ({_suite_label(suite, names)}, {backend})", enabled=progress)
    try:
        for c, chunk in enumerate(chunks):
            rec = run_batch(config, [e[0] for e in chunk], batch_seed(seed, f"check/{suite}/{episodes}/{c}"),
                            language_only=np.array([e[1] for e in chunk]), backend=backend, pad_to=pad_to,
                            pad_task=order[0])
            for i, key in enumerate(chunk):
                success[key].append(bool(rec["success"][i]))
                if rec["fault"][i] > 0:
                    name = FAULTS[int(rec["fault"][i])]
                    faults[key][name] = faults[key].get(name, 0) + 1
            bar.update(len(chunk))
            if on_partial is not None and c + 1 < len(chunks):
                done = [n for n in names if len(success[(n, False)]) == episodes
                        and len(success[(n, True)]) == lo_episodes]
                on_partial(summary(done) | {"partial": {"calls_done": c + 1, "calls": len(chunks),
                                                        "tasks_pending": [n for n in names if n not in done]}})
    finally:
        bar.close()
    return summary(names)


def _suite_label(suite: str, names) -> str:
    return f"{len(names)} tasks" if "," in suite else suite


def _check_int(flag: str, value, lo: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{flag}={value!r}: expected an int >= {lo}")


def _mjx_size(full: int) -> int:
    """Episodes per MJX call: the largest batch plus one padding slot for the longest task (so every
    call has the same batch size and horizon), rounded up to a multiple of 8."""
    return -(-(full + 1) // 8) * 8


def _means(tasks: dict, field: str) -> dict:
    out = {}
    for t in tasks.values():
        out.setdefault(t[field], []).append(t)
    return {g: {"expert_sr": float(np.mean([t["expert_sr"] for t in ts])),
                "language_only_sr": float(np.mean([t["language_only_sr"] for t in ts])), "tasks": len(ts)}
            for g, ts in out.items()}


def format_expert_table(result: dict) -> str:
    rows = [[n, t["split"], t["group"], f"{t['expert_sr']:.2f}", f"{t['language_only_sr']:.2f}"]
            for n, t in result["tasks"].items()]
    out = [_table(("task", "split", "group", "expert SR", "language-only SR"), rows), ""]
    rows = [[g, str(m["tasks"]), f"{m['expert_sr']:.2f}", f"{m['language_only_sr']:.2f}"]
            for g, m in result["groups"].items()]
    out.append(_table(("group", "tasks", "expert SR", "language-only SR"), rows))
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------
# gen-demos


def demo_meta(suite: str, *, image_size: int = 0, action_mode: str = "ee", backend: str = "host", seed: int = 0,
              shard_size: int = DEFAULT_SHARD, batch_size: int = DEFAULT_BATCH, state_obs: str = "proprio",
              randomize: bool = True, scene: str = "full"):
    """The DatasetMeta gen-demos writes (compared field by field on --resume)."""
    from envs.dataset import DatasetMeta
    from envs.sim import ACTION_FIELDS, EnvConfig
    from envs.tasks import get_spec

    config = EnvConfig(action_mode=action_mode, image_size=image_size, state_obs=state_obs, randomize=randomize)
    perturbations = {n: get_spec(n).perturbation for n in suite_tasks(suite) if get_spec(n).perturbation != "none"}
    generator = {"sim": "envs.sim.SO101Env", "expert": "envs.expert (scripted waypoints, style on)",
                 "version": GENERATOR_VERSION, "backend": backend, "seed": int(seed), "shard_size": int(shard_size),
                 "batch_size": int(batch_size),
                 "seed_scheme": "batch (shard i, group k): envs.demos.batch_seed(seed, 'demo/i/k') + position",
                 "env_config": {k: getattr(config, k) for k in ("control_hz", "camera", "randomize", "ik_iters",
                                                               "ee_max_pos", "ee_max_rot")}
                 | ({"scene": scene} if scene != "full" else {}),  # datasets made before --scene stay resumable
                 "perturbations": perturbations}
    return DatasetMeta(suite=suite, action_mode=action_mode, control_hz=config.control_hz,
                       state_fields=list(config.state_fields), action_fields=list(ACTION_FIELDS[action_mode]),
                       image_size=image_size or None, generator=generator)


def generate_demos(out, suite: str = "source", episodes_per_task: int = 64, *, image_size: int = 0,
                   action_mode: str = "ee", backend: str = "host", seed: int = 0, resume: bool = False,
                   overwrite: bool = False, shard_size: int = DEFAULT_SHARD, batch_size: int = DEFAULT_BATCH,
                   state_obs: str = "proprio", randomize: bool = True, progress: bool = True,
                   scene: str = "full") -> dict:
    """Write expert demonstrations of every task of the suite into `out` (see the module docstring).
    randomize=False turns the domain randomisation off (EnvConfig.randomize; the task's own pose ranges stay).

    Returns {"root", "written": [(task, shard index)], "skipped": [...], "episodes": {task: n},
    "successful": {task: n}, "wall_s"} (episodes/successful: totals in the dataset afterwards).
    """
    from envs.dataset import DemoWriter, TaskMeta
    from envs.sim import EnvConfig
    from envs.tasks import get_spec
    from tpflow_jax.progress import progress_bar

    for flag, v, lo in (("--episodes-per-task", episodes_per_task, 1), ("--shard-size", shard_size, 1),
                        ("--batch-size", batch_size, 1), ("--image-size", image_size, 0)):
        _check_int(flag, v, lo)
    if shard_size > batch_size or batch_size >= 2**16 - 8:
        raise ValueError(f"--shard-size={shard_size}, --batch-size={batch_size}: expected shard size <= batch size "
                         f"< {2**16 - 8}")
    if backend not in ("host", "mjx"):
        raise ValueError(f"--backend={backend!r}: expected 'host' or 'mjx'")
    names = suite_tasks(suite)
    config = EnvConfig(action_mode=action_mode, image_size=image_size, state_obs=state_obs, randomize=randomize,
                       scene_tasks=scene_tasks(scene, names))
    meta = demo_meta(suite, image_size=image_size, action_mode=action_mode, backend=backend, seed=seed,
                     shard_size=shard_size, batch_size=batch_size, state_obs=state_obs, randomize=randomize,
                     scene=scene)
    specs = {n: get_spec(n) for n in names}
    max_steps = {n: int(specs[n].build().max_steps) for n in names}
    groups = shard_groups(names, max_steps, min(shard_size, episodes_per_task), batch_size)
    n_shards = -(-episodes_per_task // shard_size)
    count = lambda i: min(shard_size, episodes_per_task - i * shard_size)  # noqa: E731  episodes of shard i
    pad_to = _mjx_size(len(groups[0]) * count(0)) if backend == "mjx" else None
    t0 = time.perf_counter()
    written, skipped = [], []
    with DemoWriter(out, meta, resume=resume, overwrite=overwrite) as w:
        plan = []  # (shard index, group index, tasks of the group still missing that shard)
        for i in range(n_shards):
            for k, group in enumerate(groups):
                missing = [n for n in group if not w.has_shard(n, i)]
                skipped += [(n, i) for n in group if n not in missing]
                if missing:
                    plan.append((i, k, missing))
        total = sum(len(m) * count(i) for i, _, m in plan)
        bar = progress_bar(total, f"gen-demos ({_suite_label(suite, names)}, {backend})", enabled=progress)
        try:
            for i, k, missing in plan:
                group, e = groups[k], count(i)
                bseed = batch_seed(seed, f"demo/{i}/{k}")
                tb = time.perf_counter()
                # the whole group runs (also tasks whose shard i exists) so every shard is the same
                # whether or not the run was interrupted
                rec = run_batch(config, [n for n in group for _ in range(e)], bseed, backend=backend, pad_to=pad_to,
                                pad_task=groups[0][0], support=True)
                wall = time.perf_counter() - tb
                for t, n in enumerate(group):
                    if n not in missing:
                        continue
                    sl, steps = slice(t * e, (t + 1) * e), max_steps[n]
                    batch = {"state": rec["state"][sl, :steps], "actions": rec["actions"][sl, :steps],
                             "lengths": rec["lengths"][sl], "phase": rec["phase"][sl, :steps],
                             "success": rec["success"][sl], "seed": bseed + np.arange(t * e, (t + 1) * e),
                             "hidden": rec["hidden"][sl]}
                    if image_size:
                        batch["image"] = rec["image"][sl, :steps]
                    info = {"wall_s": round(wall / len(group), 3), "batch_tasks": list(group), "batch_offset": t * e,
                            "faults": int(np.sum(rec["fault"][sl] > 0)), "first_episode": i * shard_size}
                    spec = specs[n]
                    w.write_shard(TaskMeta(n, spec.instruction, spec.split, spec.group), batch, index=i, info=info)
                    written.append((n, i))
                    bar.update(e)
        finally:
            bar.close()
        table = w.tasks
    return {"root": str(out), "written": written, "skipped": skipped,
            "episodes": {n: table[n]["episodes"] for n in names if n in table},
            "successful": {n: table[n]["successful"] for n in names if n in table},
            "wall_s": round(time.perf_counter() - t0, 3)}


def shard_groups(names, max_steps: dict, shard_size: int, batch_size: int) -> list[list[str]]:
    """Tasks whose shards share a rollout call: longest tasks first, batch_size // shard_size per group
    (gen-demos passes min(shard size, episodes per task))."""
    order = sorted(names, key=lambda n: -max_steps[n])  # stable: suite order within equal lengths
    g = max(1, batch_size // shard_size)
    return [order[i:i + g] for i in range(0, len(order), g)]


def write_json(path, obj) -> None:
    from tpflow_jax.io import atomic_write_text

    atomic_write_text(Path(path), json.dumps(obj, indent=2) + "\n")
