"""Every upload form against the real coordinator: datasets from a DataFrame with a column
mapping, from d3rlpy/Minari arrays, from files; tabular and neural policies, checked by the
exact values the coordinator's ground truth gives them."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import opesel

SEPSIS_STATES = 1442
SEPSIS_ACTIONS = 8


@pytest.fixture(scope="module")
def sim_frame(client, sim_pair):
    """The simulated validation dataset as opesel's DataFrame columns."""
    _, val = sim_pair
    return val, client.download_dataset(val.id).to_dataframe()


def test_a_dataframe_with_a_column_mapping_gives_back_the_same_dataset(client, sim_frame):
    """A real export's shape (renamed columns, extra columns, rows out of order) converts to
    the very bytes the simulator stored: the same dataset id."""
    info, df = sim_frame
    assert len(df) == info.steps and df["episode"].nunique() == info.episodes
    export = df.rename(columns={"episode": "icustay_id", "step": "bloc", "action": "treatment", "reward": "outcome",
                                "state": "state_idx", "end": "discharge"})
    export = export.rename(columns={f"f{k}": f"x_{k:02d}" for k in range(info.feature_dim)})
    export["bloc"] += 1  # exports count hours from 1
    export["propensity_unused"] = 0.125
    export["note"] = "kept out"
    # Steps of an episode in any order (`bloc` orders them); episodes in order of first row.
    export = export.sample(frac=1.0, random_state=3).sort_values("icustay_id", kind="stable")
    assert not export["bloc"].is_monotonic_increasing
    ds = opesel.Dataset.from_dataframe(
        export, gamma=info.gamma, n_actions=info.n_actions, n_states=info.n_states,
        episode="icustay_id", step="bloc", action="treatment", reward="outcome", features="x_",
        state="state_idx", end="discharge", feature_names=False,
    )
    up = client.upload_dataset(ds)
    assert up.id == info.id, "the conversion changed the data"
    assert up.created is False
    assert (up.episodes, up.steps, up.feature_dim) == (info.episodes, info.steps, info.feature_dim)
    # By default the dataset keeps the columns' names: the same numbers, another dataset.
    named = opesel.Dataset.from_dataframe(
        export, gamma=info.gamma, n_actions=info.n_actions, n_states=info.n_states,
        episode="icustay_id", step="bloc", action="treatment", reward="outcome", features="x_",
        state="state_idx", end="discharge",
    )
    assert named.feature_names == [f"x_{k:02d}" for k in range(info.feature_dim)]
    up_named = client.upload_dataset(named)
    assert up_named.id != info.id
    assert client.download_dataset(up_named.id).feature_names == named.feature_names


def test_a_dataframe_without_states_is_a_new_dataset(client, sim_frame):
    info, df = sim_frame
    up = client.upload_dataframe(df.drop(columns=["state"]), gamma=0.5, n_actions=8, step="step", end="end")
    assert up.created is True and up.id != info.id
    assert up.n_states is None and up.gamma == 0.5 and up.origin == opesel.models.UploadedOrigin()
    # Idempotent: the same upload again is the same dataset.
    again = client.upload_dataframe(df.drop(columns=["state"]), gamma=0.5, n_actions=8, step="step", end="end")
    assert (again.id, again.created) == (up.id, False)


def test_files_json_csv_and_npz(client, sim_frame, tmp_path):
    info, df = sim_frame
    raw = client.artifact(info.id)
    (tmp_path / "data.json").write_bytes(raw)
    assert client.upload_file(tmp_path / "data.json").id == info.id
    df.to_csv(tmp_path / "data.csv", index=False)
    up = client.upload_file(tmp_path / "data.csv", gamma=info.gamma, n_actions=8, n_states=info.n_states)
    assert up.id == info.id
    # The CLI reads the same CSV to the same dataset.
    out = subprocess.run(
        [opesel_cli(client), "dataset", "upload", str(tmp_path / "data.csv"), "--n-actions", "8",
         "--gamma", str(info.gamma), "--n-states", str(info.n_states),
         "--coordinator", client.url, "--token", client._http.headers["Authorization"].split()[1]],
        capture_output=True,
    )
    assert out.returncode == 0, out.stderr.decode()
    assert info.id in out.stdout.decode()


