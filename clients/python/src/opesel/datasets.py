"""Datasets in the coordinator's canonical JSON format, built from what Python users have:
a pandas DataFrame with a column mapping, numpy arrays in the d3rlpy/Minari flat layout, or a
file (canonical JSON, CSV, ``.npz``, Parquet).

The canonical format (``schema_version`` 1, see ``ope::dataset``) is a list of episodes, each
a list of steps ``{features, action, reward, state?}`` and an ``end`` (``terminated`` or
``truncated``). Only the last step of an episode may lack an action: it is the final
observation (the terminal state, which may carry the exit reward, or the state a truncated
episode stopped at, reward 0). The coordinator validates every upload again and names the
offending step; the checks here catch what a conversion gets wrong before the bytes travel,
naming the DataFrame row or array index instead.

Features are sent as float32 values and rewards as float64, exactly: the same data always give
the same bytes and so the same dataset id.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np

from .errors import DataError

SCHEMA_VERSION = 1

_FEATURE_COLUMN = re.compile(r"^f(\d+)$")


def _finite(values: np.ndarray, what: str, where) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.argmax(bad.reshape(len(values), -1).any(axis=1))) if values.ndim > 1 else int(np.argmax(bad))
        raise DataError(f"{what} is missing or not finite", where(i))


def _missing(v) -> bool:
    """None, NaN, or pandas' NA/NaT."""
    if v is None or type(v).__name__ in ("NAType", "NaTType"):
        return True
    return isinstance(v, float) and v != v


def _as_int_column(values: np.ndarray, what: str, where, allow_missing: bool = False):
    """Integers (or None where missing, when allowed) from a numeric or object column."""
    out: List[Optional[int]] = []
    for i, v in enumerate(values.tolist()):
        if _missing(v):
            if not allow_missing:
                raise DataError(f"{what} is missing", where(i))
            out.append(None)
            continue
        try:
            ok = not isinstance(v, bool) and float(v).is_integer() and float(v) >= 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise DataError(f"{what} must be a non-negative integer, got {v!r}", where(i))
        out.append(int(float(v)))
    return out


