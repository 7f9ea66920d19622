"""ONNX candidates from Python: the repository's fixtures (``tools/make_onnx_fixtures.py``)
uploaded with :meth:`opesel.Policy.from_onnx`, the same bytes as the CLI's upload, scored on a
real worker beside the same Q network in opesel's format (the same WIS and FQE scores), a
d3rlpy-style export uploaded as it is, and refusals with their field.

The PyTorch and d3rlpy forms need those packages, which are too heavy for CI (PyTorch alone is
hundreds of MB): their tests skip when the package is not installed and run where it is."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

import opesel
from conftest import REPO, opesel_bin

FIXTURES = REPO / "ope" / "tests" / "fixtures" / "onnx"


def test_from_onnx_gives_the_clis_artifact(service, client):
    policy = opesel.Policy.from_onnx(FIXTURES / "q.onnx", output="q")
    assert policy.approximator == "neural"
    assert policy.data.startswith(b'{"format":"opesel.onnx_policy.v1","output":"q"}\n')
    assert policy.data.endswith((FIXTURES / "q.onnx").read_bytes())
    assert opesel.Policy.from_onnx((FIXTURES / "q.onnx").read_bytes(), output="q") == policy
    out = subprocess.run(
        [str(opesel_bin()), "policy", "upload", str(FIXTURES / "q.onnx"), "--format", "onnx", "--output", "q"],
        env={"OPESEL_COORDINATOR": service.url, "OPESEL_TOKEN": service.token},
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == policy.sha256
    assert client.upload_policy(policy) == policy.sha256


def test_local_refusals_name_the_argument(tmp_path):
    with pytest.raises(opesel.DataError) as e:
        opesel.Policy.from_onnx(FIXTURES / "q.onnx", output="values")
    assert e.value.field == "output"
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(opesel.DataError) as e:
        opesel.Policy.from_onnx(tmp_path / "bad.onnx", output="q")
    assert "bad.onnx is not an ONNX model" in str(e.value)


def test_onnx_and_opesel_forms_of_one_policy_score_the_same(client, sim_pair):
    train, val = sim_pair
    candidates = client.upload_policies({
        "opesel": opesel.Policy((FIXTURES / "q.opesel").read_bytes(), "neural"),
        "onnx": opesel.Policy.from_onnx(FIXTURES / "q.onnx", output="q"),
        # d3rlpy's save_policy export, uploaded as it is: its integer output is the action.
        "d3rlpy": (FIXTURES / "action.onnx").read_bytes(),
        "softmax": opesel.Policy.from_onnx(FIXTURES / "logits.onnx", output="logits"),
    })
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=4, horizon=2, extra_estimators=["am"]),
        approximator="neural", name="python-onnx",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, fqi_max_epochs=1, patience=1,
                                        batch_size=256, merge_rows=True),
    )
    sid = client.submit(spec)
    status = client.watch(sid, timeout=240, progress=False)
    assert status.state == "completed", status.error
    df = client.report(sid)
    assert list(df["name"]) == ["opesel", "onnx", "d3rlpy", "softmax"]
    for est in ("wis", "fqe", "am"):
        assert df.loc[0, f"score_{est}"] == df.loc[1, f"score_{est}"], est
        assert np.isfinite(df[f"score_{est}"]).all(), est
    # The greedy forms are ε-softened in WIS only (FQE and AM evaluate them as they are); the
    # softmax model is used as given.
    assert list(df["softened"]) == ["wis", "wis", "wis", ""]
    soft = [c.softening for c in df.attrs["report"].candidates]
    assert soft[0] == opesel.Softening(deterministic=True, epsilon=0.01, estimators=["wis"])
    assert soft[3] == opesel.Softening(deterministic=False, epsilon=0.0, estimators=[])


def test_an_onnx_model_that_does_not_fit_is_a_422_naming_the_candidate(client, sim_pair):
    train, val = sim_pair
    wrong = opesel.Policy.from_onnx(FIXTURES / "logits.onnx", output="probs")
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id,
        candidates=client.upload_policies({"fine": opesel.Policy.from_onnx(FIXTURES / "q.onnx", output="q"),
                                           "wrong": wrong}),
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1),
        approximator="neural",
    )
    with pytest.raises(opesel.InvalidInput) as e:
        client.submit(spec)
    assert e.value.field == "candidates.policies[1].policy"
    assert "episodes[0].steps[0]" in e.value.message and "wrong" in e.value.message


def test_from_torch_exports_any_module_to_onnx(client, sim_pair):
    torch = pytest.importorskip("torch", reason="PyTorch is not installed (too heavy for CI)")
    nn = torch.nn
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Linear(21, 16), nn.ReLU(), nn.Linear(16, 8))
    # A Q network of Linear/ReLU layers: opesel's own format by default, ONNX on request.
    assert opesel.Policy.from_torch(seq).data.startswith(b"OPNN")
    as_onnx = opesel.Policy.from_torch(seq, format="onnx")
    assert as_onnx.data.startswith(b'{"format":"opesel.onnx_policy.v1","output":"q"}\n')

    class Softmax(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = seq

        def forward(self, x):
            return torch.softmax(self.body(x), dim=1)

    probs = opesel.Policy.from_torch(Softmax(), output="probs")
    assert b'"output":"probs"' in probs.data.split(b"\n", 1)[0]
    train, val = sim_pair
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id,
        candidates=client.upload_policies({"opesel": opesel.Policy.from_torch(seq), "onnx": as_onnx, "probs": probs}),
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=3, horizon=2),
        approximator="neural",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, patience=1, batch_size=256),
    )
    sid = client.submit(spec)
    assert client.watch(sid, timeout=240, progress=False).state == "completed"
    df = client.report(sid)
    # The exported graph computes the same greedy policy (float rounding aside: equal WIS).
    assert df.loc[0, "score_wis"] == pytest.approx(df.loc[1, "score_wis"], rel=1e-9)


def test_from_d3rlpy_uses_its_onnx_export(client, sim_pair):
    d3rlpy = pytest.importorskip("d3rlpy", reason="d3rlpy is not installed (too heavy for CI)")
    train, val = sim_pair
    data = client.download_dataset(train.id)
    acted = data.actions >= 0
    obs = data.features[acted].astype(np.float32)
    mdp = d3rlpy.dataset.MDPDataset(
        observations=obs, actions=data.actions[acted].astype(np.int64), rewards=data.rewards[acted].astype(np.float32),
        terminals=np.zeros(len(obs), np.float32), timeouts=np.r_[np.zeros(len(obs) - 1), 1.0].astype(np.float32),
    )
    algo = d3rlpy.algos.DQNConfig().create(device="cpu:0")
    algo.build_with_dataset(mdp)
    policy = opesel.Policy.from_d3rlpy(algo)
    assert b'"output":"action"' in policy.data.split(b"\n", 1)[0]
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id,
        candidates=client.upload_policies({"dqn": policy}),
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1, horizon=2),
        approximator="neural",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], auxiliary_max_epochs=1, patience=1, batch_size=256),
    )
    sid = client.submit(spec)
    assert client.watch(sid, timeout=240, progress=False).state == "completed"
