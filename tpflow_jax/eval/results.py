"""The results file of an evaluation (`results.json`, schema "tpflow-eval-results", version 1) and
the summary metrics computed from it.

Top level: schema, schema_version, method (config name), description, config (the checkpoint's
config dict), checkpoint {path, step}, protocol {suite, tasks, groups {task: group}, perturbations
{task: name}, shots, queries, seeds, backend, action_mode, state_obs, image_size, exec_steps,
ode_steps, chunk_horizon, pool {task: successful held-out demos}, demos, quality_k, jerk_threshold, bump {step, speed_m_s},
batch_size (episodes per rollout call, after any out-of-memory halving)},
cells [{task, condition (main | clean | bumped), k, seed, group, episodes {success, success_step,
fault, steps, smoothness, action_norm, replan_error, jerk_events}: one list entry per query episode,
in query order; null where undefined}], probes {stability [{task, seed, k, cosine}], gates [{task,
seed, noise, gate}]}, latency {chunk_ms_b1, [host_loop_call_ms], device, rollout_devices}, timings, versions, and
summary (`summarise`, recomputed by every reader from the cells).

Rates carry 95% percentile-bootstrap intervals over episodes and seeds: a two-stage bootstrap
(metrics.bootstrap_ci with groups = seed: seeds resampled, then episodes within each seed).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tpflow_jax import metrics

SCHEMA = "tpflow-eval-results"
SCHEMA_VERSION = 1
EPISODE_FIELDS = ("success", "success_step", "fault", "steps", "smoothness", "action_norm", "replan_error",
                  "jerk_events")
QUALITY = ("smoothness", "replan_error", "action_norm", "jerk_events")
# the roughness probe (probes.py): chunk smoothness with the prior's noise and without, the prior mean's, sigma
ROUGHNESS = ("chunk", "chunk_eps0", "prior_mean", "sigma")
RESULTS_FILE, REPORT_FILE = "results.json", "report.md"


def _json_list(x) -> list:
    x = np.asarray(x)
    if np.issubdtype(x.dtype, np.floating):
        return [None if not np.isfinite(v) else round(float(v), 6) for v in x]
    return x.astype(np.int64).tolist()


def build(cfg, *, checkpoint, step, suite, names, shots, queries, seeds, backend, env_cfg, ode_steps, pool, demos,
          kq, jerk_threshold, cells, ep, outcome, probes, latency, timings, bump, batch_size) -> dict:
    """The results dict of one evaluation run (see the module docstring)."""
    import jax

    from configs.serialize import config_to_dict
    from envs.tasks import get_spec

    out_cells = []
    for i, c in enumerate(cells):
        rows = np.flatnonzero(ep["cell"] == i)
        out_cells.append({"task": c.task, "condition": c.condition, "k": c.k, "seed": c.seed,
                          "group": get_spec(c.task).group,
                          "episodes": {f: _json_list(outcome[f][rows]) for f in EPISODE_FIELDS}})
    result = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "method": cfg.name, "description": cfg.description,
        "config": config_to_dict(cfg), "checkpoint": {"path": checkpoint, "step": int(step)},
        "protocol": {"suite": suite, "tasks": list(names), "groups": {n: get_spec(n).group for n in names},
                     "perturbations": {n: get_spec(n).perturbation for n in names
                                       if get_spec(n).perturbation != "none"},
                     "shots": list(shots), "queries": queries, "seeds": list(range(seeds)), "backend": backend,
                     "action_mode": env_cfg.action_mode, "state_obs": env_cfg.state_obs,
                     "image_size": env_cfg.image_size, "exec_steps": cfg.eval.exec_steps, "ode_steps": ode_steps,
                     "chunk_horizon": cfg.model.horizon, "pool": pool, "demos": demos, "quality_k": kq,
                     "jerk_threshold": jerk_threshold, "bump": {"step": bump[0], "speed_m_s": bump[1]},
                     "batch_size": batch_size},
        "cells": out_cells, "probes": probes, "latency": latency,
        "timings": {k: round(v, 3) for k, v in timings.items()},
        "versions": {"jax": jax.__version__, "backend_device": str(jax.devices()[0].device_kind)},
    }
    result["summary"] = summarise(result)
    return result


def write(out: str | Path, result: dict) -> None:
    """OUT/results.json and OUT/report.md, each written atomically."""
    from tpflow_jax.eval.tables import run_report
    from tpflow_jax.io import atomic_write_text

    out = Path(out)
    atomic_write_text(out / RESULTS_FILE, json.dumps(result, indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / REPORT_FILE, run_report(result))


def load(path: str | Path) -> dict:
    """A results file (or a run directory holding one), validated; summary recomputed from the cells."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS_FILE
    if not path.is_file():
        raise ValueError(f"results: {path} does not exist (expected the results.json of `tpflow-jax eval --out DIR`)")
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"results file {path} is corrupted: not valid JSON ({err})") from None
    where = f"results file {path}"
    if isinstance(data, dict) and "schema" not in data and "sr_at_k" in data:
        raise ValueError(f"{where}: a toy-family evaluation (SR@K only); compare and seeds read the simulator's "
                         f"evaluations ({SCHEMA!r})")
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ValueError(f"{where}: field schema={data.get('schema') if isinstance(data, dict) else None!r}; "
                         f"expected {SCHEMA!r}")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{where}: field schema_version={data.get('schema_version')!r}; this version of tpflow-jax "
                         f"reads version {SCHEMA_VERSION}")
    for key, kind in (("method", str), ("config", dict), ("protocol", dict), ("cells", list), ("probes", dict),
                      ("latency", dict)):
        if key not in data:
            raise ValueError(f"{where}: missing field {key!r}")
        if not isinstance(data[key], kind):
            raise ValueError(f"{where}: field {key} is a {type(data[key]).__name__}; expected a {kind.__name__}")
    if not isinstance(data["protocol"].get("queries"), int):
        raise ValueError(f"{where}: field protocol.queries={data['protocol'].get('queries')!r}; expected an int")
    for i, cell in enumerate(data["cells"]):
        eps = cell.get("episodes") if isinstance(cell, dict) else None
        if not isinstance(eps, dict) or any(f not in eps for f in EPISODE_FIELDS):
            raise ValueError(f"{where}: cells[{i}].episodes: expected the lists {list(EPISODE_FIELDS)}")
        sizes = {len(eps[f]) for f in EPISODE_FIELDS}
        if sizes != {data["protocol"]["queries"]}:
            raise ValueError(f"{where}: cells[{i}].episodes: list lengths {sorted(sizes)}; expected "
                             f"protocol.queries={data['protocol']['queries']}")
    data["summary"] = summarise(data)
    return data


