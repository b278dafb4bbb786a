"""The main job: demonstrations -> TP-Flow and CFM -> few-shot closed-loop evaluation -> tables and plots.

`tpflow-jax quickstart` (CPU, no downloads): the SO-101 simulator's quickstart suite
(tpflow_jax/eval/suites.py: three task families whose source tasks cover both values of the hidden
parameter, three held-out targets), state-only with the scene state, MuJoCo's C engine for physics:
  1. gen-demos of the source tasks (host backend) and of the held-out tasks' support pools,
  2. train `qs_tpflow` and `qs_cfm` (the same budget),
  3. evaluate both few-shot (K = 1, 2, 4) on the held-out tasks with the policy in the loop,
  4. compare: the paper's tables (Markdown + JSON) and, with matplotlib, the plots.
`--device gpu` runs the same at full size: 64px RGB, the whole source split, the seven
representative targets, `sim_tpflow` / `sim_cfm`, MJX for demos and evaluation.
`--suite toy` is the earlier quickstart on the 2-D toy family (four methods, SR@K only).
Writes OUT/demos, OUT/heldout_demos, OUT/<config>/ (run + eval/), OUT/compare/, OUT/report.md.
Run again with the same OUT it resumes: demos and training continue where they stopped, finished
evaluations of the latest checkpoints are reused (how `--device gpu` fits 10-minute GPU sessions).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from configs import get_config
from tpflow_jax.io import atomic_write_text


@dataclasses.dataclass(frozen=True)
class Plan:
    """What one quickstart size runs."""

    methods: tuple[str, ...]
    source: str  # gen-demos suite of the training demos
    episodes_per_task: int
    eval_suite: str
    shots: tuple[int, ...]
    queries: int
    seeds: int
    backend: str
    image_size: int
    state_obs: str
    batch_size: int


PLANS = {
    "cpu": Plan(methods=("qs_tpflow", "qs_cfm"), source="quickstart", episodes_per_task=32, eval_suite="quickstart",
                shots=(1, 2, 4), queries=24, seeds=2, backend="host", image_size=0, state_obs="scene", batch_size=96),
    "gpu": Plan(methods=("sim_tpflow", "sim_cfm"), source="source", episodes_per_task=64, eval_suite="representative",
                shots=(1, 2, 4, 6), queries=128, seeds=3, backend="mjx", image_size=64, state_obs="proprio",
                batch_size=1024),
}


def _check_methods(methods, plan: Plan, device: str) -> None:
    family = get_config(plan.methods[0]).model.obs
    if not methods:
        raise ValueError("--methods: empty; expected named configs separated by commas")
    for name in methods:
        obs = get_config(name).model.obs  # unknown names raise, listing the known ones
        if (obs.state_dim, obs.use_image, obs.image_size if obs.use_image else 0) != (
                family.state_dim, family.use_image, family.image_size if family.use_image else 0):
            raise ValueError(f"--methods: {name!r} observes state_dim={obs.state_dim}, image={obs.use_image}; the "
                             f"--device {device} quickstart's demos fit configs like {plan.methods[0]!r}")


def _finished_eval(run: Path, plan: Plan) -> dict | None:
    """The results of an earlier evaluation of this run's latest checkpoint with this plan, if any (a
    repeated quickstart resumes: demos and training resume, finished evaluations are reused)."""
    from tpflow_jax.checkpoint import resolve_checkpoint
    from tpflow_jax.eval import results

    if not (run / "eval" / results.RESULTS_FILE).is_file():
        return None
    r = results.load(run / "eval")
    p = r["protocol"]
    same = (p["suite"], p["shots"], p["queries"], len(p["seeds"]), p["backend"]) == (
        plan.eval_suite, list(plan.shots), plan.queries, plan.seeds, plan.backend)
    if same and r["checkpoint"]["step"] == resolve_checkpoint(run)[1]:
        print(f"   reusing {run / 'eval' / results.RESULTS_FILE} (same checkpoint step and protocol)", flush=True)
        return r
    return None


def quickstart(out: str | Path = "runs/quickstart", device: str = "cpu", progress: bool = True,
               methods: tuple[str, ...] | None = None, overrides: tuple[str, ...] = ()) -> dict:
    """Run the main job (see the module docstring); returns {"results": {config: results}, "timings", ...}.

    methods: named configs to train and compare instead of the plan's two (e.g. the CPU main table
    qs_tpflow, qs_cfm, qs_pooled, qs_incontext); each must be of the plan's family (its obs and demos).
    overrides: "FIELD=VALUE" changes to every method's config (e.g. "train.seed=1": another training seed
    on the same demos and evaluation)."""
    from envs.demos import generate_demos
    from envs.sim import EnvConfig
    from tpflow_jax.eval import suites
    from tpflow_jax.eval.compare import compare
    from tpflow_jax.eval.runner import evaluate
    from tpflow_jax.eval.support import ensure_heldout
    from tpflow_jax.train import train

    if device not in PLANS:
        raise ValueError(f"--device={device!r}: expected one of {sorted(PLANS)}")
    plan, out = PLANS[device], Path(out)
    if methods is not None:
        _check_methods(methods, plan, device)
        plan = dataclasses.replace(plan, methods=tuple(methods))
    for name in plan.methods:  # a bad override fails here, before any demo is generated
        get_config(name, list(overrides))
    timings, results = {}, {}

    def phase(name, fn):
        print(f"== {name}", flush=True)
        start = time.perf_counter()
        value = fn()
        timings[name] = time.perf_counter() - start
        return value

    source = ",".join(suites.QUICKSTART_SOURCE) if plan.source == "quickstart" else plan.source
    demos = out / "demos"
    phase("demos: source tasks", lambda: generate_demos(
        demos, source, plan.episodes_per_task, image_size=plan.image_size, backend=plan.backend, resume=True,
        batch_size=plan.batch_size, shard_size=min(plan.episodes_per_task, plan.batch_size), state_obs=plan.state_obs,
        progress=progress))
    env_cfg = EnvConfig(action_mode="ee", image_size=plan.image_size, state_obs=plan.state_obs)
    heldout = out / "heldout_demos"
    names = suites.eval_tasks(plan.eval_suite)
    # as many held-out demos per task as source demos: every rollout call then has the same batch size
    pool = max(2 * max(plan.shots), plan.episodes_per_task)
    phase("demos: held-out support pools", lambda: ensure_heldout(
        heldout, names, env_cfg, pool, backend=plan.backend, seed=0, batch_size=plan.batch_size, progress=progress))
    for name in plan.methods:
        cfg = get_config(name, [f"data.root={demos}", *overrides])
        phase(f"train {name}", lambda cfg=cfg: train(cfg, out / name, progress=progress))
        results[name] = phase(f"eval {name}", lambda name=name: _finished_eval(out / name, plan) or evaluate(
            out / name, out / name / "eval", suite=plan.eval_suite, shots=plan.shots, queries=plan.queries,
            seeds=plan.seeds, backend=plan.backend, batch_size=plan.batch_size, demos=heldout, progress=progress))
    cmp = phase("compare", lambda: compare([out / n / "eval" for n in plan.methods], out / "compare",
                                           title=f"# tpflow-jax quickstart ({device}): few-shot closed-loop evaluation"))
    total = sum(timings.values())
    report = "\n".join([
        cmp["markdown"], "## Wall time per phase", "",
        "| phase | seconds |", "|---|---|", *[f"| {k} | {v:.0f} |" for k, v in timings.items()],
        f"| total | {total:.0f} |", "",
        "Files: " + ", ".join([str(out / n / "eval" / "report.md") for n in plan.methods] + [cmp["report"]]
                              + cmp["plots"]), ""])
    atomic_write_text(out / "report.md", report)
    atomic_write_text(out / "timings.json", json.dumps({k: round(v, 1) for k, v in timings.items()}, indent=1))
    from tpflow_jax.eval.tables import fewshot_table

    print("\n" + fewshot_table(list(results.values())))
    print(f"\nreport: {out / 'report.md'}   tables: {cmp['report']}   runs: {out}/<config>/ (eval/ inside)")
    print("plots: " + (", ".join(cmp["plots"]) if cmp["plots"] else cmp["plots_skipped"]))
    print(f"wall time {total:.0f} s")
    return {"results": results, "timings": timings, "compare": cmp}
