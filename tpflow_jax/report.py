"""Markdown tables of few-shot results (SR@K with 95% bootstrap intervals, FS-AUC, Gain@K)."""
from __future__ import annotations


def _cell(r: dict) -> str:
    return f"{r['mean']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def sr_table(results: dict[str, dict], baseline: str | None = None) -> str:
    """results: method name -> evaluation JSON. baseline: the no-support method for Gain@K."""
    shots = sorted({k for r in results.values() for k in r["sr_at_k"]}, key=int)
    head = "| method | " + " | ".join(f"SR@{k}" for k in shots) + " | FS-AUC |"
    if baseline in results:
        head += " " + " | ".join(f"Gain@{k}" for k in shots) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in results.items():
        row = f"| {name} | " + " | ".join(_cell(r["sr_at_k"][k]) if k in r["sr_at_k"] else "-" for k in shots)
        row += f" | {r['fs_auc']:.3f} |"
        if baseline in results:
            base = results[baseline]["sr_at_k"]
            row += " " + " | ".join(f"{r['sr_at_k'][k]['mean'] - base[k]['mean']:+.3f}" for k in shots) + " |"
        lines.append(row)
    return "\n".join(lines)


def describe_protocol(result: dict) -> str:
    n_tasks = len(result["tasks"])
    return (f"{result['suite']}: {n_tasks} held-out tasks x {result['queries']} query episodes x "
            f"{len(result['seeds'])} seeds ({n_tasks * result['queries'] * len(result['seeds'])} episodes per K); "
            "95% percentile-bootstrap intervals over episodes.")