# ---- summary ----------------------------------------------------------------------------------------
def _values(cells, field) -> tuple[np.ndarray, np.ndarray]:
    """(values, seed per value) of one episode field over cells, undefined entries dropped."""
    vals, seeds = [], []
    for c in cells:
        for v in c["episodes"][field]:
            if v is not None:
                vals.append(float(v))
                seeds.append(c["seed"])
    return np.asarray(vals, np.float64), np.asarray(seeds)


def _ci(values, seeds, seed: int = 0) -> dict | None:
    if len(values) == 0:
        return None
    return metrics.bootstrap_ci(values, seed=seed, groups=seeds)


def _rate(cells, seed: int = 0) -> dict | None:
    return _ci(*_values(cells, "success"), seed=seed)


def _horizon(cells) -> dict | None:
    steps, seeds = [], []
    for c in cells:
        e = c["episodes"]
        for ok, s in zip(e["success"], e["success_step"]):
            if ok:
                steps.append(float(s))
                seeds.append(c["seed"])
    return _ci(np.asarray(steps), np.asarray(seeds))


def _paired_drop(clean_cells, pert_cells) -> dict | None:
    """SR(clean) - SR(perturbed) on the same query episodes: bootstrap of the per-episode differences."""
    by_key = {(c["task"], c["k"], c["seed"]): c for c in clean_cells}
    diffs, seeds = [], []
    for p in pert_cells:
        c = by_key.get((p["task"], p["k"], p["seed"]))
        if c is not None:
            diffs += [float(a) - float(b) for a, b in zip(c["episodes"]["success"], p["episodes"]["success"])]
            seeds += [p["seed"]] * len(p["episodes"]["success"])
    return _ci(np.asarray(diffs), np.asarray(seeds))


