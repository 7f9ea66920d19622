"""From a DataFrame and two policies to a selection report and figures, as in a notebook.

Needs a coordinator with a worker (see the README's "From Python"):

    export OPESEL_COORDINATOR=http://127.0.0.1:8080 OPESEL_TOKEN=secret
    python select_from_dataframe.py --out figures/

The logged data are the sepsis simulator's, exported the way a hospital's would be (one row
per hour of a stay, its own column names), so that the exact value of every policy is known
and the report can say how good the selection was. With your own data, start at step 2.
"""

import argparse
from pathlib import Path

import numpy as np

import opesel

N_STATES, N_ACTIONS, GAMMA = 1442, 8, 0.99


def logged_data(client: opesel.Client, episodes: int, seed: int):
    """Step 1: a DataFrame of logged episodes (here simulated, then renamed like an export)."""
    sim = client.simulate_dataset(episodes, seed=seed, behavior="epsilon-greedy:0.5")
    df = client.download_dataset(sim.id).to_dataframe()
    return df.rename(columns={"episode": "stay_id", "step": "hour", "action": "treatment",
                              "reward": "outcome", "state": "state_id", "end": "discharge"})


def behaviour_cloning(df) -> np.ndarray:
    """Candidate 1: in each state, the treatment the clinicians chose most often."""
    counts = np.zeros((N_STATES, N_ACTIONS))
    acted = df.dropna(subset=["treatment"])
    np.add.at(counts, (acted["state_id"].to_numpy(int), acted["treatment"].to_numpy(int)), 1)
    return counts.argmax(axis=1)


def q_iteration(df, iterations: int = 60) -> np.ndarray:
    """Candidate 2: greedy in the Q-function of the data's empirical MDP (value iteration on
    the observed transitions; unseen state-actions count as worthless)."""
    df = df.sort_values(["stay_id", "hour"])
    s = df["state_id"].to_numpy(int)
    a = df["treatment"].to_numpy(float)
    r = df["outcome"].to_numpy(float)
    same = df["stay_id"].to_numpy()[1:] == df["stay_id"].to_numpy()[:-1]
    idx = np.flatnonzero(same & ~np.isnan(a[:-1]))  # steps with an action and a successor
    nxt_has_action = ~np.isnan(a[idx + 1])
    n = np.zeros((N_STATES, N_ACTIONS))
    np.add.at(n, (s[idx], a[idx].astype(int)), 1)
    q = np.zeros((N_STATES, N_ACTIONS))
    for _ in range(iterations):
        v = q.max(axis=1)
        # A successor without an action is the exit step: its reward ends the episode.
        target = r[idx] + GAMMA * np.where(nxt_has_action, v[s[idx + 1]], r[idx + 1])
        total = np.zeros_like(q)
        np.add.at(total, (s[idx], a[idx].astype(int)), target)
        q = np.where(n > 0, total / np.maximum(n, 1), -1e9)
    return q.argmax(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("opesel-example-figures"), help="where the figures go")
    ap.add_argument("--episodes", type=int, default=2000)
    args = ap.parse_args()

    client = opesel.Client()  # $OPESEL_COORDINATOR, $OPESEL_TOKEN
    # Policies are trained on one half of the stays and judged on the other: scoring a policy
    # on the data it was fitted to flatters it.
    train_df = logged_data(client, args.episodes, seed=1)
    val_df = logged_data(client, args.episodes, seed=2)
    print(f"logged data: {len(train_df)} + {len(val_df)} rows, columns {list(val_df.columns)[:8]}…")

    # Step 2: upload the validation DataFrame with a column mapping.
    data = client.upload_dataframe(
        val_df, gamma=GAMMA, n_actions=N_ACTIONS, n_states=N_STATES,
        episode="stay_id", step="hour", action="treatment", reward="outcome",
        features=[f"f{k}" for k in range(21)], state="state_id", end="discharge",
    )
    print(f"dataset {data.id[:12]}…: {data.episodes} episodes, {data.steps} steps ({data.origin.TYPE})")

    # Step 3: two candidate policies, trained here with numpy on the training half, uploaded
    # as tabular policies.
    candidates = client.upload_policies({
        "behaviour cloning": opesel.Policy.from_actions(behaviour_cloning(train_df), N_ACTIONS),
        "Q-iteration": opesel.Policy.from_actions(q_iteration(train_df), N_ACTIONS),
    })

    # Step 4: the study: WIS ranks both, FQE scores the kept ones; exact values where known.
    spec = opesel.StudySpec(
        name="python example",
        training_dataset=data.id,
        validation_dataset=data.id,
        candidates=candidates,
        selection=opesel.SelectionPlan(stage1="wis", stage2="fqe", alpha=2),
        approximator="tabular",
        ground_truth=data.origin.TYPE == "simulated",
        seed=1,
    )
    study = client.submit(spec)
    status = client.watch(study)
    if status.state != "completed":
        raise SystemExit(f"study {study} {status.state}: {status.error}")

    # Step 5: the report as a DataFrame, and the figures.
    report = client.report(study)
    print(report[["name", "score_wis", "score_fqe", "true_value", "true_rank", "chosen"]].to_string())
    rep = report.attrs["report"]
    print(f"chosen: {rep.chosen.name} (FQE {rep.chosen.stage2_score:.4f}), regret {rep.chosen_regret}")
    figures = opesel.plot(report, save_dir=args.out)
    for name in figures:
        print(f"wrote {args.out / (name + '.svg')}")


if __name__ == "__main__":
    main()
