"""Markdown tables of evaluation results: the report of one run and the paper's layouts over runs.

Paper layouts (section 4): few-shot performance (SR@K, FS-AUC, Gain@1 over CFM, horizon), target
groups (best baseline against TP-Flow per group), action quality at the quality K (smoothness,
replanning error, action norm, contact recovery, jerk events), robustness and efficiency (clean SR,
noise-drop, prototype stability, chunk latency, online context length, gate/noise correlation),
the component ablation, and the M / ODE-step sensitivity. Rates are percentages with their 95%
bootstrap interval in brackets.
"""
from __future__ import annotations

import numpy as np

PAPER_GROUPS = ("spatial_transfer", "object_transfer", "goal_transfer", "long_horizon", "representative",
                "press_stapler")


def pct(r: dict | None, ci: bool = True) -> str:
    if r is None:
        return "-"
    if not ci:
        return f"{100 * r['mean']:.1f}"
    return f"{100 * r['mean']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"


def num(r: dict | None, digits: int = 3, style: str = "f") -> str:
    """mean [ci_low, ci_high]; style "e" for values that can be far below 10^-digits."""
    if r is None:
        return "-"
    return f"{r['mean']:.{digits}{style}} [{r['ci_low']:.{digits}{style}}, {r['ci_high']:.{digits}{style}}]"


