"""Success and precision plots (PNG, matplotlib Agg) from the mean curves of metrics.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.eval.metrics import THRESHOLDS

_STYLES = ("-", "--", ":")  # the default colour cycle has 10 colours: more curves change style


def _fig():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_plot(mean: dict[str, dict], path: Path, title: str = "Success plot") -> None:
    plt = _fig()
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for k, (name, m) in enumerate(sorted(mean.items(), key=lambda kv: -kv[1].get("success_auc", 0))):
        ax.plot(THRESHOLDS, m["success_curve"], ls=_STYLES[(k // 10) % 3], label=f"{name} [{m['success_auc']:.3f}]")
    ax.set_xlabel("IoU threshold")
    ax.set_ylabel("success rate")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def precision_plot(mean: dict[str, dict], path: Path, title: str = "Precision plot") -> None:
    plt = _fig()
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for k, (name, m) in enumerate(sorted(mean.items(), key=lambda kv: -kv[1].get("precision_20px", 0))):
        c = m["precision_curve"]
        ax.plot(np.arange(len(c)), c, ls=_STYLES[(k // 10) % 3], label=f"{name} [{m['precision_20px']:.3f}]")
    ax.axvline(20, color="k", lw=0.5, ls=":")
    ax.set_xlabel("centre error threshold (px)")
    ax.set_ylabel("precision")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