@dataclass
class Dataset:
    """A dataset in the canonical format, ready to upload (``Client.upload_dataset``)."""

    #: The canonical JSON object.
    data: Dict[str, Any]

    @property
    def n_actions(self) -> int:
        return self.data["n_actions"]

    @property
    def feature_dim(self) -> int:
        return self.data["feature_dim"]

    @property
    def n_states(self) -> Optional[int]:
        return self.data.get("n_states")

    @property
    def gamma(self) -> float:
        return self.data["gamma"]

    @property
    def episodes(self) -> List[Dict[str, Any]]:
        return self.data["episodes"]

    @property
    def n_steps(self) -> int:
        return sum(len(e["steps"]) for e in self.episodes)

    def to_json_bytes(self) -> bytes:
        """Compact JSON, as uploaded."""
        return json.dumps(self.data, separators=(",", ":"), allow_nan=False).encode()

    @classmethod
    def from_json_bytes(cls, raw: bytes) -> "Dataset":
        """Parses canonical JSON (e.g. a dataset downloaded from the coordinator)."""
        try:
            data = json.loads(raw)
        except ValueError as e:
            raise DataError(f"not JSON: {e}") from None
        if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
            raise DataError(
                f"not a canonical dataset (schema_version {SCHEMA_VERSION} expected)", "schema_version"
            )
        return cls(data)

    # --- builders ---------------------------------------------------------------------------

    @classmethod
    def from_dataframe(
        cls,
        df,
        *,
        gamma: float,
        n_actions: Optional[int] = None,
        episode: str = "episode",
        action: str = "action",
        reward: str = "reward",
        features: Union[None, str, Sequence[str]] = None,
        step: Optional[str] = None,
        state: Optional[str] = None,
        end: Optional[str] = None,
        n_states: Optional[int] = None,
    ) -> "Dataset":
        """One row per step; the mapping names the columns, every other column is ignored.

        - ``episode``: episode id column (non-negative integers are kept as ids; any other
          values are numbered 0, 1, … in order of first appearance);
        - ``step``: optional step index within the episode; when given, rows are ordered by
          it and it must run 0, 1, 2, …; otherwise the DataFrame's row order is the time order
          and each episode's rows must be contiguous;
        - ``action``: integer action; missing (NaN/None) only on an episode's last row, which
          is then its final observation;
        - ``reward``: the step's reward;
        - ``features``: a list of columns, or a prefix (``"x_"`` takes every column starting
          with it, in DataFrame order); default: the columns ``f0, f1, …`` in numeric order;
        - ``state``: optional discrete state index (tabular studies need it);
        - ``end``: optional column with ``terminated``/``truncated`` on an episode's last row
          (elsewhere empty); default: ``terminated`` if the last row has no action, else
          ``truncated``;
        - ``n_actions`` / ``n_states``: default one more than the largest value seen.

        Missing values are refused with the row (the DataFrame's index label) and column.
        """
        columns = list(df.columns)
        for role, col in (("episode", episode), ("action", action), ("reward", reward)):
            if col not in columns:
                raise DataError(f"no column {col!r} for the {role} (columns: {columns[:20]})", role)
        for role, col in (("step", step), ("state", state), ("end", end)):
            if col is not None and col not in columns:
                raise DataError(f"no column {col!r} for the {role}", role)
        feature_cols = _feature_columns(columns, features)
        labels = list(df.index)

        def row(i: int) -> str:
            return f"row {labels[i]!r}"

        ep_raw = df[episode].to_numpy()
        missing = [i for i, v in enumerate(ep_raw.tolist()) if _missing(v)]
        if missing:
            raise DataError("episode is missing", f"{row(missing[0])}, column {episode!r}")
        # Ordering: by first appearance of the episode, then by step (stable).
        first_seen: Dict[Any, int] = {}
        for i, v in enumerate(ep_raw.tolist()):
            first_seen.setdefault(v, i)
        ep_rank = np.array([first_seen[v] for v in ep_raw.tolist()])
        if step is not None:
            steps = np.array(_as_int_column(df[step].to_numpy(), f"column {step!r}", lambda i: row(i)))
            order = np.lexsort((steps, ep_rank))
        else:
            order = np.argsort(ep_rank, kind="stable")
            if np.any(order != np.arange(len(order))):
                i = int(np.argmax(order != np.arange(len(order))))
                raise DataError(
                    f"the rows of episode {ep_raw[order[i]]!r} are not contiguous (give step= to order them)",
                    row(int(order[i])),
                )
        def at(col: str):
            return lambda i: f"{row(int(order[i]))}, column {col!r}"

        x = _numeric(df, feature_cols, "feature")[order]
        bad = ~np.isfinite(x)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise DataError("feature is missing or not finite", at(feature_cols[c])(r))
        r_vals = _numeric(df, [reward], "reward")[order, 0]
        _finite(r_vals, "reward", at(reward))
        acts = _as_int_column(df[action].to_numpy(dtype=object)[order], "action", at(action), allow_missing=True)
        states = (
            _as_int_column(df[state].to_numpy(dtype=object)[order], "state", at(state), allow_missing=True)
            if state is not None
            else None
        )
        ends = df[end].to_numpy(dtype=object)[order].tolist() if end is not None else None
        if step is not None:
            steps = steps[order]
        ep_sorted = ep_raw[order].tolist()
        # Non-negative integer ids are kept (also when pandas made the column float); any
        # other ids are numbered in order of first appearance.
        int_ids = all(
            isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and float(v).is_integer() and v >= 0
            for v in first_seen
        )
        return cls._assemble(
            episode_keys=ep_sorted,
            ids=(lambda k: int(k)) if int_ids else {k: n for n, k in enumerate(first_seen)}.__getitem__,
            features=x,
            actions=acts,
            rewards=r_vals,
            states=states,
            ends=ends,
            steps=steps if step is not None else None,
            gamma=gamma,
            n_actions=n_actions,
            n_states=n_states,
            where=lambda i, col: at(col)(i),
            columns={"action": action, "end": end or "end", "step": step or "step", "state": state or "state"},
        )

    @classmethod
    def from_arrays(
        cls,
        observations,
        actions,
        rewards,
        terminals=None,
        timeouts=None,
        *,
        gamma: float,
        n_actions: Optional[int] = None,
        states=None,
        n_states: Optional[int] = None,
        terminal_state: Optional[int] = None,
    ) -> "Dataset":
        """The d3rlpy ``MDPDataset`` / Minari flat layout: N transitions in time order,
        ``observations`` (N, d), discrete ``actions`` (N,), ``rewards`` (N,), and the flags
        ``terminals`` / ``timeouts`` (N,) marking each episode's last transition.

        A transition flagged terminal ends its episode as ``terminated``: a final
        action-less step with reward 0 is appended after it (its features repeat the last
        observation and are never bootstrapped from; with ``states`` its state is
        ``terminal_state``), so the last action's reward is a transition into a terminal
        state, as in d3rlpy. A timeout (or the end of the arrays) ends it as ``truncated``;
        its last transition has no recorded successor.
        """
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim == 1:
            obs = obs[:, None]
        if obs.ndim != 2:
            raise DataError(f"observations must have shape (N, d), got {obs.shape}", "observations")
        n = obs.shape[0]

        def flat(a, name, dtype=np.float64):
            a = np.asarray(a)
            if a.ndim == 2 and a.shape[1] == 1:
                a = a[:, 0]
            if a.shape != (n,):
                raise DataError(f"{name} must have shape ({n},), got {a.shape}", name)
            return a.astype(dtype) if dtype is not None else a

        def index(name):
            return lambda i, col=None: f"{name}[{i}]"

        _finite(obs, "observation", index("observations"))
        act = flat(actions, "actions", None)
        if act.dtype.kind == "f":
            if not np.all(np.isfinite(act)) or not np.all(act == np.round(act)):
                i = int(np.argmax(~np.isfinite(act) | (act != np.round(act))))
                raise DataError(f"actions must be integers (discrete actions), got {act[i]!r}", f"actions[{i}]")
        elif act.dtype.kind not in "iu":
            raise DataError(f"actions must be integers, got dtype {act.dtype}", "actions")
        if np.any(act < 0):
            i = int(np.argmax(act < 0))
            raise DataError(f"action {act[i]} is negative", f"actions[{i}]")
        act = act.astype(np.int64)
        rew = flat(rewards, "rewards")
        _finite(rew, "reward", index("rewards"))
        term = flat(terminals, "terminals", bool) if terminals is not None else np.zeros(n, bool)
        tout = flat(timeouts, "timeouts", bool) if timeouts is not None else np.zeros(n, bool)
        st = None
        if states is not None:
            st = flat(states, "states", None)
            if st.dtype.kind not in "iu" or np.any(st < 0):
                raise DataError("states must be non-negative integers", "states")
            if term.any() and terminal_state is None:
                raise DataError("terminated episodes need terminal_state= (the state of their final step)", "terminal_state")
        if n == 0:
            raise DataError("no transitions", "observations")
        ends_at = np.flatnonzero(term | tout)
        if len(ends_at) == 0 or ends_at[-1] != n - 1:
            ends_at = np.append(ends_at, n - 1)
        features, acts, rws, sts, keys, ends, source = [], [], [], [], [], [], []
        start = 0
        for e, last in enumerate(ends_at.tolist()):
            for i in range(start, last + 1):
                features.append(obs[i])
                acts.append(int(act[i]))
                rws.append(rew[i])
                sts.append(None if st is None else int(st[i]))
                keys.append(e)
                ends.append(None)
                source.append(i)
            if term[last]:
                features.append(obs[last])
                acts.append(None)
                rws.append(0.0)
                sts.append(None if st is None else int(terminal_state))
                keys.append(e)
                ends.append("terminated")
                source.append(None)
            else:
                ends[-1] = "truncated"
            start = last + 1
        return cls._assemble(
            episode_keys=keys,
            ids=int,
            features=np.array(features),
            actions=acts,
            rewards=np.array(rws),
            states=sts if st is not None else None,
            ends=ends,
            steps=None,
            gamma=gamma,
            n_actions=n_actions,
            n_states=n_states,
            where=lambda i, col: f"{col}[{source[i]}]" if source[i] is not None else f"{col}: the final step after transition {source[i - 1]}",
            columns={"action": "actions", "end": "terminals", "step": "step", "state": "states"},
        )

    @classmethod
    def from_file(cls, path: Union[str, Path], **options) -> "Dataset":
        """By extension: ``.json`` (canonical), ``.csv`` and ``.parquet`` (one row per step,
        read with pandas; ``options`` are those of :meth:`from_dataframe`, whose defaults are
        opesel's CSV columns ``episode, step, action, reward, f0…, state, end``), ``.npz``
        (the arrays of :meth:`from_arrays`: ``observations, actions, rewards, terminals,
        timeouts`` and optionally ``states``)."""
        p = Path(path)
        ext = p.suffix.lower()
        if ext == ".json":
            return cls.from_json_bytes(p.read_bytes())
        if ext in (".csv", ".parquet"):
            import pandas as pd

            df = pd.read_csv(p) if ext == ".csv" else pd.read_parquet(p)
            if ext == ".csv":
                cols = set(df.columns)
                options.setdefault("step", "step" if "step" in cols else None)
                options.setdefault("state", "state" if "state" in cols else None)
                options.setdefault("end", "end" if "end" in cols else None)
            return cls.from_dataframe(df, **options)
        if ext == ".npz":
            with np.load(p, allow_pickle=False) as z:
                names = set(z.files)
                missing = {"observations", "actions", "rewards"} - names
                if missing:
                    raise DataError(f"{p.name} lacks the arrays {sorted(missing)}", str(p))
                arrays = {k: z[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "states") if k in names}
            return cls.from_arrays(**arrays, **options)
        raise DataError(f"{p.name}: unknown extension {ext!r} (json, csv, parquet or npz)", str(p))

    def to_dataframe(self):
        """One row per step: ``episode, step, action, reward, f0…, state, end`` (opesel's CSV
        columns; ``end`` on each episode's last row)."""
        import pandas as pd

        rows: Dict[str, list] = {"episode": [], "step": [], "action": [], "reward": []}
        feats: List[list] = []
        states: List[Optional[int]] = []
        ends: List[Optional[str]] = []
        for ep in self.episodes:
            n = len(ep["steps"])
            for t, s in enumerate(ep["steps"]):
                rows["episode"].append(ep["id"])
                rows["step"].append(t)
                rows["action"].append(s.get("action"))
                rows["reward"].append(s["reward"])
                feats.append(s["features"])
                states.append(s.get("state"))
                ends.append(ep["end"] if t == n - 1 else None)
        df = pd.DataFrame(rows)
        df["action"] = pd.array(df["action"].tolist(), dtype="Int64")
        f = np.asarray(feats, dtype=np.float32).reshape(len(feats), self.feature_dim)
        for k in range(self.feature_dim):
            df[f"f{k}"] = f[:, k]
        if self.n_states is not None:
            df["state"] = pd.array(states, dtype="Int64")
        df["end"] = ends
        return df

    # --- the one place that builds episodes -------------------------------------------------

    @classmethod
    def _assemble(
        cls,
        *,
        episode_keys: list,
        ids,
        features: Optional[np.ndarray],
        actions: List[Optional[int]],
        rewards: np.ndarray,
        states: Optional[List[Optional[int]]],
        ends: Optional[list],
        steps,
        gamma: float,
        n_actions: Optional[int],
        n_states: Optional[int],
        where,
        columns: Dict[str, str],
    ) -> "Dataset":
        n = len(episode_keys)
        if n == 0:
            raise DataError("no rows", "episodes")
        if not (isinstance(gamma, (int, float)) and 0.0 <= gamma <= 1.0):
            raise DataError(f"gamma must be in [0, 1], got {gamma!r}", "gamma")
        if features is None or features.shape[1] == 0:
            raise DataError("no feature columns", "features")
        # float32 exactly, sent as the float64 equal to it (the shortest repr round-trips).
        f32 = features.astype(np.float32)
        if not np.all(np.isfinite(f32)):
            r, _ = np.argwhere(~np.isfinite(f32))[0]
            raise DataError("feature overflows float32", where(int(r), "features"))
        feat_rows = f32.astype(np.float64).tolist()
        seen_actions = [a for a in actions if a is not None]
        if n_actions is None:
            n_actions = (max(seen_actions) + 1) if seen_actions else 1
        if states is not None and n_states is None:
            seen_states = [s for s in states if s is not None]
            n_states = (max(seen_states) + 1) if seen_states else None
        episodes: List[Dict[str, Any]] = []
        ids_seen = set()
        i = 0
        while i < n:
            key = episode_keys[i]
            j = i
            while j + 1 < n and episode_keys[j + 1] == key:
                j += 1
            ep_id = ids(key)
            if ep_id in ids_seen:
                raise DataError(f"episode id {ep_id} appears twice", where(i, columns["action"]))
            ids_seen.add(ep_id)
            ep_steps = []
            for t in range(i, j + 1):
                if steps is not None and steps[t] != t - i:
                    raise DataError(
                        f"episode {key!r} has step {steps[t]} where step {t - i} belongs (steps run 0, 1, 2, …)",
                        where(t, columns["step"]),
                    )
                a = actions[t]
                if a is None and t != j:
                    raise DataError("action is missing (only an episode's last row may have none)", where(t, columns["action"]))
                if a is not None and a >= n_actions:
                    raise DataError(f"action {a} is not below n_actions = {n_actions}", where(t, columns["action"]))
                s: Dict[str, Any] = {"features": feat_rows[t]}
                if states is not None and states[t] is not None:
                    if n_states is not None and states[t] >= n_states:
                        raise DataError(f"state {states[t]} is not below n_states = {n_states}", where(t, columns["state"]))
                    s["state"] = states[t]
                if a is not None:
                    s["action"] = a
                s["reward"] = float(rewards[t])
                ep_steps.append(s)
                if ends is not None and t != j and not _missing(ends[t]) and ends[t] != "":
                    raise DataError("end is only allowed on an episode's last row", where(t, columns["end"]))
            end_value = ends[j] if ends is not None else None
            if _missing(end_value) or end_value == "":
                end_value = "terminated" if actions[j] is None else "truncated"
            if end_value not in ("terminated", "truncated"):
                raise DataError(f"end must be 'terminated' or 'truncated', got {end_value!r}", where(j, columns["end"]))
            if end_value == "truncated" and actions[j] is None and ep_steps[-1]["reward"] != 0.0:
                raise DataError(
                    "the final observation of a truncated episode must have reward 0", where(j, "reward")
                )
            episodes.append({"id": ep_id, "end": end_value, "steps": ep_steps})
            i = j + 1
        data: Dict[str, Any] = {
            "schema_version": SCHEMA_VERSION,
            "feature_dim": int(f32.shape[1]),
            "n_actions": int(n_actions),
            "gamma": float(gamma),
        }
        if n_states is not None:
            data["n_states"] = int(n_states)
        data["episodes"] = episodes
        return cls(data)