def summarise(result: dict) -> dict:
    """Every summary metric of the paper (section 4.2) that one run can give (Gain@K needs a CFM run:
    tpflow_jax/eval/compare.py)."""
    p = result["protocol"]
    cells = result["cells"]
    shots, kq = [int(k) for k in p["shots"]], int(p["quality_k"])
    diag = set(p.get("perturbations", {}))
    main = [c for c in cells if c["condition"] == "main" and c["task"] not in diag]
    sel = lambda cs, **kw: [c for c in cs if all(c[f] == v for f, v in kw.items())]  # noqa: E731
    out = {"sr_at_k": {str(k): _rate(sel(main, k=k), seed=k) for k in shots},
           "horizon_at_k": {str(k): _horizon(sel(main, k=k)) for k in shots}}
    rates = [out["sr_at_k"][str(k)] for k in shots]
    out["fs_auc"] = metrics.fs_auc([r["mean"] for r in rates]) if all(rates) else None
    out["per_task_sr"] = {str(k): {t: _rate(sel(main, k=k, task=t))["mean"] for t in dict.fromkeys(c["task"] for c in main)}
                          for k in shots}
    groups = list(dict.fromkeys(c["group"] for c in main))
    out["per_group_sr"] = {str(k): {g: _rate(sel(main, k=k, group=g)) for g in groups} for k in shots}
    out["per_group_horizon"] = {g: _horizon(sel(main, k=kq, group=g)) for g in groups}
    quality_cells = sel(main, k=kq)
    out["quality"] = {f: _ci(*_values(quality_cells, f)) for f in QUALITY}
    bumped = sel(cells, condition="bumped")
    out["contact_recovery"] = {"bumped_sr": _rate(bumped),
                               "unbumped_sr": _rate([c for c in quality_cells
                                                     if any(b["task"] == c["task"] for b in bumped)])}
    noise = {}
    for task, pert in p.get("perturbations", {}).items():
        clean, perturbed = sel(cells, task=task, condition="clean"), sel(cells, task=task, condition="main")
        noise[pert] = {str(k): {"clean_sr": _rate(sel(clean, k=k)), "perturbed_sr": _rate(sel(perturbed, k=k)),
                                "drop": _paired_drop(sel(clean, k=k), sel(perturbed, k=k))} for k in shots}
    out["noise_drop"] = noise
    if noise:
        pert_main = sel(cells, condition="main")
        pert_main = [c for c in pert_main if c["task"] in diag]
        out["noise_drop_mean"] = _paired_drop(sel(sel(cells, condition="clean"), k=kq), sel(pert_main, k=kq))
        out["diagnostic_sr_at_k"] = {str(k): _rate(sel(pert_main, k=k)) for k in shots}
    stab = result["probes"].get("stability", [])
    out["prototype_stability"] = _ci(np.array([s["cosine"] for s in stab]), np.array([s["seed"] for s in stab]))
    gates = result["probes"].get("gates", [])
    if gates:
        levels = sorted({g["noise"] for g in gates})
        out["gate_noise"] = {"pearson_r": metrics.pearson([g["noise"] for g in gates], [g["gate"] for g in gates]),
                             "mean_gate": {str(n): float(np.mean([g["gate"] for g in gates if g["noise"] == n]))
                                           for n in levels}}
    else:
        out["gate_noise"] = None
    rough = result["probes"].get("roughness", [])  # absent in results written before the probe existed
    seeds_r = np.array([r["seed"] for r in rough])
    out["prior_roughness"] = {f: _ci(np.array([r[f] for r in rough]), seeds_r) for f in ROUGHNESS} if rough else None
    out["faults"] = int(sum(sum(1 for f in c["episodes"]["fault"] if f) for c in cells))
    out["episodes"] = int(sum(len(c["episodes"]["success"]) for c in cells))
    return out
