"""Figures of the bang-bang experiment: double-integrator u(t) traces and phase portraits, action
traces of Gymnasium episodes, switches and return per (agent, rule). Matplotlib is imported on use
(the Agg backend: files only)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cac_jax.bangbang.tables import label


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _fmt_x(x):
    return "(" + ", ".join(f"{float(v):.2f}" for v in np.asarray(x)) + ")"


def plot_di_traces(path: Path, traces, starts, env_cfg):
    """Two figures: u(t) per policy (rows) and start state (columns); phase portraits per start."""
    plt = _plt()
    keys = list(traces)
    fig, axes = plt.subplots(len(keys), len(starts), figsize=(4.2 * len(starts), 0.9 * len(keys) + 1),
                             sharex="col", squeeze=False)
    for j in range(len(starts)):
        for i, key in enumerate(keys):
            r, ax = traces[key], axes[i, j]
            n = int(r.length[j])
            ax.step(np.arange(n) * env_cfg.dt, np.asarray(r.actions[j, :n, 0]), where="post", lw=0.8)
            ax.set_ylim(-1.4, 1.4); ax.set_yticks([-1, 1])
            if j == 0:
                ax.set_ylabel(label(key), rotation=0, ha="right", fontsize=7)
        axes[0, j].set_title(f"u(t), x0 = {_fmt_x(starts[j])}", fontsize=9)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)

    fig, axes = plt.subplots(1, len(starts), figsize=(4.5 * len(starts), 4.2), squeeze=False)
    grid = np.linspace(-1.5, 1.5, 200)
    for j in range(len(starts)):
        ax = axes[0, j]
        for key in keys:
            r = traces[key]
            n = int(r.length[j])
            xs = np.concatenate([np.asarray(r.states[j, :n]), np.asarray(r.final_x[j])[None]])
            ax.plot(xs[:, 0], xs[:, 1], lw=1, label=label(key))
        ax.plot(-0.5 * grid * np.abs(grid), grid, "k--", lw=0.8, label="switching curve")
        ax.set_xlim(-1.2, 1.2); ax.set_ylim(-1.5, 1.5)
        ax.set_title(f"x0 = {_fmt_x(starts[j])}", fontsize=9)
        ax.set_xlabel("position"); ax.set_ylabel("velocity")
    axes[0, -1].legend(fontsize=6, loc="upper right")
    fig.tight_layout(); fig.savefig(str(path).replace("_traces", "_phase"), dpi=110); plt.close(fig)


def plot_action_traces(path: Path, examples, title, window=120):
    plt = _plt()
    fig, axes = plt.subplots(len(examples), 1, figsize=(11, 1.1 * len(examples) + 1), sharex=True)
    for ax, (key, (actions, valid)) in zip(np.atleast_1d(axes), examples.items()):
        n = min(int(valid.sum()), window)
        ax.step(np.arange(n), actions[:n], where="post", lw=0.8)
        ax.set_ylim(-1.4, 1.4); ax.set_yticks([-1, 1])
        ax.set_ylabel(label(key), rotation=0, ha="right", fontsize=7)
    np.atleast_1d(axes)[0].set_title(f"{title}: first {window} actions of episode 0, seed 0")
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)


def plot_switch_counts(path: Path, rows, title):
    plt = _plt()
    keys = list(dict.fromkeys((r["agent"], r["rule"]) for r in rows))
    means = [np.mean([r["switches"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    stds = [np.std([r["switches"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    rets = [np.mean([r["return"] for r in rows if (r["agent"], r["rule"]) == k]) for k in keys]
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.4 * len(keys) + 1.5))
    y = np.arange(len(keys))
    axes[0].barh(y, means, xerr=stds); axes[0].set_yticks(y, [label(k) for k in keys], fontsize=7)
    axes[0].set_xlabel("switches per episode (mean over episodes; bar = seeds' std)")
    axes[1].barh(y, rets); axes[1].set_yticks(y, []); axes[1].set_xlabel("return")
    fig.suptitle(title); fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)