def _numeric(df, cols: List[str], what: str) -> np.ndarray:
    """The columns as float64 (missing values as NaN), or a DataError naming the column that
    is not numeric."""
    try:
        return df[cols].to_numpy(dtype=np.float64, na_value=np.nan)
    except (TypeError, ValueError):
        for c in cols:
            try:
                df[[c]].to_numpy(dtype=np.float64, na_value=np.nan)
            except (TypeError, ValueError) as e:
                raise DataError(f"{what} column is not numeric ({e})", f"column {c!r}") from None
        raise


def _feature_columns(columns: List[str], features) -> List[str]:
    if features is None:
        numbered = sorted(
            ((int(m.group(1)), c) for c in columns if isinstance(c, str) and (m := _FEATURE_COLUMN.match(c))),
        )
        picked = [c for _, c in numbered]
        if not picked:
            raise DataError("no feature columns f0, f1, … (pass features= a list or a prefix)", "features")
        if [k for k, _ in numbered] != list(range(len(numbered))):
            raise DataError("feature columns must be f0, f1, … without gaps", "features")
        return picked
    if isinstance(features, str):
        picked = [c for c in columns if isinstance(c, str) and c.startswith(features)]
        if not picked:
            raise DataError(f"no column starts with {features!r}", "features")
        return picked
    picked = list(features)
    missing = [c for c in picked if c not in columns]
    if missing:
        raise DataError(f"no columns {missing}", "features")
    return picked
