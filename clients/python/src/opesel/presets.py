"""The CLI's built-in studies (``opesel study submit --preset``), so ``Client.submit(preset=…)``
submits exactly what the CLI would. A test submits each preset both ways on one coordinator and
compares the stored specs, so this table cannot drift from ``src/presets.rs``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .models import FqiGrid, NetworkSettings, SelectionPlan, SimulateRequest, StudySpec, UniformBehavior

if TYPE_CHECKING:  # pragma: no cover
    from .client import Client

#: Candidates of every built-in study, and how many are kept for stage 2.
CANDIDATES = 96
ALPHA = 24

#: preset name -> (scale, approximator)
PRESETS = {
    "sepsis-paper": ("paper", "neural"),
    "sepsis-demo": ("demo", "neural"),
    "sepsis-demo-tabular": ("demo", "tabular"),
}


def _episodes(scale: str) -> int:
    return 5_000 if scale == "demo" else 10_000


#: Hidden widths of the FQI grid: the demo's are narrower than the paper's.
DEMO_UNITS = [50, 100, 200, 400]
PAPER_UNITS = [100, 200, 500, 1000]


def _networks(scale: str) -> NetworkSettings:
    if scale == "demo":
        return NetworkSettings(
            fqi_max_epochs=20, auxiliary_max_epochs=5, patience=3, merge_rows=True, warm_start=True
        )
    return NetworkSettings()


def _extra_estimators(scale: str):
    # The demo runs FQE on every candidate too, so its report shows the paper's comparison.
    return ["fqe"] if scale == "demo" else []


def datasets(scale: str, run: int):
    """The training (seed 1) and validation (seed 2) simulator requests of replication ``run``."""

    def request(seed: int) -> SimulateRequest:
        return SimulateRequest(
            behavior=UniformBehavior(), episodes=_episodes(scale), seed=seed, skip=10_000 * run, convention="tang-wiens-2021"
        )

    return request(1), request(2)


def spec_on(preset: str, training: str, validation: str, run: int = 0) -> StudySpec:
    """The preset's spec on the given dataset ids."""
    scale, approximator = _lookup(preset)
    if approximator == "tabular":
        grid = FqiGrid(iterations=CANDIDATES - 1, snapshots=list(range(CANDIDATES)))
        horizon, networks = 50, NetworkSettings()
    else:
        grid = FqiGrid(
            layers=[1, 2],
            units=DEMO_UNITS if scale == "demo" else PAPER_UNITS,
            learning_rates=[1e-3, 1e-4],
            iterations=32,
            snapshots=[1, 2, 4, 8, 16, 32],
        )
        horizon, networks = 20, _networks(scale)
    kind = "-tabular" if approximator == "tabular" else ""
    return StudySpec(
        name=f"sepsis-{scale}{kind}",
        training_dataset=training,
        validation_dataset=validation,
        candidates=grid,
        selection=SelectionPlan(
            stage1="wis",
            stage2="fqe",
            alpha=ALPHA,
            epsilon=0.01,
            horizon=horizon,
            extra_estimators=_extra_estimators(scale),
        ),
        ground_truth=True,
        convention="tang-wiens-2021",
        approximator=approximator,
        networks=networks,
        seed=run,
    )


def spec(client: "Client", preset: str, run: int = 0) -> StudySpec:
    """Simulates the preset's datasets on the coordinator and returns its spec."""
    scale, _ = _lookup(preset)
    train_req, val_req = datasets(scale, run)
    train = client.simulate(train_req)
    val = client.simulate(val_req)
    return spec_on(preset, train.id, val.id, run)


def _lookup(preset: str):
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown preset {preset!r}: one of {', '.join(PRESETS)}") from None
