"""SR@K (and noise-drop) of several training seeds per method, from `tpflow-jax eval` results.

    tpflow-jax seeds RUN... [--vs METHOD] [--json OUT]

Each RUN is an eval output directory (results.json inside), a results.json, or a stored summary of one
(the results file without its per-episode "cells", as kept under results/); runs are grouped by method.
Per method and K: the SR of every training seed, their mean and a 95 % Student-t interval over the
training seeds (each seed one replicate; main-condition cells), and, when every run still has its cells, a 95 % cluster-bootstrap
interval whose clusters are the (training seed, evaluation seed) pairs, then episodes within them
(tpflow_jax.metrics.bootstrap_ci, as `eval` clusters by evaluation seed). The t-interval is the one that
covers training-run variation; with three seeds it is wide. With --vs METHOD, each other method's SR minus
METHOD's, paired by training seed, with the same t-interval over the seeds both have. Runs of diagnostic
tasks (every run of a method with a noise-drop) also get the noise-drop (the mean over the diagnostics at the
quality K) per seed, its t-interval and, with --vs, its paired difference.
"""
from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

from tpflow_jax.eval import results
from tpflow_jax.metrics import bootstrap_ci, t_interval


def load_run(path: Path) -> dict:
    """A run's results (summary recomputed from the cells), or a stored summary without cells: the results
    minus "cells", or the older CPU-scale summaries of results/cpu_quickstart (a "train_seed", no "config")."""
    file = path / results.RESULTS_FILE if path.is_dir() else path
    try:
        data = json.loads(file.read_text()) if file.is_file() else None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"run {path}: not valid JSON ({err})") from None
    if isinstance(data, dict) and "cells" not in data and "summary" in data:
        for key in ("method", "protocol"):
            if key not in data:
                raise ValueError(f"run {path}: summary file without field {key!r}")
        if "config" not in data and "train_seed" not in data:
            raise ValueError(f"run {path}: summary file without field 'config' or 'train_seed' (its training seed)")
        return data
    return results.load(path)


def _seed_of(run: dict) -> int:
    return int(run["config"]["train"]["seed"] if "config" in run else run["train_seed"])


def _interval(values: list[float]) -> dict | None:
    return t_interval(values) if len(values) >= 2 else None


def _per_seed(values: list[float]) -> dict:
    return {"per_seed": values, "mean": float(np.mean(values)), "std": float(np.std(values)),
            "t_interval": _interval(values)}


def _paired_diff(values: list[float], ref: list[float], common: list[tuple[int, int]]) -> dict:
    """values minus ref at the (index in values, index in ref) pairs of the training seeds both have."""
    diffs = [values[i] - ref[j] for i, j in common]
    return {"per_seed": diffs, "t_interval": _interval(diffs)}


