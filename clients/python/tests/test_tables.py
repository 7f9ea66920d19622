"""Action-table candidates (the SCOPE-RL/OBP convention: the policy's action probabilities on
every step of the validation dataset) uploaded from numpy and scored as stochastic policies."""

from __future__ import annotations

import numpy as np
import pytest

import opesel


@pytest.fixture(scope="module")
def logged_data(client, logged):
    ds = opesel.Dataset.from_dataframe(logged, gamma=0.99, n_actions=8, n_states=1442, propensity="mu", features="x_")
    return ds, client.upload_dataset(ds)


def wis(ds: opesel.Dataset, table: np.ndarray) -> float:
    """Trajectory-wise WIS of the table's policy from the logged propensities."""
    w, g = [], []
    for e in range(ds.n_episodes):
        lo, hi = ds.episode_starts[e], ds.episode_starts[e + 1]
        rows = np.arange(lo, hi)
        acted = ds.actions[lo:hi] >= 0
        a = ds.actions[lo:hi][acted]
        w.append(np.prod(table[rows[acted], a] / ds.propensities[lo:hi][acted]))
        g.append(np.sum(ds.rewards[lo:hi] * 0.99 ** np.arange(hi - lo)))
    w, g = np.array(w), np.array(g)
    return float(np.sum(w * g) / np.sum(w))


def test_stochastic_tables_are_scored_as_stochastic(client, sim_pair, logged_data):
    train, _ = sim_pair
    ds, data = logged_data
    rng = np.random.default_rng(11)
    uniform = np.full((ds.n_steps, 8), 1 / 8)
    random = rng.dirichlet(np.ones(8), size=ds.n_steps)
    candidates = client.upload_policies({
        "uniform": opesel.Policy.from_action_table(uniform, dataset=ds),
        "random": opesel.Policy.from_action_table(random, dataset=ds),
    })
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=data.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=2, horizon=2),
        approximator="neural", behavior="logged", name="python-action-tables",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, fqi_max_epochs=1, patience=1,
                                        batch_size=256, merge_rows=True),
    )
    sid = client.submit(spec)
    status = client.watch(sid, timeout=180, progress=False)
    assert status.state == "completed", status.error
    df = client.report(sid)
    rep = df.attrs["report"]
    # The behaviour policy itself (uniform, logged 1/8): every weight is 1, so WIS is the
    # mean discounted return, which is the report's on-policy value of the behaviour.
    assert df.loc[0, "score_wis"] == pytest.approx(rep.behavior_value, rel=1e-9)
    assert df.loc[0, "score_wis"] == pytest.approx(wis(ds, uniform), rel=1e-9)
    assert df.loc[1, "score_wis"] == pytest.approx(wis(ds, random), rel=1e-9)
    assert df["score_fqe"].notna().all()


def test_a_table_of_the_wrong_shape(client, sim_pair, logged_data):
    train, _ = sim_pair
    ds, data = logged_data
    with pytest.raises(opesel.DataError, match="one row per step"):
        opesel.Policy.from_action_table(np.full((ds.n_steps - 1, 8), 1 / 8), dataset=ds)
    with pytest.raises(opesel.DataError, match="sums to") as e:
        opesel.Policy.from_action_table([[0.5, 0.5], [0.5, 0.6]])
    assert e.value.field == "probs[1]"
    short = client.upload_policies({"short": opesel.Policy.from_action_table(np.full((ds.n_steps - 1, 8), 1 / 8))})
    spec = opesel.StudySpec(training_dataset=train.id, validation_dataset=data.id, candidates=short,
                            selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1))
    with pytest.raises(opesel.InvalidInput) as e:
        client.submit(spec)
    assert e.value.status == 422 and e.value.field.startswith("candidates.policies[0]")
    assert "rows" in e.value.message


def test_a_behaviour_table_replaces_the_logged_propensities(client, sim_pair, logged_data):
    """behavior="logged" with behavior_table: the ratios divide by the table's probability of
    each logged action, on data that carries no propensities at all."""
    train, _ = sim_pair
    ds, _ = logged_data
    bare = opesel.Dataset.from_dataframe(client.download_dataset(logged_data[1].id).to_dataframe().drop(
        columns=["propensity"]), gamma=0.99, n_actions=8, n_states=1442, features="x_")
    assert bare.propensities is None
    data = client.upload_dataset(bare)
    rng = np.random.default_rng(4)
    behaviour = rng.dirichlet(np.full(8, 5.0), size=bare.n_steps)
    target = rng.dirichlet(np.ones(8), size=bare.n_steps)
    candidates = client.upload_policies({"random": opesel.Policy.from_action_table(target, dataset=bare)})
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=data.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1, horizon=2),
        approximator="neural", behavior="logged",
        behavior_table=client.upload_policy(opesel.Policy.from_action_table(behaviour, dataset=bare)),
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, fqi_max_epochs=1, patience=1,
                                        batch_size=256, merge_rows=True),
    )
    status = client.watch(client.submit(spec), timeout=180, progress=False)
    assert status.state == "completed", status.error
    df = client.report(status.id)
    # The same WIS as with the table's probability of each logged action as its propensity.
    logged_mu = np.where(bare.actions >= 0, behaviour[np.arange(bare.n_steps), np.maximum(bare.actions, 0)], np.nan)
    as_logged = opesel.Dataset(**{**bare.__dict__, "propensities": logged_mu})
    assert df.loc[0, "score_wis"] == pytest.approx(wis(as_logged, target), rel=1e-9)
