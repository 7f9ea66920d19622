"""Logged propensities and feature names: uploaded from a DataFrame, read the same by the CLI,
and used by WIS in a ``behavior="logged"`` study, checked against WIS computed here."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

import opesel

EPS = 0.01  # the spec's softening of greedy candidates


def test_propensities_and_feature_names_upload_as_the_cli_reads_them(service, client, logged, tmp_path):
    ds = opesel.Dataset.from_dataframe(logged, gamma=0.99, n_actions=8, n_states=1442, propensity="mu", features="x_")
    assert ds.feature_names == [f"x_{k:02d}" for k in range(21)]
    up = client.upload_dataset(ds)
    back = client.download_dataset(up.id)
    assert back.feature_names == ds.feature_names
    np.testing.assert_array_equal(back.propensities, ds.propensities)
    # The CLI's mapped CSV import of the same export gives the same dataset.
    logged.to_csv(tmp_path / "export.csv", index=False)
    out = subprocess.run(
        [service.bin, "dataset", "upload", str(tmp_path / "export.csv"), "--n-actions", "8", "--gamma", "0.99",
         "--n-states", "1442", "--propensity-col", "mu", "--feature-cols", "x_*",
         "--coordinator", service.url, "--token", service.token],
        capture_output=True,
    )
    assert out.returncode == 0, out.stderr.decode()
    assert out.stdout.decode().split()[0] == up.id


def numpy_wis(ds: opesel.Dataset, greedy: int) -> float:
    """Trajectory-wise WIS of the ε-softened constant policy, from the logged propensities."""
    weights, returns = [], []
    for e in range(ds.n_episodes):
        lo, hi = ds.episode_starts[e], ds.episode_starts[e + 1]
        a, p, r = ds.actions[lo:hi], ds.propensities[lo:hi], ds.rewards[lo:hi]
        acted = a >= 0
        pi = np.where(a[acted] == greedy, 1 - EPS, EPS / 7)
        weights.append(np.prod(pi / p[acted]))
        returns.append(np.sum(r * 0.99 ** np.arange(hi - lo)))
    w, g = np.array(weights), np.array(returns)
    return float(np.sum(w * g) / np.sum(w))


def test_a_logged_behaviour_study_uses_the_propensities(client, sim_pair, logged):
    train, _ = sim_pair
    ds = opesel.Dataset.from_dataframe(logged, gamma=0.99, n_actions=8, step="step", end="end", propensity="mu",
                                       features="x_")
    data = client.upload_dataset(ds)
    constant = {a: [(np.zeros((8, 21), np.float32), np.eye(8, dtype=np.float32)[a])] for a in (1, 6)}
    candidates = client.upload_policies({f"always {a}": opesel.Policy.from_layers(l) for a, l in constant.items()})
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=data.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1, horizon=2, epsilon=EPS),
        approximator="neural", behavior="logged", name="python-logged",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, fqi_max_epochs=1, patience=1,
                                        batch_size=256, merge_rows=True),
    )
    sid = client.submit(spec)
    status = client.watch(sid, timeout=180, progress=False)
    assert status.state == "completed", status.error
    df = client.report(sid)
    assert df.attrs["report"].behavior == "logged"
    for i, a in enumerate((1, 6)):
        assert df.loc[i, "score_wis"] == pytest.approx(numpy_wis(ds, a), rel=1e-9)


def test_a_logged_study_without_propensities_names_behavior(client, sim_pair):
    train, val = sim_pair
    candidates = client.upload_policies({"zero": opesel.Policy.from_layers([(np.zeros((8, 21)), np.zeros(8))])})
    spec = opesel.StudySpec(training_dataset=train.id, validation_dataset=val.id, candidates=candidates,
                            selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1), behavior="logged")
    with pytest.raises(opesel.InvalidInput) as e:
        client.submit(spec)
    assert (e.value.status, e.value.field) == (422, "behavior")


def test_a_bad_propensity_is_refused_naming_the_step(client, logged):
    with pytest.raises(opesel.DataError, match=r"not in \(0, 1\]") as e:
        bad = logged.copy()
        bad.loc[3, "mu"] = 1.5
        opesel.Dataset.from_dataframe(bad, gamma=0.99, n_actions=8, step="step", end="end", propensity="mu",
                                      features="x_")
    assert e.value.field == "row 3, column 'mu'"
    raw = {"schema_version": 1, "feature_dim": 1, "n_actions": 2, "gamma": 0.9,
           "episodes": [{"id": 0, "end": "truncated",
                         "steps": [{"features": [0.0], "action": 0, "reward": 0.0, "propensity": 0.0}]}]}
    with pytest.raises(opesel.InvalidInput) as e:
        client.upload_dataset(raw)
    assert (e.value.status, e.value.field) == (422, "episodes[0].steps[0].propensity")
