"""The CLI's three report figures with matplotlib (the plot extra):

- ``scores_vs_truth``: each estimator's score against the true value, one panel per
  estimator, the chosen policy ringed, Spearman ρ in the title;
- ``regret_vs_alpha``: the regret two-stage selection would have had for each α;
- ``cost_vs_alpha``: the CPU-seconds of selection for each α, against stage 2 on all K.

A figure is drawn only when the report has its data (true values for the first two, a
completed stage-2 job for the third), as in the CLI.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Dict, Optional, Union

from .models import StudyReport
from .report import cost_by_alpha, regret_by_alpha, stage1_cpu_seconds, stage2_estimator

COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def _unpack(report):
    status = None
    if hasattr(report, "attrs") and "report" in getattr(report, "attrs", {}):
        status = report.attrs.get("study")
        report = report.attrs["report"]
    if not isinstance(report, StudyReport):
        raise TypeError("plot() takes the DataFrame of Client.report() or a StudyReport")
    return report, status


def plot(
    report,
    *,
    stage2: Optional[str] = None,
    save_dir: Union[str, Path, None] = None,
    fmt: str = "svg",
) -> Dict[str, "object"]:
    """Draws every figure the report has data for; returns ``{name: matplotlib Figure}``.
    ``report`` is the DataFrame of ``Client.report`` or a :class:`StudyReport`; ``stage2``
    defaults to the study's. With ``save_dir`` each figure is also written there as
    ``<name>.<fmt>`` (the CLI's file names with ``fmt="svg"``)."""
    if importlib.util.find_spec("matplotlib") is None:
        raise ImportError("plot() needs matplotlib: pip install 'opesel[plot]'")
    rep, status = _unpack(report)
    stage2 = stage2 or stage2_estimator(rep, status)
    figs = {}
    for name, draw in (
        ("scores_vs_truth", lambda: scores_vs_truth(rep)),
        ("regret_vs_alpha", lambda: regret_vs_alpha(rep, stage2)),
        ("cost_vs_alpha", lambda: cost_vs_alpha(rep)),
    ):
        fig = draw()
        if fig is not None:
            figs[name] = fig
    if save_dir is not None:
        d = Path(save_dir)
        d.mkdir(parents=True, exist_ok=True)
        for name, fig in figs.items():
            fig.savefig(d / f"{name}.{fmt}", bbox_inches="tight")
    return figs


def scores_vs_truth(report: StudyReport):
    import matplotlib.pyplot as plt

    estimators = sorted({e for c in report.candidates if c.true_value is not None for e in c.scores})
    order = {"wis": 0, "am": 1, "fqe": 2, "wdr_fqe": 3}
    estimators.sort(key=lambda e: order.get(e, 9))
    if not estimators:
        return None
    cols = min(len(estimators), 3)
    rows = math.ceil(len(estimators) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    chosen = report.chosen.candidate if report.chosen else None
    rho = {m.estimator: m.spearman for m in report.estimators}
    for i, est in enumerate(estimators):
        ax = axes[i // cols][i % cols]
        pts = [
            (c.candidate, c.true_value, c.scores[est])
            for c in report.candidates
            if c.true_value is not None and est in c.scores and math.isfinite(c.true_value) and math.isfinite(c.scores[est])
        ]
        ax.scatter([p[1] for p in pts], [p[2] for p in pts], s=14, color=COLORS[i % len(COLORS)], label="candidates")
        for c, t, s in pts:
            if c == chosen:
                ax.scatter([t], [s], s=120, facecolors="none", edgecolors="black", linewidths=1.5, label=f"chosen: candidate {c}")
        r = rho.get(est)
        title = f"{est} (Spearman ρ = {r:.2f}, n = {len(pts)})" if r is not None else f"{est} (n = {len(pts)})"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("true value")
        ax.set_ylabel(f"{est} score")
    for j in range(len(estimators), rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle("OPE score against true value")
    fig.tight_layout()
    return fig


def regret_vs_alpha(report: StudyReport, stage2: str):
    import matplotlib.pyplot as plt

    curve = regret_by_alpha(report, stage2)
    if not curve:
        return None
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot([a for a, _ in curve], [r for _, r in curve], marker="o", ms=3, color=COLORS[0])
    stage1 = report.gate.stage1 if report.gate else "stage 1"
    if report.gate is not None:
        ax.axvline(report.gate.alpha, color="#7f7f7f", ls="--", lw=1, label=f"α = {report.gate.alpha}")
        ax.legend()
    ax.set_ylim(bottom=min(0.0, min(r for _, r in curve)))
    ax.set_title(f"Regret of {stage1} → {stage2} by α")
    ax.set_xlabel("α (candidates kept for stage 2)")
    ax.set_ylabel("regret (true value)")
    fig.tight_layout()
    return fig


def cost_vs_alpha(report: StudyReport):
    import matplotlib.pyplot as plt

    curve = cost_by_alpha(report)
    if not curve:
        return None
    s1 = stage1_cpu_seconds(report)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot([a for a, _ in curve], [c for _, c in curve], marker="o", ms=3, color=COLORS[0],
            label="estimated from the measured mean stage-2 cost")
    all_k = report.compute.stage2_all_k_estimated_cpu_seconds
    if all_k is not None:
        ax.axhline(all_k + s1, color="#7f7f7f", ls="--", lw=1, label=f"stage 2 on all K: {all_k + s1:.3g} CPU-s")
    if report.gate is not None:
        measured = s1 + report.compute.stage2_cpu_seconds
        ax.scatter([report.gate.alpha], [measured], s=120, facecolors="none", edgecolors="black",
                   label=f"measured at α = {report.gate.alpha}: {measured:.3g} CPU-s")
        ax.axvline(report.gate.alpha, color="#7f7f7f", ls=":", lw=1)
    ax.set_ylim(bottom=0.0)
    ax.set_title("Selection compute by α")
    ax.set_xlabel("α (candidates kept for stage 2)")
    ax.set_ylabel("CPU-seconds (stage 1 + stage 2)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
