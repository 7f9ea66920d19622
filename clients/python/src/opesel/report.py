"""A study's report as a pandas DataFrame, and the what-if curves behind its figures.

The curves are computed exactly as the CLI's (``src/report/curves.rs``), from the measured
report alone: the gate's stage-1 order, the stage-2 scores of the kept candidates, the true
values and the measured CPU-seconds.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

from .models import StudyReport, StudyStatus

ESTIMATORS = ("wis", "am", "fqe", "wdr_fqe")


def to_frame(report: StudyReport, status: Optional[StudyStatus] = None):
    """One row per candidate, indexed by candidate index: ``name``, ``kept``, ``true_value``,
    ``true_rank``, ``chosen``, a ``score_<estimator>`` and ``rank_<estimator>`` column per
    estimator that ran, the FQI hyperparameters (``layers``, ``units``, ``learning_rate``,
    ``iteration``) when candidates were trained, ``policy`` (the artifact hash) and
    ``softened`` (the estimators that scored its ε-softened policy, comma-separated; empty for
    a stochastic candidate).
    ``attrs["report"]`` holds the whole :class:`StudyReport` (gate, chosen policy, estimator
    metrics, compute) and ``attrs["study"]`` the :class:`StudyStatus` when given."""
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("report() needs pandas: pip install 'opesel[pandas]' (or use study_report())") from None
    ran = [e for e in ESTIMATORS if any(e in c.scores for c in report.candidates)]
    chosen = report.chosen.candidate if report.chosen else None
    rows = []
    for c in report.candidates:
        row = {"candidate": c.candidate, "name": c.name}
        for e in ran:
            row[f"score_{e}"] = c.scores.get(e, float("nan"))
        for e in ran:
            row[f"rank_{e}"] = c.ranks.get(e)
        row["kept"] = c.kept
        row["true_value"] = c.true_value
        row["true_rank"] = c.true_rank
        row["chosen"] = c.candidate == chosen
        if c.hyperparameters is not None:
            h = c.hyperparameters
            row.update(layers=h.layers, units=h.units, learning_rate=h.learning_rate, iteration=h.iteration)
        row["policy"] = c.policy
        row["softened"] = ",".join(c.softening.estimators) if c.softening else None
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        df = df.set_index("candidate")
        for e in ran:
            df[f"rank_{e}"] = df[f"rank_{e}"].astype("Int64")
        df["true_rank"] = df["true_rank"].astype("Int64")
        df["true_value"] = df["true_value"].astype(float)
    df.attrs["report"] = report
    if status is not None:
        df.attrs["study"] = status
    return df


def stage2_estimator(report: StudyReport, status: Optional[StudyStatus] = None) -> str:
    """The estimator whose score chose the policy: the study's ``stage2`` when the status is
    known, else ``wdr_fqe`` when a kept candidate has that score, else ``fqe``."""
    if status is not None:
        return status.spec.selection.stage2
    if any(c.kept and "wdr_fqe" in c.scores for c in report.candidates):
        return "wdr_fqe"
    return "fqe"


def stage1_order(report: StudyReport) -> Optional[List[int]]:
    """The candidates in stage-1 order (best first), as the gate recorded it."""
    if report.gate is None:
        return None
    return list(report.gate.kept) + list(report.gate.pruned)


def regret_by_alpha(report: StudyReport, stage2: str) -> List[Tuple[int, float]]:
    """Regret of two-stage selection for α' = 1, 2, …: keep the α' best by stage 1, pick the
    best stage-2 score among them (ties → lower index); as far as stage-2 scores exist along
    the stage-1 order. Empty without a gate or without every true value."""
    order = stage1_order(report)
    truth = [c.true_value for c in report.candidates]
    if order is None or not truth or any(t is None for t in truth):
        return []
    best = max(truth)
    curve = []
    pick = None
    for i, c in enumerate(order):
        if c >= len(report.candidates):
            break
        score = report.candidates[c].scores.get(stage2)
        if score is None:
            break
        if pick is None or score > pick[0] or (score == pick[0] and c < pick[1]):
            pick = (score, c)
        curve.append((i + 1, best - truth[pick[1]]))
    return curve


def stage1_cpu_seconds(report: StudyReport) -> float:
    """Measured CPU-seconds of stage 1 with the auxiliary model it needs."""
    kinds = ("fit_am_models", "am") if report.gate is not None and report.gate.stage1 == "am" else ("fit_behavior", "wis")
    return sum(report.compute.cpu_seconds_by_kind.get(k, 0.0) for k in kinds)


def cost_by_alpha(report: StudyReport) -> List[Tuple[int, float]]:
    """CPU-seconds of selection with α' = 1..K: measured stage 1 plus α' times the measured
    mean stage-2 cost per candidate. Empty until a stage-2 job has completed."""
    mean = report.compute.stage2_mean_cpu_seconds_per_candidate
    if mean is None:
        return []
    s1 = stage1_cpu_seconds(report)
    return [(a, s1 + a * mean) for a in range(1, len(report.candidates) + 1)]
