"""Training plots: the per-epoch history as CSV and PNG, and the learning curve (matplotlib Agg)."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

def write_history_csv(history: list[dict[str, float]], path: Path) -> None:
    """One row per epoch; the columns in order of first appearance."""
    cols: list[str] = []
    for row in history:
        cols += [k for k in row if k not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(history)


def plot_history(history: list[dict[str, float]], path: str | os.PathLike) -> None:
    """Loss and validation curves as a PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in history]
    panels = [("critic_loss", "generator_loss"), ("wasserstein", "gradient_penalty"),
              ("val_l2", "val_best_of_n_l2", "aux_l1")]
    extra = [k for k in history[-1] if k.startswith("val_") and k not in panels[2]] if history else []
    if extra:
        panels.append(tuple(extra))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for ax, keys in zip(np.atleast_1d(axes), panels):
        for k in keys:
            ys = [r.get(k, math.nan) for r in history]
            if any(isinstance(y, (int, float)) and math.isfinite(y) for y in ys):
                ax.plot(ep, ys, marker=".", label=k)
        ax.set_xlabel("epoch")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curve(rows: list[dict], path: Path) -> None:
    """Validation metrics against training-set size (log x axis, plain tick labels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, NullLocator, ScalarFormatter

    xs = [int(r["train_samples"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    for key, a, ref in (("val_collision_free", ax[0], "val_collision_free_uniform"), ("val_l2", ax[1], "val_l2_zero_step")):
        a.plot(xs, [float(r[key]) for r in rows], "o-", label="trained")
        if all(ref in r for r in rows):
            a.plot(xs, [float(r[ref]) for r in rows], "--", color="grey",
                   label="uniform random states" if "uniform" in ref else "untrained (straight line)")
        a.set_xscale("log")
        a.set_xticks(xs)
        a.xaxis.set_major_formatter(ScalarFormatter())
        a.xaxis.set_minor_locator(NullLocator())
        a.xaxis.set_minor_formatter(NullFormatter())
        a.set_xlabel("training samples")
        a.set_ylabel(key)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    ax[0].set_title("held-out exemplars collision-free (higher is better)", fontsize=9)
    ax[1].set_title("distance to ground-truth exemplars (lower is better)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