def opesel_cli(client):
    from conftest import opesel_bin

    return str(opesel_bin())


def d3rlpy_arrays(n_episodes=40, seed=0, dim=3, n_actions=4):
    """Flat transition arrays as d3rlpy's MDPDataset keeps them."""
    rng = np.random.default_rng(seed)
    obs, act, rew, term, tout = [], [], [], [], []
    for e in range(n_episodes):
        length = int(rng.integers(1, 8))
        for t in range(length):
            obs.append(rng.normal(size=dim).astype(np.float32))
            act.append(int(rng.integers(n_actions)))
            rew.append(float(rng.normal()))
            last = t == length - 1
            term.append(1.0 if last and e % 2 == 0 else 0.0)
            tout.append(1.0 if last and e % 2 == 1 else 0.0)
    return dict(observations=np.array(obs), actions=np.array(act)[:, None], rewards=np.array(rew, dtype=np.float32),
                terminals=np.array(term, dtype=np.float32), timeouts=np.array(tout, dtype=np.float32))


def test_d3rlpy_arrays_and_npz(client, tmp_path):
    arrays = d3rlpy_arrays()
    up = client.upload_arrays(**arrays, gamma=0.9)
    n = len(arrays["actions"])
    terminated = int(arrays["terminals"].sum())
    assert (up.episodes, up.steps, up.feature_dim, up.n_actions) == (40, n + terminated, 3, 4)
    # What the coordinator stored: each episode's return is the arrays' discounted return,
    # terminated episodes end in an action-less step, truncated ones on their last action.
    stored = client.download_dataset(up.id)
    ends = np.flatnonzero(arrays["terminals"] + arrays["timeouts"])
    start = 0
    for ep, last in zip(stored.episodes, ends):
        r = arrays["rewards"][start:last + 1].astype(np.float64)
        ret = sum(0.9 ** t * s["reward"] for t, s in enumerate(ep["steps"]))
        assert ret == pytest.approx(float(np.sum(r * 0.9 ** np.arange(len(r)))), rel=1e-12)
        assert ep["end"] == ("terminated" if arrays["terminals"][last] else "truncated")
        assert ("action" in ep["steps"][-1]) == (ep["end"] == "truncated")
        # Stored as float32 (the shortest decimal that round-trips), equal to the arrays'.
        np.testing.assert_array_equal(np.array([s["features"] for s in ep["steps"][: last + 1 - start]], np.float32),
                                      arrays["observations"][start:last + 1])
        start = last + 1
    np.savez(tmp_path / "data.npz", **arrays)
    assert client.upload_file(tmp_path / "data.npz", gamma=0.9).id == up.id
    # The CLI reads the same file to the same dataset.
    assert cli_upload(client, tmp_path / "data.npz", "--n-actions", "4", "--gamma", "0.9") == up.id


def cli_upload(client, path, *flags) -> str:
    """`opesel dataset upload PATH FLAGS…` against the client's coordinator; the printed id."""
    out = subprocess.run(
        [opesel_cli(client), "dataset", "upload", str(path), *flags,
         "--coordinator", client.url, "--token", client._http.headers["Authorization"].split()[1]],
        capture_output=True,
    )
    assert out.returncode == 0, out.stderr.decode()
    return out.stdout.decode().split()[0]