def signed(x, scale: float = 100.0, digits: int = 1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{scale * x:+.{digits}f}"


def table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def context_length(config: dict, k: int) -> int:
    """Online conditioning length of the velocity network at K shots."""
    m = config["model"]
    return {"none": 0, "pooled_support": 1, "prototypes": m["num_prototypes"] if m["modulation"] != "concat" else 1,
            "support_tokens": k * m["tokens_per_demo"]}[m["context"]]


def _per_run(values: list) -> str:
    """One value when the runs agree, else each run's value in order."""
    return str(values[0]) if len({str(v) for v in values}) == 1 else " / ".join(map(str, values)) + " (by run)"


def describe(results: list[dict]) -> str:
    """The evaluation protocol of the runs; a field on which they differ lists each run's value."""
    def f(key, of=lambda v: v) -> str:
        return _per_run([of(r["protocol"][key]) for r in results])

    image = f("image_size")
    return (f"Suite `{f('suite')}` ({f('tasks', len)} tasks), K in {f('shots')}, {f('queries')} query episodes x "
            f"{f('seeds', len)} seeds per task and K ({_per_run([r['summary']['episodes'] for r in results])} "
            f"episodes per run), backend `{f('backend')}`, action mode `{f('action_mode')}`, observation "
            f"`{f('state_obs')}` state" + (f" + {image}px RGB" if image not in ("0", "None") else "")
            + f", chunk H={f('chunk_horizon')} executing {f('exec_steps')} actions per replan, {f('ode_steps')} ODE "
            f"steps. Quality, recovery and probe metrics at K={f('quality_k')}. 95% bootstrap intervals over "
            "episodes and seeds.")


ROUGHNESS_HEADER = ["chunk smoothness", "with eps = 0 (x_0 = mu)", "prior mean mu", "mean prior sigma"]


def _roughness_cells(rough: dict) -> list[str]:
    return [num(rough["chunk"], 4), num(rough["chunk_eps0"], 4), num(rough["prior_mean"], 1, "e"),
            num(rough["sigma"], 3)]


def run_report(result: dict) -> str:
    """The Markdown report of one evaluation run."""
    s, p = result["summary"], result["protocol"]
    shots, kq = [str(k) for k in p["shots"]], str(p["quality_k"])
    lines = [f"# Few-shot evaluation: {result['method']}", "", result.get("description", ""), "", describe([result]), ""]
    lines += ["## Few-shot success", "",
              table(["SR@" + k for k in shots] + ["FS-AUC", f"horizon@{kq}"],
                    [[pct(s["sr_at_k"][k]) for k in shots]
                     + [f"{100 * s['fs_auc']:.1f}" if s["fs_auc"] is not None else "-",
                        num(s["horizon_at_k"][kq], 1)]]), ""]
    groups = list(s["per_group_sr"][kq])
    lines += ["## Per group", "", table(["group"] + ["SR@" + k for k in shots] + [f"horizon@{kq}"],
                                         [[g] + [pct(s["per_group_sr"][k][g]) for k in shots]
                                          + [num(s["per_group_horizon"][g], 1)] for g in groups]), ""]
    q = s["quality"]
    cr = s["contact_recovery"]
    lines += [f"## Action quality (K={kq})", "",
              table(["smoothness", "replan error", "action norm", "jerk events / episode", "contact recovery SR",
                     "same episodes unbumped"],
                    [[num(q["smoothness"], 4), num(q["replan_error"], 4), num(q["action_norm"], 3),
                      num(q["jerk_events"], 2), pct(cr["bumped_sr"]), pct(cr["unbumped_sr"])]]), ""]
    if s["noise_drop"]:
        rows = [[pert, pct(v[kq]["clean_sr"]), pct(v[kq]["perturbed_sr"]), pct(v[kq]["drop"])]
                for pert, v in s["noise_drop"].items()]
        lines += [f"## Support perturbations (K={kq})", "", table(["perturbation", "clean SR", "perturbed SR",
                                                                    "noise-drop"], rows), ""]
        if not p["image_size"] and "occlusion" in s["noise_drop"]:
            lines += ["Occlusion changes only images: without an RGB observation it leaves the support unchanged.", ""]
    if s.get("prior_roughness"):
        lines += [f"## Where chunk roughness comes from (K={kq}, probe observations)", "",
                  table(ROUGHNESS_HEADER, [_roughness_cells(s["prior_roughness"])]), ""]
    gate = s["gate_noise"]
    lat = result["latency"]
    lines += ["## Probes and efficiency", "",
              table(["prototype stability", "gate/noise r", "mean gate by noise std", "chunk ms (B=1)",
                     "context length", "faults"],
                    [[num(s["prototype_stability"]), "-" if gate is None else f"{gate['pearson_r']:.3f}",
                      "-" if gate is None else ", ".join(f"{k}: {v:.3f}" for k, v in gate["mean_gate"].items()),
                      f"{lat['chunk_ms_b1']:.2f} ({lat['device']})", context_length(result["config"], int(kq)),
                      f"{s['faults']} / {s['episodes']}"]]), ""]
    tasks = list(s["per_task_sr"][shots[0]])
    lines += ["## Per task", "", table(["task", "group"] + ["SR@" + k for k in shots],
                                        [[t, p["groups"].get(t, "")] + [f"{100 * s['per_task_sr'][k][t]:.1f}"
                                                                         for k in shots] for t in tasks]), ""]
    lines += ["Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in result.get("timings", {}).items()), ""]
    return "\n".join(lines)


# ---- the paper's layouts over several runs ------------------------------------------------------
BASELINES = ("CFM", "Pooled-Demo CFM", "In-Context Flow")
ABLATIONS = ("w/o structured prototype (M=1)", "w/o reverse attention", "w/o adaptive prior", "w/o gated AdaLN",
             "w/o contrastive loss", "Direct prototype concatenation", "Fixed narrow prior (diagnostic)")


def method_kind(config: dict) -> str:
    """Which of the paper's methods or ablations a config is (by its switches, not its name)."""
    m, loss = config["model"], config["loss"]
    if m["context"] != "prototypes":
        return {"none": "CFM", "pooled_support": "Pooled-Demo CFM", "support_tokens": "In-Context Flow"}[m["context"]]
    narrow = m["prior"] == "standard" and m.get("prior_scale", 1.0) != 1.0  # results written before the field: 1.0
    for cond, kind in ((m["modulation"] == "concat", ABLATIONS[5]), (m["modulation"] == "additive", ABLATIONS[3]),
                       (narrow, ABLATIONS[6]), (m["prior"] == "standard", ABLATIONS[2]), (not m["reverse_attention"], ABLATIONS[1]),
                       (loss["proto"] == 0, ABLATIONS[4]), (m["num_prototypes"] == 1, ABLATIONS[0])):
        if cond:
            return kind
    return "TP-Flow"


def roles(results: list[dict]) -> dict:
    """{"reference": the TP-Flow run (M = 6 if present, the config's own ODE steps), "baselines":
    {kind: run}, "ablations": {kind: run}, "m_sweep": [(M, run)], "ode_sweep": [(steps, run)]}."""
    kinds = [method_kind(r["config"]) for r in results]
    own_ode = [r["protocol"]["ode_steps"] == r["config"]["flow"]["ode_steps"] for r in results]
    tp = [r for r, k, o in zip(results, kinds, own_ode) if k == "TP-Flow" and o]
    ref = next((r for r in tp if r["config"]["model"]["num_prototypes"] == 6), tp[0] if tp else None)
    out = {"reference": ref, "baselines": {}, "ablations": {}, "m_sweep": [], "ode_sweep": []}
    for r, k, o in zip(results, kinds, own_ode):
        if k in BASELINES and o:
            out["baselines"].setdefault(k, r)
        elif k in ABLATIONS and o:
            out["ablations"].setdefault(k, r)
    if ref is not None:
        same = lambda r: {f: v for f, v in r["config"]["model"].items() if f != "num_prototypes"} == {  # noqa: E731
            f: v for f, v in ref["config"]["model"].items() if f != "num_prototypes"}
        out["m_sweep"] = sorted(((r["config"]["model"]["num_prototypes"], r) for r, k, o in zip(results, kinds, own_ode)
                                 if o and k in ("TP-Flow", ABLATIONS[0]) and same(r)), key=lambda x: x[0])
        out["ode_sweep"] = sorted(((r["protocol"]["ode_steps"], r) for r in results
                                   if r["config"] == ref["config"] and r["checkpoint"] == ref["checkpoint"]),
                                  key=lambda x: x[0])
    return out


def label(result: dict) -> str:
    """The method's name plus what tells runs of one method apart: M for TP-Flow (the M sweep), the
    ODE steps when the evaluation overrode the config's."""
    kind = method_kind(result["config"])
    extra = [f"M={result['config']['model']['num_prototypes']}"] if kind == "TP-Flow" else []
    if result["protocol"]["ode_steps"] != result["config"]["flow"]["ode_steps"]:
        extra.append(f"ODE={result['protocol']['ode_steps']}")
    return kind + (f" ({', '.join(extra)})" if extra else "")


def paired_gain(a: dict, b: dict, k: int, group: str | None = None) -> dict | None:
    """SR(a) - SR(b) at K on the main cells, paired episode by episode when both runs used the same
    protocol (same tasks, queries and seeds, hence the same query episodes); bootstrap CI."""
    from tpflow_jax.eval.results import _ci

    pa, pb = a["protocol"], b["protocol"]
    if (pa["tasks"], pa["queries"], pa["seeds"]) != (pb["tasks"], pb["queries"], pb["seeds"]):
        return None
    key = lambda c: (c["task"], c["condition"], c["k"], c["seed"])  # noqa: E731
    other = {key(c): c for c in b["cells"]}
    diffs, seeds = [], []
    for c in a["cells"]:
        if c["condition"] != "main" or c["k"] != k or c["task"] in pa.get("perturbations", {}):
            continue
        if group is not None and c["group"] != group:
            continue
        d = other.get(key(c))
        if d is not None:
            diffs += [float(x) - float(y) for x, y in zip(c["episodes"]["success"], d["episodes"]["success"])]
            seeds += [c["seed"]] * len(c["episodes"]["success"])
    return _ci(np.asarray(diffs), np.asarray(seeds))


def _main_rows(results: list[dict]) -> list[dict]:
    r = roles(results)
    rows = [r["baselines"][k] for k in BASELINES if k in r["baselines"]]
    return rows + ([r["reference"]] if r["reference"] is not None else [])


def fewshot_table(results: list[dict]) -> str:
    """Few-shot task performance: SR@K, FS-AUC, Gain@1 over CFM (paired), completion horizon."""
    shots = sorted({int(k) for r in results for k in r["summary"]["sr_at_k"]})
    cfm = roles(results)["baselines"].get("CFM")
    rows = _main_rows(results) or results
    kq = str(rows[0]["protocol"]["quality_k"])
    body = []
    for r in rows:
        s = r["summary"]
        gain = paired_gain(r, cfm, shots[0]) if cfm is not None and r is not cfm else None
        body.append([label(r)] + [pct(s["sr_at_k"].get(str(k))) for k in shots]
                    + ["-" if s["fs_auc"] is None else f"{100 * s['fs_auc']:.1f}", pct(gain), num(s["horizon_at_k"].get(kq), 1)])
    return table(["method"] + [f"SR@{k}" for k in shots] + ["FS-AUC", f"Gain@{shots[0]} vs CFM", f"horizon@{kq}"], body)


def group_table(results: list[dict]) -> str:
    """Target groups at the quality K: the best baseline against TP-Flow, gain and TP-Flow's horizon."""
    r = roles(results)
    ref = r["reference"]
    if ref is None:
        return "(no TP-Flow run)"
    kq = str(ref["protocol"]["quality_k"])
    groups = list(ref["summary"]["per_group_sr"][kq])
    groups = [g for g in PAPER_GROUPS if g in groups] + [g for g in groups if g not in PAPER_GROUPS]
    body = []
    for g in groups:
        base = [(b["summary"]["per_group_sr"][kq].get(g), k) for k, b in r["baselines"].items()]
        base = [(x, k) for x, k in base if x is not None]
        best, best_kind = max(base, key=lambda x: x[0]["mean"]) if base else (None, "-")
        mine = ref["summary"]["per_group_sr"][kq][g]
        gain = paired_gain(ref, r["baselines"][best_kind], int(kq), group=g) if best is not None else None
        body.append([g, best_kind, pct(best), pct(mine), pct(gain), num(ref["summary"]["per_group_horizon"].get(g), 1)])
    if ref["summary"].get("diagnostic_sr_at_k"):
        base = [(b["summary"].get("diagnostic_sr_at_k", {}).get(kq), k) for k, b in r["baselines"].items()]
        base = [(x, k) for x, k in base if x is not None]
        best, best_kind = max(base, key=lambda x: x[0]["mean"]) if base else (None, "-")
        body.append(["robust diagnostic", best_kind, pct(best), pct(ref["summary"]["diagnostic_sr_at_k"][kq]), "-", "-"])
    return table(["target group", "best baseline", "best-base SR", "TP-Flow SR", "gain (paired)", "TP-Flow horizon"],
                 body)


def quality_table(results: list[dict]) -> str:
    rows = _main_rows(results) or results
    kq = str(rows[0]["protocol"]["quality_k"])
    body = []
    for r in rows:
        s = r["summary"]
        q, cr = s["quality"], s["contact_recovery"]
        body.append([label(r), pct(s["sr_at_k"].get(kq)), num(q["smoothness"], 4), num(q["replan_error"], 4),
                     num(q["action_norm"], 3), pct(cr["bumped_sr"]), num(q["jerk_events"], 2)])
    return table(["method", f"SR@{kq}", "smoothness", "replan error", "action norm", "contact recovery",
                  "jerk events"], body)


def roughness_table(results: list[dict]) -> str | None:
    """Every run with the roughness probe: chunk smoothness with and without the prior's noise, the prior
    mean's, the mean sigma. None when no run has it (results written before the probe)."""
    rows = [r for r in results if r["summary"].get("prior_roughness")]
    if not rows:
        return None
    return table(["method"] + ROUGHNESS_HEADER, [[label(r)] + _roughness_cells(r["summary"]["prior_roughness"])
                                                 for r in rows])


def robustness_table(results: list[dict], rows: list[dict] | None = None) -> str:
    rows = rows if rows is not None else results
    body = []
    for r in rows:
        s = r["summary"]
        kq = str(r["protocol"]["quality_k"])
        gate = s["gate_noise"]
        body.append([label(r), pct(s["sr_at_k"].get(kq)), pct(s.get("noise_drop_mean")), num(s["prototype_stability"]),
                     f"{r['latency']['chunk_ms_b1']:.2f}", context_length(r["config"], int(kq)),
                     "-" if gate is None else f"{gate['pearson_r']:.3f}"])
    return table(["method", "clean SR", "noise-drop", "proto. stab.", "latency ms", "context len.", "gate/noise r"],
                 body)


def ablation_table(results: list[dict]) -> str:
    r = roles(results)
    rows = ([r["reference"]] if r["reference"] else []) + [r["ablations"][k] for k in ABLATIONS if k in r["ablations"]]
    rows += [r["baselines"]["In-Context Flow"]] if "In-Context Flow" in r["baselines"] else []
    if not rows:
        return "(no TP-Flow or ablation runs)"
    shots = [int(k) for k in rows[0]["summary"]["sr_at_k"]]
    kq = str(rows[0]["protocol"]["quality_k"])
    body = []
    for x in rows:
        s = x["summary"]
        body.append([label(x), pct(s["sr_at_k"].get(str(shots[0]))), pct(s["sr_at_k"].get(kq)),
                     "-" if s["fs_auc"] is None else f"{100 * s['fs_auc']:.1f}", pct(s.get("noise_drop_mean")),
                     num(s["prototype_stability"]), f"{x['latency']['chunk_ms_b1']:.2f}"])
    return table(["variant", f"SR@{shots[0]}", f"SR@{kq}", "FS-AUC", "noise-drop", "proto. stab.", "latency ms"], body)


def sensitivity_table(points: list[tuple[int, dict]], name: str) -> str:
    if not points:
        return f"(no {name} sweep runs)"
    kq = str(points[0][1]["protocol"]["quality_k"])
    return table([name, f"SR@{kq}", "latency ms"], [[v, pct(r["summary"]["sr_at_k"].get(kq)),
                                                     f"{r['latency']['chunk_ms_b1']:.2f}"] for v, r in points])


def _trained_steps(result: dict) -> int | None:
    return (result.get("checkpoint") or {}).get("step")


def _step(result: dict) -> str:
    step = _trained_steps(result)
    return "" if step is None else f", step {step}"


def _budget_warning(results: list[dict], names: list[str]) -> list[str]:
    """A warning paragraph when the checkpoints were trained for different numbers of steps."""
    steps = {n: _trained_steps(x) for n, x in zip(names, results) if _trained_steps(x) is not None}
    if len(set(steps.values())) < 2:
        return []
    listed = ", ".join(f"{s} (`{n}`)" for n, s in sorted(steps.items(), key=lambda kv: kv[1]))
    return [f"**The training budgets differ**: steps {listed}. This is not a same-budget comparison.", ""]


def _same_label_warning(results: list[dict], names: list[str]) -> list[str]:
    """A warning paragraph when runs share a label (e.g. training seeds of one method): most tables show one of them."""
    by_label: dict[str, list[str]] = {}
    for n, x in zip(names, results):
        seed = (x["config"].get("train") or {}).get("seed")
        by_label.setdefault(label(x), []).append(f"`{n}`" + ("" if seed is None else f" (training seed {seed})"))
    shared = [f"{lab}: {', '.join(runs)}" for lab, runs in by_label.items() if len(runs) > 1]
    if not shared:
        return []
    return [f"**Runs share a label** ({'; '.join(shared)}). The few-shot, quality, robustness and ablation tables show "
            "the first of them only; for several training seeds of one method use `tpflow-jax seeds`.", ""]


def compare_report(results: list[dict], names: list[str], title: str = "# Comparison of evaluation runs") -> str:
    """The paper's layouts over the runs; the ablation and sensitivity sections only where such runs exist."""
    r = roles(results)
    lines = [title, "", "Runs: " + ", ".join(f"`{n}` ({label(x)}{_step(x)})" for n, x in zip(names, results)), "",
             *_budget_warning(results, names), *_same_label_warning(results, names), describe(results), "",
             "## Few-shot task performance", "", fewshot_table(results), "",
             "## Target groups", "", group_table(results), "", "## Action quality", "", quality_table(results), "",
             "## Robustness and efficiency", "",
             robustness_table(results, _main_rows(results) + list(r["ablations"].values())), ""]
    rough = roughness_table(results)
    if rough:
        kq = results[0]["protocol"]["quality_k"]
        lines += [f"## Where chunk roughness comes from (probe, K={kq})", "", rough, ""]
    if r["ablations"]:
        lines += ["## Ablation", "", ablation_table(results), ""]
    if len(r["m_sweep"]) > 1:
        lines += ["## Sensitivity: prototype count M", "", sensitivity_table(r["m_sweep"], "M"), ""]
    if len(r["ode_sweep"]) > 1:
        lines += ["## Sensitivity: ODE steps", "", sensitivity_table(r["ode_sweep"], "ODE steps"), ""]
    return "\n".join(lines)
