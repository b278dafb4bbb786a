"""`tpflow-jax compare RUN_DIR...`: the paper's tables and figures over evaluation runs.

Each RUN_DIR holds the results.json of `tpflow-jax eval --out RUN_DIR`. Runs are told apart by
their configs' switches (tables.method_kind), not by their names: CFM, Pooled-Demo CFM, In-Context
Flow, TP-Flow, the ablations, the M sweep (TP-Flow runs that differ only in M) and the ODE-step
sweep (evaluations of the TP-Flow checkpoint with --ode-steps). Writes OUT/compare.md,
OUT/compare.json and, with matplotlib installed, the PNG figures (tpflow_jax/eval/plots.py).
"""
from __future__ import annotations

import json
from pathlib import Path

from tpflow_jax.eval import plots, results, tables
from tpflow_jax.io import atomic_write_text


def compare(run_dirs, out, title: str = "# Comparison of evaluation runs") -> dict:
    """Load the runs, write the report, the JSON and the plots; returns {"report", "json", "plots",
    "plots_skipped"}."""
    run_dirs = [Path(d) for d in run_dirs]
    if not run_dirs:
        raise ValueError("compare: expected at least one RUN_DIR (an `tpflow-jax eval --out` directory)")
    runs = [results.load(d) for d in run_dirs]
    names = [run_name(d) for d in run_dirs]
    suites = {r["protocol"]["suite"] for r in runs}
    if len({r["protocol"]["action_mode"] for r in runs}) > 1:
        raise ValueError("compare: the runs use different action modes "
                         f"{sorted({r['protocol']['action_mode'] for r in runs})}; compare runs of one protocol")
    out = Path(out)
    report = tables.compare_report(runs, names, title)
    if len(suites) > 1:
        report = f"**Warning: the runs evaluated different suites {sorted(suites)}; rows are not comparable.**\n\n" + report
    role = tables.roles(runs)
    name_of = {id(r): n for r, n in zip(runs, names)}
    summary = {
        "runs": [{"dir": str(d), "method": r["method"], "label": tables.label(r), "kind": tables.method_kind(r["config"]),
                  "protocol": r["protocol"], "summary": r["summary"], "latency": r["latency"]}
                 for d, r in zip(run_dirs, runs)],
        "reference": name_of.get(id(role["reference"])),
        "baselines": {k: name_of[id(v)] for k, v in role["baselines"].items()},
        "ablations": {k: name_of[id(v)] for k, v in role["ablations"].items()},
        "m_sweep": [[m, name_of[id(v)]] for m, v in role["m_sweep"]],
        "ode_sweep": [[s, name_of[id(v)]] for s, v in role["ode_sweep"]],
        "gain_vs_cfm": _gains(runs, names, role),
    }
    atomic_write_text(out / "compare.md", report)
    atomic_write_text(out / "compare.json", json.dumps(summary, indent=1, allow_nan=False) + "\n")
    written, skipped = [], None
    if plots.available():
        written = [str(p) for p in plots.write_all(runs, run_dirs, out)]
    else:
        skipped = plots.INSTALL_HINT
    return {"report": str(out / "compare.md"), "json": str(out / "compare.json"), "plots": written,
            "plots_skipped": skipped, "markdown": report}


def run_name(run_dir: Path) -> str:
    """A run's name: its directory, or the one above for `<run>/eval` (the quickstart's layout)."""
    run_dir = Path(run_dir).absolute()
    return run_dir.parent.name if run_dir.name == "eval" else run_dir.name


def _gains(runs, names, role) -> dict:
    cfm = role["baselines"].get("CFM")
    if cfm is None:
        return {}
    shots = [int(k) for k in cfm["summary"]["sr_at_k"]]
    return {n: {str(k): tables.paired_gain(r, cfm, k) for k in shots} for r, n in zip(runs, names) if r is not cfm}