def aggregate(run_dirs: list[Path], vs: str | None = None) -> dict:
    by_method = collections.defaultdict(list)
    for d in run_dirs:
        r = load_run(d)
        by_method[r["method"]].append(r)
    if vs is not None and vs not in by_method:
        raise ValueError(f"--vs: method {vs!r} is not among the runs' methods {sorted(by_method)}")
    out = {}
    for method, runs in by_method.items():
        seeds = [_seed_of(r) for r in runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"runs of {method}: training seeds {seeds} repeat; expected one run per seed")
        shots = runs[0]["protocol"]["shots"]
        out[method] = {"training_seeds": seeds, "sr_at_k": {}}
        for k in shots:
            rates = [r["summary"]["sr_at_k"][str(k)] for r in runs]
            if not all(rates):  # runs of diagnostic tasks alone have no main-condition SR
                continue
            entry = _per_seed([float(rate["mean"]) for rate in rates]) | {"bootstrap": None}
            if all("cells" in r for r in runs):
                cells = [[c for c in r["cells"] if c["condition"] == "main" and c["k"] == k] for r in runs]
                values = np.concatenate([c["episodes"]["success"] for cs in cells for c in cs]).astype(np.float64)
                groups = np.concatenate([np.full(len(c["episodes"]["success"]), 1000 * i + c["seed"])
                                         for i, cs in enumerate(cells) for c in cs])
                entry["bootstrap"] = bootstrap_ci(values, groups=groups)
            out[method]["sr_at_k"][str(k)] = entry
        drops = [r["summary"].get("noise_drop_mean") for r in runs]
        if all(drops):
            out[method]["noise_drop"] = _per_seed([float(d["mean"]) for d in drops])
    if vs is not None:
        ref = dict(zip(out[vs]["training_seeds"], range(len(out[vs]["training_seeds"]))))
        for method, a in out.items():
            if method == vs:
                continue
            common = [(i, ref[s]) for i, s in enumerate(a["training_seeds"]) if s in ref]
            a["vs"] = {"method": vs, "training_seeds": [a["training_seeds"][i] for i, _ in common], "diff_at_k": {}}
            for k, e in a["sr_at_k"].items():
                a["vs"]["diff_at_k"][k] = _paired_diff(e["per_seed"], out[vs]["sr_at_k"][k]["per_seed"], common)
            if "noise_drop" in a and "noise_drop" in out[vs]:
                a["vs"]["noise_drop_diff"] = _paired_diff(a["noise_drop"]["per_seed"],
                                                          out[vs]["noise_drop"]["per_seed"], common)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _ci(ci: dict | None) -> str:
    return "-" if ci is None else f"[{_pct(ci['ci_low'])}, {_pct(ci['ci_high'])}]"


def _seed_cell(e: dict) -> str:
    """'per seed; mean [t 95%]' of a {"per_seed", "t_interval"} entry, in points."""
    mean = _pct(np.mean(e["per_seed"])) if e["per_seed"] else "-"
    return f"{' / '.join(map(_pct, e['per_seed']))}; {mean} {_ci(e['t_interval'])}"


def markdown(agg: dict) -> str:
    ks = list(next(iter(agg.values()))["sr_at_k"])
    rows = []
    if ks:
        rows += ["| method | training seeds | " + " | ".join(f"SR@{k}: per seed, mean [t 95%] (bootstrap)" for k in ks)
                 + " |", "|---|---|" + "---|" * len(ks)]
        for method, a in agg.items():
            cols = [_seed_cell(e) + ("" if e["bootstrap"] is None else f" ({_ci(e['bootstrap'])})")
                    for e in a["sr_at_k"].values()]
            rows.append(f"| {method} | {', '.join(map(str, a['training_seeds']))} | " + " | ".join(cols) + " |")
    with_drop = [(m, a) for m, a in agg.items() if "noise_drop" in a]
    if with_drop:
        vs = next((a["vs"]["method"] for _, a in with_drop if "noise_drop_diff" in a.get("vs", {})), None)
        rows += ["", "Noise-drop (clean minus perturbed support SR, mean over the diagnostics at the quality K; points):",
                 "", "| method | training seeds | per seed, mean [t 95%] |"
                 + (f" minus {vs}'s, paired by seed: per seed, mean [t 95%] |" if vs else ""),
                 "|---|---|---|" + ("---|" if vs else "")]
        for method, a in with_drop:
            d = a.get("vs", {}).get("noise_drop_diff")
            diff = "" if not vs else f" {'-' if d is None else _seed_cell(d)} |"
            rows.append(f"| {method} | {', '.join(map(str, a['training_seeds']))} | {_seed_cell(a['noise_drop'])} |" + diff)
    paired = [(m, a["vs"]) for m, a in agg.items() if "vs" in a]
    if paired and ks:
        rows += ["", f"SR difference against {paired[0][1]['method']}, paired by training seed (points):", "",
                 "| method | training seeds | " + " | ".join(f"diff@{k}: per seed, mean [t 95%]" for k in ks) + " |",
                 "|---|---|" + "---|" * len(ks)]
        for method, v in paired:
            cols = [_seed_cell(d) for d in v["diff_at_k"].values()]
            rows.append(f"| {method} | {', '.join(map(str, v['training_seeds']))} | " + " | ".join(cols) + " |")
    return "\n".join(rows).strip("\n")
