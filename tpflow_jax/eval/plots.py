"""PNG figures of evaluation runs (matplotlib, the optional extra `plots`: pip install 'tpflow-jax[plots]').

few-shot curves (SR@K with 95% intervals), target-group bars, the quality/robustness panel
(smoothness, replanning error, noise-drop, latency against clean SR), M / ODE-step sensitivity,
and the rollout frame grid (tasks x phases of real evaluation episodes, frames.npz of a run).
Every file is written atomically.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from tpflow_jax.eval import tables
from tpflow_jax.io import atomic_write_bytes

INSTALL_HINT = "PNG plots need matplotlib: pip install 'tpflow-jax[plots]' (or pip install matplotlib)"


def available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _err(r):
    return (100 * r["mean"], 100 * (r["mean"] - r["ci_low"]), 100 * (r["ci_high"] - r["mean"])) if r else (np.nan, 0, 0)


def fewshot_curves(rows: list[dict], path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for r in rows:
        ks = sorted(int(k) for k in r["summary"]["sr_at_k"])
        m, lo, hi = zip(*[_err(r["summary"]["sr_at_k"][str(k)]) for k in ks])
        ax.errorbar(ks, m, yerr=[lo, hi], marker="o", capsize=3, label=tables.label(r))
    ax.set_xlabel("support demonstrations K")
    ax.set_ylabel("success rate (%)")
    ax.set_xticks(sorted({int(k) for r in rows for k in r["summary"]["sr_at_k"]}))
    ax.set_title("Few-shot success on held-out tasks")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def group_bars(rows: list[dict], path: Path) -> Path:
    plt = _pyplot()
    kq = str(rows[0]["protocol"]["quality_k"])
    groups = list(dict.fromkeys(g for r in rows for g in r["summary"]["per_group_sr"][kq]))
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(groups) + 2), 3.5))
    width = 0.8 / len(rows)
    for i, r in enumerate(rows):
        m, lo, hi = zip(*[_err(r["summary"]["per_group_sr"][kq].get(g)) for g in groups])
        ax.bar(np.arange(len(groups)) + i * width, m, width, yerr=[lo, hi], capsize=2, label=tables.label(r))
    ax.set_xticks(np.arange(len(groups)) + width * (len(rows) - 1) / 2)
    ax.set_xticklabels([g.replace("_", " ") for g in groups], rotation=20, ha="right")
    ax.set_ylabel(f"SR@{kq} (%)")
    ax.set_title("Target-group generalization")
    ax.legend(fontsize=8)
    return _save(fig, path)


def quality_panel(rows: list[dict], path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.3))
    names = [tables.label(r) for r in rows]
    x = np.arange(len(rows))
    for ax, field, title in ((axes[0], "smoothness", "smoothness (lower is better)"),
                             (axes[1], "replan_error", "replanning error (lower is better)")):
        vals = [r["summary"]["quality"][field] for r in rows]
        ax.bar(x, [v["mean"] if v else np.nan for v in vals],
               yerr=[[v["mean"] - v["ci_low"] if v else 0 for v in vals], [v["ci_high"] - v["mean"] if v else 0 for v in vals]],
               capsize=3)
        ax.set_title(title, fontsize=9)
    drops = [r["summary"].get("noise_drop_mean") for r in rows]
    m, lo, hi = zip(*[_err(d) for d in drops])
    axes[2].bar(x, m, yerr=[lo, hi], capsize=3)
    axes[2].set_title("noise-drop, SR points (lower is better)", fontsize=9)
    for ax in axes[:3]:
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=25, ha="right", fontsize=8)
    for r, name in zip(rows, names):
        kq = str(r["protocol"]["quality_k"])
        clean = r["summary"]["sr_at_k"][kq]
        if clean:  # a diagnostics-only run has no clean-task SR
            axes[3].scatter(r["latency"]["chunk_ms_b1"], 100 * clean["mean"], label=name)
    axes[3].set_xlabel("chunk latency (ms, batch 1)")
    axes[3].set_ylabel("clean SR (%)")
    axes[3].set_title("success against online cost", fontsize=9)
    if axes[3].collections:
        axes[3].legend(fontsize=7)
    return _save(fig, path)


def sensitivity(m_sweep, ode_sweep, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.3))
    for ax, points, name in ((axes[0], m_sweep, "prototype tokens M"), (axes[1], ode_sweep, "ODE steps")):
        if not points:
            ax.set_title(f"{name}: no runs")
            continue
        kq = str(points[0][1]["protocol"]["quality_k"])
        v = [p[0] for p in points]
        m, lo, hi = zip(*[_err(p[1]["summary"]["sr_at_k"][kq]) for p in points])
        ax.errorbar(v, m, yerr=[lo, hi], marker="o", capsize=3, color="C0")
        ax.set_xlabel(name)
        ax.set_ylabel(f"SR@{kq} (%)", color="C0")
        twin = ax.twinx()
        twin.plot(v, [p[1]["latency"]["chunk_ms_b1"] for p in points], "s--", color="C1")
        twin.set_ylabel("latency (ms)", color="C1")
        ax.set_xticks(v)
    return _save(fig, path)


def frame_grid(frames_npz, path: Path) -> Path:
    plt = _pyplot()
    d = np.load(frames_npz)
    frames, tasks, cols, steps = d["frames"], d["tasks"], d["columns"], d["steps"]
    n, c = frames.shape[:2]
    fig, axes = plt.subplots(n, c, figsize=(2 * c, 2 * n), squeeze=False)
    for i in range(n):
        for j in range(c):
            ax = axes[i, j]
            ax.imshow(frames[i, j])
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(str(cols[j]), fontsize=9)
            ax.set_xlabel(f"t={int(steps[i, j])}", fontsize=7)
            if j == 0:
                ok = " (success)" if bool(d["success"][i]) else " (failure)"
                ax.set_ylabel(str(tasks[i]).replace("_", " ") + ok, fontsize=7)
    return _save(fig, path)


def write_all(results: list[dict], run_dirs: list[Path], out: Path) -> list[Path]:
    """Every figure for these runs into out; returns the written paths. Runs of diagnostic tasks
    only have no clean-task SR: their few-shot curves and group bars are not drawn."""
    r = tables.roles(results)
    rows = [r["baselines"][k] for k in tables.BASELINES if k in r["baselines"]] + ([r["reference"]] if r["reference"] else [])
    rows = rows or results
    written = []
    if any(rate for row in rows for rate in row["summary"]["sr_at_k"].values()):
        written += [fewshot_curves(rows, out / "fewshot_curves.png"), group_bars(rows, out / "group_bars.png")]
    written += [quality_panel(rows + list(r["ablations"].values()), out / "quality_robustness.png"),
                sensitivity(r["m_sweep"], r["ode_sweep"], out / "sensitivity.png")]
    ref = r["reference"] or results[0]
    frames = run_dirs[results.index(ref)] / "frames.npz"
    if frames.is_file():
        written.append(frame_grid(frames, out / "frame_grid.png"))
    return written
