"""Figures for docs and benchmarks (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_lip_distance(
    curves: dict[str, np.ndarray], fps: int, out: Path, phones=None, phone_times=None, title: str = "Inner-lip distance"
) -> Path:
    """Lip-distance curves (mm) over time, with phone marks and bilabials shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 3.6))
    for label, mm_curve in curves.items():
        t = np.arange(len(mm_curve)) / fps
        ax.plot(t, mm_curve, label=label, lw=1.6)
    if phones is not None:
        top = max(float(np.max(c)) for c in curves.values())
        for p, (a, b) in zip(phones, phone_times, strict=True):
            if p == "sil":
                continue
            if p in ("M", "B", "P"):
                ax.axvspan(a, b, color="tab:red", alpha=0.15, lw=0)
            ax.text(
                0.5 * (a + b),
                top * 1.04,
                p,
                ha="center",
                va="bottom",
                fontsize=7,
                color="tab:red" if p in ("M", "B", "P") else "0.3",
            )
        ax.set_ylim(top=top * 1.15)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("inner-lip distance (mm)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
