"""A small tabular study end to end from Python, against the real coordinator and worker:
submit, watch (a tqdm bar per stage), report as a DataFrame, the figures; and the presets
against the CLI's."""

from __future__ import annotations

import io
import json
import subprocess

import numpy as np
import pytest

import opesel
from opesel.report import regret_by_alpha


def tabular_spec(train, val, k=6, alpha=2, **kw):
    return opesel.StudySpec(
        name="python-e2e",
        training_dataset=train.id,
        validation_dataset=val.id,
        candidates=opesel.FqiGrid(iterations=k - 1, snapshots=list(range(k))),
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=alpha),
        ground_truth=True,
        approximator="tabular",
        seed=7,
        **kw,
    )


@pytest.fixture(scope="module")
def finished_study(service, schema, sim_pair):
    c = opesel.Client(service.url, service.token, on_exchange=schema.check_exchange)
    train, val = sim_pair
    sid = c.submit(tabular_spec(train, val))
    out = io.StringIO()
    status = c.watch(sid, timeout=120, interval=0.2, file=out)
    return c, sid, status, out.getvalue()


def test_a_tabular_study_runs_end_to_end(finished_study):
    c, sid, status, progress = finished_study
    assert status.state == "completed", status.error
    assert status.candidates == 6
    # watch drew one bar per stage and finished every one of them.
    for stage in status.stages:
        assert stage.finished == stage.total > 0
    for name in ("train candidates", "auxiliary models", "stage 1", "stage 2", "ground truth"):
        assert name in progress, progress
    assert f"study {sid} completed" in progress

    df = c.report(sid)
    rep = df.attrs["report"]
    assert isinstance(rep, opesel.StudyReport) and rep.study_id == sid
    assert df.attrs["study"].id == sid
    assert list(df.index) == list(range(6))
    assert {"name", "score_wis", "score_fqe", "rank_wis", "kept", "true_value", "true_rank", "chosen",
            "iteration"} <= set(df.columns)
    # Stage 1 scored everyone; the gate kept α = 2, and only they got FQE.
    assert df["score_wis"].notna().all()
    assert int(df["kept"].sum()) == 2
    assert df.loc[df["kept"], "score_fqe"].notna().all()
    assert df.loc[~df["kept"].astype(bool), "score_fqe"].isna().all()
    assert sorted(rep.gate.kept) == sorted(df.index[df["kept"].astype(bool)].tolist())
    # The chosen policy is the kept candidate with the best FQE score.
    kept = df[df["kept"].astype(bool)]
    assert rep.chosen.candidate == int(kept["score_fqe"].idxmax())
    assert df["chosen"].sum() == 1 and bool(df.loc[rep.chosen.candidate, "chosen"])
    # Regret is best true value minus the chosen one's, and the α curve ends there.
    truth = df["true_value"].to_numpy()
    assert np.isfinite(truth).all()
    assert rep.chosen_regret == pytest.approx(truth.max() - truth[rep.chosen.candidate], abs=1e-12)
    curve = regret_by_alpha(rep, "fqe")
    assert [a for a, _ in curve] == [1, 2]
    assert curve[-1][1] == pytest.approx(rep.chosen_regret, abs=1e-12)
    assert rep.compute.stage2_candidates == 2 and rep.compute.stage2_jobs_avoided == 4


def test_figures_are_drawn_and_saved(finished_study, tmp_path):
    c, sid, _, _ = finished_study
    df = c.report(sid)
    figs = opesel.plot(df, save_dir=tmp_path)
    assert set(figs) == {"scores_vs_truth", "regret_vs_alpha", "cost_vs_alpha"}
    scores = figs["scores_vs_truth"]
    panels = [ax for ax in scores.axes if ax.axison]
    assert [ax.get_title().split(" ")[0] for ax in panels] == ["wis", "fqe"]
    # Every candidate is a point of the WIS panel, the 2 kept ones of the FQE panel.
    n_points = [sum(len(col.get_offsets()) for col in ax.collections[:1]) for ax in panels]
    assert n_points == [6, 2]
    for name in figs:
        svg = (tmp_path / f"{name}.svg").read_text()
        assert svg.startswith("<?xml") and "<svg" in svg


def test_the_cli_reads_the_same_report(service, finished_study):
    c, sid, _, _ = finished_study
    out = subprocess.run(
        [service.bin, "study", "report", sid, "--json", "--coordinator", service.url, "--token", service.token],
        capture_output=True, check=True,
    )
    cli = json.loads(out.stdout)
    rep = c.study_report(sid)
    assert cli["chosen"]["candidate"] == rep.chosen.candidate
    assert [x["scores"] for x in cli["candidates"]] == [x.scores for x in rep.candidates]


def test_list_and_cancel(idle_client):
    client = idle_client
    train, val = client.simulate_dataset(50, seed=1), client.simulate_dataset(50, seed=2)
    sid = client.submit(tabular_spec(train, val, k=40, alpha=20))
    assert client.study(sid).state == "running"
    assert sid in [s.id for s in client.studies(limit=10)]
    status = client.cancel(sid)
    assert status.state == "cancelled"
    assert client.watch(sid, timeout=10, progress=False).state == "cancelled"


def test_a_preset_submits_what_the_cli_submits(idle_service, idle_client):
    """submit(preset=…) and `opesel study submit --preset` give the same stored spec."""
    service, client = idle_service, idle_client
    for preset in ("sepsis-demo-tabular", "sepsis-demo"):
        ours = client.study(client.submit(preset=preset))
        client.cancel(ours.id)
        out = subprocess.run(
            [service.bin, "study", "submit", "--preset", preset, "--coordinator", service.url, "--token", service.token],
            capture_output=True, check=True,
        )
        theirs = client.study(out.stdout.decode().strip())
        client.cancel(theirs.id)
        assert ours.spec == theirs.spec
        assert ours.candidates == theirs.candidates == 96
    with pytest.raises(ValueError, match="unknown preset"):
        client.submit(preset="sepsis-huge")
    with pytest.raises(ValueError, match="exactly one"):
        client.submit()
