"""The bang-bang experiment's result rows as tables: per (agent, rule) mean and std over seeds,
Markdown tables, the per-seed lines and the comparisons against the agent without the conformal
bound (computed from the rows, so a rerun keeps the text true). A row is a dict with task, agent,
rule, seed and one float per metric."""
from __future__ import annotations

import numpy as np

from cac_jax.bangbang.variants import VARIANTS


def label(key):
    """The row / legend label of an (agent, rule) key; references have rule "-"."""
    agent, rule = key
    return agent if rule == "-" else f"{agent} / {rule}"


def summarize_rows(rows, keys):
    """[(agent, rule, {metric: (mean, std over seeds, n_seeds)})] in first-seen order."""
    groups = list(dict.fromkeys((r["agent"], r["rule"]) for r in rows))
    out = []
    for g in groups:
        sel = [r for r in rows if (r["agent"], r["rule"]) == g]
        stats = {}
        for k in keys:
            vals = np.array([r.get(k, np.nan) for r in sel], float)
            stats[k] = (np.nanmean(vals) if np.any(np.isfinite(vals)) else np.nan,
                        np.nanstd(vals) if np.any(np.isfinite(vals)) else np.nan, len(sel))
        out.append((g[0], g[1], stats))
    return out


def markdown_table(rows, keys, fmt="{:.3g}"):
    lines = ["| agent | rule | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for agent, rule, stats in summarize_rows(rows, keys):
        cells = []
        for k in keys:
            mean, std, n = stats[k]
            cells.append(fmt.format(mean) + (f" ± {fmt.format(std)}" if n > 1 else ""))
        lines.append(f"| {agent} | {rule} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean(rows, agent, rule, key):
    vals = [r[key] for r in rows if r["agent"] == agent and r["rule"] == rule]
    return float(np.mean(vals)) if vals else float("nan")


def findings(rows, task):
    """Automatic comparisons (so a rerun keeps the text true): switches and return of each rule
    against the agent without the conformal bound (dqn-bangbang / greedy)."""
    base_sw, base_ret = _mean(rows, "dqn-bangbang", "greedy", "switches"), _mean(rows, "dqn-bangbang", "greedy", "return")
    out = []
    for agent, rule in VARIANTS[1:]:
        sw, ret = _mean(rows, agent, rule, "switches"), _mean(rows, agent, rule, "return")
        extra = ""
        if task == "double_integrator":
            extra = (f", success {_mean(rows, agent, rule, 'success'):.2f} vs "
                     f"{_mean(rows, 'dqn-bangbang', 'greedy', 'success'):.2f}")
        out.append(f"- {agent} / {rule}: {sw:.3g} switches per episode vs {base_sw:.3g} "
                   f"({100 * (sw - base_sw) / max(base_sw, 1e-9):+.0f}%), return {ret:.3g} vs {base_ret:.3g}{extra}.")
    return out


def per_seed(rows, task):
    key = "success" if task == "double_integrator" else "return"
    out = []
    for agent, rule in VARIANTS:
        sel = sorted((r for r in rows if r["agent"] == agent and r["rule"] == rule), key=lambda r: r["seed"])
        if sel:
            out.append(f"- {agent} / {rule}: {key} [" + ", ".join(f"{r[key]:.3g}" for r in sel)
                       + "], switches [" + ", ".join(f"{r['switches']:.3g}" for r in sel) + "]")
    return out