def test_an_export_with_done_flags_reads_as_the_cli_reads_its_csv(client, tmp_path):
    """Rows that all carry an action, a done flag on the last row of each stay, hours from 1:
    a terminated stay gets an exit step after its last row, in both readers."""
    rng = np.random.default_rng(5)
    rows = []
    for stay in range(30):
        length = int(rng.integers(1, 6))
        for hour in range(1, length + 1):
            rows.append({"icustay_id": 1000 + stay, "bloc": hour, "iv": int(rng.integers(3)),
                         "outcome": float(rng.normal()), "hr": float(rng.normal()), "sbp": float(rng.normal()),
                         "died": int(hour == length and stay % 3 == 0), "charttime": f"t{hour}"})
    df = pd.DataFrame(rows)
    mapping = dict(episode="icustay_id", step="bloc", action="iv", reward="outcome", features=["hr", "sbp"], end="died")
    up = client.upload_dataframe(df, gamma=0.95, n_actions=3, **mapping)
    stored = client.download_dataset(up.id)
    assert stored.feature_names == ["hr", "sbp"]
    ends = stored.terminated
    assert ends.sum() == 10 and up.steps == len(df) + 10
    assert (stored.actions[stored.episode_starts[1:][ends] - 1] == -1).all()
    df.to_csv(tmp_path / "export.csv", index=False)
    cli = cli_upload(client, tmp_path / "export.csv", "--n-actions", "3", "--gamma", "0.95",
                     "--episode-col", "icustay_id", "--step-col", "bloc", "--action-col", "iv",
                     "--reward-col", "outcome", "--feature-cols", "hr,sbp", "--end-col", "died")
    assert cli == up.id


def exact_value(service, policy: str) -> float:
    out = subprocess.run([service.bin, "sim", "value", "--policy", policy, "--json"], capture_output=True, check=True)
    return json.loads(out.stdout)["value"]


def test_tabular_policies_from_actions_and_probabilities(service, client, sim_pair):
    """Uploaded tabular candidates are run, and their true values are the exact ones."""
    train, val = sim_pair
    probs = np.zeros((SEPSIS_STATES, SEPSIS_ACTIONS))
    probs[:, 5] = 1.0
    candidates = client.upload_policies({
        "always 3": opesel.Policy.from_actions(np.full(SEPSIS_STATES, 3), SEPSIS_ACTIONS),
        "always 5": opesel.Policy.from_probabilities(probs),
        "always 0": opesel.Policy.from_actions([0] * SEPSIS_STATES, SEPSIS_ACTIONS),
    })
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=2),
        ground_truth=True, approximator="tabular", name="python-uploaded-tabular",
    )
    sid = client.submit(spec)
    assert client.watch(sid, timeout=120, progress=False).state == "completed"
    df = client.report(sid)
    assert df["name"].tolist() == ["always 3", "always 5", "always 0"]
    for name, a in (("always 3", 3), ("always 5", 5), ("always 0", 0)):
        row = df[df["name"] == name].iloc[0]
        assert row["true_value"] == pytest.approx(exact_value(service, f"constant:{a}"), abs=1e-9)
        assert row["policy"] == [p.policy for p in candidates.policies if p.name == name][0]


def treatment_features():
    """Feature columns of the sepsis one-hot encoding that hold the current treatments:
    antibiotics at 15 + abx, vasopressors at 17 + vaso, ventilation at 19 + vent."""
    return {"abx": 15, "vaso": 17, "vent": 19}


def keep_treatment_layers():
    """Two networks computing one policy: Q_a counts how many of action a's treatments
    (a = 4·abx + 2·vent + vaso) match the state's current ones, so the greedy action keeps
    the current treatments. One is a single linear layer, the other selects the six treatment
    features with a (6 × 21) ReLU layer first: different shapes, same function, so only a
    correct weight layout gives both the same value."""
    f = treatment_features()
    w = np.zeros((8, 21), np.float32)
    for a in range(8):
        abx, vent, vaso = (a >> 2) & 1, (a >> 1) & 1, a & 1
        w[a, f["abx"] + abx] = 1.0
        w[a, f["vaso"] + vaso] = 1.0
        w[a, f["vent"] + vent] = 1.0
    cols = [15, 16, 17, 18, 19, 20]
    select = np.zeros((6, 21), np.float32)
    select[np.arange(6), cols] = 1.0
    one = [(w, np.zeros(8, np.float32))]
    two = [(select, np.zeros(6, np.float32)), (w[:, cols], np.zeros(8, np.float32))]
    return one, two


