"""Error paths: a refused token, a 422 naming the field, 404, bad local input (refused before
anything is sent), and a coordinator that is down."""

from __future__ import annotations

import secrets
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import opesel
from conftest import Service


def test_a_bad_token_is_unauthorized(service, schema):
    c = opesel.Client(service.url, "not-the-token", on_exchange=schema.check_exchange)
    with pytest.raises(opesel.Unauthorized) as e:
        c.studies()
    assert (e.value.status, e.value.code) == (401, "unauthorized")
    assert e.value.request_id
    assert "401 unauthorized" in str(e.value)
    # Health needs no token, and says so truthfully.
    assert c.health() is True


def test_422_names_the_field(client, sim_pair):
    train, val = sim_pair
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id,
        candidates=opesel.FqiGrid(iterations=3, snapshots=[0, 1, 2, 3]),
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=5),
        approximator="tabular",
    )
    with pytest.raises(opesel.InvalidInput) as e:
        client.submit(spec)
    assert (e.value.status, e.value.code, e.value.field) == (422, "invalid_input", "selection.alpha")
    assert "(field selection.alpha)" in str(e.value)

    spec.selection.alpha = 1
    spec.candidates = opesel.UploadedPolicies([opesel.UploadedPolicy(name="ghost", policy="ab" * 32)])
    with pytest.raises(opesel.InvalidInput) as e:
        client.submit(spec)
    assert e.value.field == "candidates.policies[0].policy"


def test_a_dataset_the_coordinator_refuses_names_the_step(client):
    """Local checks are not the only line: a raw canonical dict goes straight to the
    coordinator, whose validation names the step."""
    data = {
        "schema_version": 1, "feature_dim": 1, "n_actions": 2, "gamma": 0.9,
        "episodes": [{"id": 0, "end": "truncated", "steps": [{"features": [0.0], "action": 0, "reward": 0.0},
                                                              {"features": [1.0], "action": 7, "reward": 1.0}]}],
    }
    with pytest.raises(opesel.InvalidInput) as e:
        client.upload_dataset(data)
    assert (e.value.status, e.value.code, e.value.field) == (422, "invalid_dataset", "episodes[0].steps[1].action")


def test_not_found(client):
    missing = str(uuid.uuid4())
    with pytest.raises(opesel.NotFound) as e:
        client.study(missing)
    assert e.value.status == 404 and missing in e.value.message
    with pytest.raises(opesel.NotFound):
        client.dataset("0" * 64)
    with pytest.raises(opesel.InvalidInput) as e:
        client.study("not-a-uuid")
    assert (e.value.status, e.value.field) == (400, "id")


def test_local_input_is_refused_with_row_and_column(client):
    df = pd.DataFrame({"episode": [1, 1, 2], "action": [0, 1, 0], "reward": [0.0, 1.0, 0.5],
                       "f0": [0.1, np.nan, 0.3]}, index=["a", "b", "c"])
    with pytest.raises(opesel.DataError) as e:
        opesel.Dataset.from_dataframe(df, gamma=0.9)
    assert e.value.field == "row 'b', column 'f0'"
    df["f0"] = 0.0
    df.loc["a", "action"] = -1
    with pytest.raises(opesel.DataError, match="non-negative integer") as e:
        opesel.Dataset.from_dataframe(df, gamma=0.9)
    assert e.value.field == "row 'a', column 'action'"
    df.loc["a", "action"] = None
    with pytest.raises(opesel.DataError, match="only an episode's last row") as e:
        opesel.Dataset.from_dataframe(df, gamma=0.9)
    with pytest.raises(opesel.DataError, match="no column 'reward_x'"):
        opesel.Dataset.from_dataframe(df, gamma=0.9, reward="reward_x")
    twice = pd.DataFrame({"episode": [1, 1], "t": [4, 4], "action": [0, 1], "reward": [0.0] * 2, "f0": [0.0] * 2})
    with pytest.raises(opesel.DataError, match="step 4 appears twice") as e:
        opesel.Dataset.from_dataframe(twice, gamma=0.9, step="t")
    assert e.value.field == "row 1, column 't'"
    interleaved = pd.DataFrame({"episode": [1, 2, 1], "action": [0, 1, 0], "reward": [0.0] * 3, "f0": [0.0] * 3})
    with pytest.raises(opesel.DataError, match="not contiguous"):
        opesel.Dataset.from_dataframe(interleaved, gamma=0.9)
    with pytest.raises(opesel.DataError, match="stochastic") as e:
        opesel.Policy.from_probabilities([[1.0, 0.0], [0.5, 0.5]])
    assert e.value.field == "probs[1]"
    with pytest.raises(opesel.DataError, match="takes 3 inputs"):
        opesel.Policy.from_layers([(np.zeros((4, 2)), np.zeros(4)), (np.zeros((2, 3)), np.zeros(2))])


def test_a_coordinator_that_is_down(tmp_path: Path):
    svc = Service(tmp_path, secrets.token_hex(8), workers=0)
    c = opesel.Client(svc.url, svc.token)
    assert c.health()
    svc.stop()
    with pytest.raises(opesel.CoordinatorUnreachable) as e:
        c.studies()
    assert e.value.url == svc.url
    assert "refused" in str(e.value).lower(), str(e.value)
    assert c.health() is False