def test_neural_policies_in_opesel_format(service, client, sim_pair):
    train, val = sim_pair
    one, two = keep_treatment_layers()
    bias_only = [(np.zeros((8, 21), np.float32), np.eye(8, dtype=np.float32)[3])]
    candidates = client.upload_policies({
        "keep (1 layer)": opesel.Policy.from_layers(one),
        "keep (2 layers)": opesel.Policy.from_layers(two),
        "always 3": opesel.Policy.from_layers(bias_only),
    })
    spec = opesel.StudySpec(
        training_dataset=train.id, validation_dataset=val.id, candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=1, horizon=2),
        ground_truth=True, approximator="neural", name="python-uploaded-neural",
        networks=opesel.NetworkSettings(auxiliary_hidden=[8], fqi_max_epochs=1, auxiliary_max_epochs=1, patience=1,
                                        batch_size=256, merge_rows=True),
    )
    sid = client.submit(spec)
    status = client.watch(sid, timeout=180, progress=False)
    assert status.state == "completed", status.error
    df = client.report(sid).set_index("name")
    assert df.loc["always 3", "true_value"] == pytest.approx(exact_value(service, "constant:3"), abs=1e-9)
    keep1, keep2 = df.loc["keep (1 layer)", "true_value"], df.loc["keep (2 layers)", "true_value"]
    assert keep1 == keep2
    assert abs(keep1 - df.loc["always 3", "true_value"]) > 1e-6
    assert df.loc["keep (1 layer)", "score_wis"] == df.loc["keep (2 layers)", "score_wis"]


def test_torch_sequential_converts_like_its_layers():
    torch = pytest.importorskip("torch", reason="the torch extra is not installed (not part of CI: a CPU wheel is ~700 MB)")
    net = torch.nn.Sequential(torch.nn.Linear(21, 6), torch.nn.ReLU(), torch.nn.Linear(6, 8))
    layers = [(net[0].weight.detach().numpy(), net[0].bias.detach().numpy()),
              (net[2].weight.detach().numpy(), net[2].bias.detach().numpy())]
    assert opesel.Policy.from_torch(net).data == opesel.Policy.from_layers(layers).data
    with pytest.raises(opesel.DataError, match="Tanh"):
        opesel.Policy.from_torch(torch.nn.Sequential(torch.nn.Linear(21, 6), torch.nn.Tanh(), torch.nn.Linear(6, 8)))


def test_values_reach_the_coordinator_bit_for_bit(client):
    """float32 features (extremes, subnormals, negative zero) and float64 rewards survive the
    upload exactly, and the same values give the same id whatever their source."""
    f32 = np.finfo(np.float32)
    feats = np.array([[f32.max, -f32.max], [f32.tiny, 1e-45], [-0.0, 1 / 3], [0.1, 123456.789]], np.float32)
    rewards = np.array([0.1 + 0.2, -1e-300, 1 / 3, 0.0])
    up = client.upload_arrays(observations=feats, actions=[0, 1, 0, 1], rewards=rewards, timeouts=[0, 0, 0, 1], gamma=1.0)
    back = client.download_dataset(up.id)
    np.testing.assert_array_equal(back.features.view(np.uint32), feats.view(np.uint32))
    np.testing.assert_array_equal(back.rewards.view(np.uint64), rewards.view(np.uint64))
    again = client.upload_dataframe(back.to_dataframe(), gamma=1.0, n_actions=2, step="step", end="end")
    assert (again.id, again.created) == (up.id, False)


def test_network_bytes_equal_the_converter_scripts(tmp_path):
    """Policy.from_layers writes the bytes tools/torch_to_opesel.py writes for the same layers."""
    from conftest import REPO

    rng = np.random.default_rng(2)
    layers = [(rng.normal(size=(5, 3)).astype(np.float32), rng.normal(size=5).astype(np.float32)),
              (rng.normal(size=(4, 5)).astype(np.float32), rng.normal(size=4).astype(np.float32))]
    spec = [{"weight": w.astype(np.float64).tolist(), "bias": b.astype(np.float64).tolist()} for w, b in layers]
    (tmp_path / "layers.json").write_text(json.dumps(spec))
    subprocess.run([sys.executable, str(REPO / "tools" / "torch_to_opesel.py"), "--from-json",
                    str(tmp_path / "layers.json"), str(tmp_path / "q.opesel")], check=True, capture_output=True)
    assert opesel.Policy.from_layers(layers).data == (tmp_path / "q.opesel").read_bytes()
