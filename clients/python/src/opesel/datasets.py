"""Datasets in the coordinator's canonical JSON format, built from what Python users have:
a pandas DataFrame with a column mapping, numpy arrays in the d3rlpy/Minari flat layout, or a
file (canonical JSON, CSV, ``.npz``); other formats through pandas
(``Dataset.from_dataframe(pd.read_parquet(path), …)``).

The canonical format (``schema_version`` 1, see ``ope::dataset``) is a list of episodes, each
a list of steps ``{features, action, reward, state?}`` and an ``end`` (``terminated`` or
``truncated``). Only the last step of an episode may lack an action: it is the final
observation (the terminal state, which may carry the exit reward, or the state a truncated
episode stopped at, reward 0). The coordinator validates every upload again and names the
offending step; the checks here catch what a conversion gets wrong before the bytes travel,
naming the DataFrame row or array index instead.

A :class:`Dataset` keeps its steps as columns (numpy arrays), so large exports convert and
serialise without a Python object per value. Features are float32 and rewards float64: the
same data always give the same canonical bytes on the coordinator and so the same dataset id.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np

from .errors import DataError

SCHEMA_VERSION = 1

#: Rows serialised per chunk by ``to_json_bytes`` (bounds the temporary Python objects).
_CHUNK = 20_000

_FEATURE_COLUMN = re.compile(r"^f(\d+)$")

#: ``actions`` / ``states`` value meaning "none" (an exit step's action, a step without state).
NONE = -1


class _Native:
    """The default of an optional column role: the column of the role's own name, if any."""

    def __repr__(self) -> str:
        return "NATIVE"


NATIVE = _Native()


@dataclass
class Dataset:
    """A dataset in the canonical format, held as columns, ready to upload
    (``Client.upload_dataset``). Build one with :meth:`from_dataframe`, :meth:`from_arrays`
    or :meth:`from_file`."""

    feature_dim: int
    n_actions: int
    gamma: float
    n_states: Optional[int]
    #: (N, feature_dim) float32, the steps of every episode in order.
    features: np.ndarray
    #: (N,) int64, :data:`NONE` on an action-less final step.
    actions: np.ndarray
    #: (N,) float64.
    rewards: np.ndarray
    #: (N,) int64 discrete states (:data:`NONE` where a step has none), or None.
    states: Optional[np.ndarray]
    #: (E,) int64 episode ids.
    episode_ids: np.ndarray
    #: (E + 1,) offsets: episode e is rows ``episode_starts[e]:episode_starts[e + 1]``.
    episode_starts: np.ndarray
    #: (E,) bool: True for ``terminated``, False for ``truncated``.
    terminated: np.ndarray
    #: (N,) float64 logged behaviour probability of each step's action (NaN where none was
    #: logged), or None.
    propensities: Optional[np.ndarray] = None
    #: Names of the features, in order (empty: unnamed); reports show them.
    feature_names: List[str] = field(default_factory=list)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ids)

    @property
    def n_steps(self) -> int:
        return len(self.rewards)

    @property
    def episodes(self) -> List[Dict[str, Any]]:
        """The episodes as canonical JSON objects (for inspection; built on each call)."""
        feats = self.features.astype(np.float64).tolist()
        acts = self.actions.tolist()
        rews = self.rewards.tolist()
        sts = self.states.tolist() if self.states is not None else None
        props = self.propensities.tolist() if self.propensities is not None else None
        out = []
        for e in range(self.n_episodes):
            steps = []
            for i in range(int(self.episode_starts[e]), int(self.episode_starts[e + 1])):
                s: Dict[str, Any] = {"features": feats[i]}
                if sts is not None and sts[i] != NONE:
                    s["state"] = sts[i]
                if acts[i] != NONE:
                    s["action"] = acts[i]
                s["reward"] = rews[i]
                if props is not None and props[i] == props[i]:
                    s["propensity"] = props[i]
                steps.append(s)
            out.append({"id": int(self.episode_ids[e]), "end": "terminated" if self.terminated[e] else "truncated",
                        "steps": steps})
        return out

    # --- JSON -----------------------------------------------------------------------------

    def _header(self) -> Dict[str, Any]:
        h: Dict[str, Any] = {
            "schema_version": SCHEMA_VERSION,
            "feature_dim": int(self.feature_dim),
            "n_actions": int(self.n_actions),
            "gamma": float(self.gamma),
        }
        if self.n_states is not None:
            h["n_states"] = int(self.n_states)
        if self.feature_names:
            h["feature_names"] = list(self.feature_names)
        return h

    def to_json_bytes(self) -> bytes:
        """Compact canonical JSON, as uploaded. Features are written with 9 significant
        digits, which read back as float32 give exactly the stored values; rewards in their
        shortest exact form."""
        head = json.dumps(self._header(), separators=(",", ":"))[:-1]
        out = [head.encode(), b',"episodes":[']
        feat_fmt = '{"features":[' + ",".join(["%.9g"] * self.feature_dim) + "]"
        # One format per step, by which optional fields it has: (state?, action?, propensity?).
        templates = {
            (st, ac, pr): feat_fmt + (',"state":%d' if st else "") + (',"action":%d' if ac else "")
            + ',"reward":%r' + (',"propensity":%r' if pr else "") + "}"
            for st in (False, True) for ac in (False, True) for pr in (False, True)
        }
        starts = set(self.episode_starts[:-1].tolist())
        headers = [
            ("]}," if e else "") + f'{{"id":{i},"end":"{"terminated" if t else "truncated"}","steps":['
            for e, (i, t) in enumerate(zip(self.episode_ids.tolist(), self.terminated.tolist()))
        ]
        e = 0
        for lo in range(0, self.n_steps, _CHUNK):
            hi = min(lo + _CHUNK, self.n_steps)
            feats = self.features[lo:hi].astype(np.float64).tolist()
            acts = self.actions[lo:hi].tolist()
            rews = self.rewards[lo:hi].tolist()
            sts = self.states[lo:hi].tolist() if self.states is not None else [NONE] * (hi - lo)
            props = self.propensities[lo:hi].tolist() if self.propensities is not None else [None] * (hi - lo)
            parts: List[str] = []
            for k in range(hi - lo):
                if lo + k in starts:  # episodes are never empty
                    parts.append(headers[e])
                    e += 1
                else:
                    parts.append(",")
                a, st, p = acts[k], sts[k], props[k]
                has_p = p is not None and p == p
                extra = tuple(v for v in (st, a) if v != NONE)
                tail = (rews[k], p) if has_p else (rews[k],)
                parts.append(templates[(st != NONE, a != NONE, has_p)] % (*feats[k], *extra, *tail))
            out.append("".join(parts).encode())
        out.append(b"]}]}")
        return b"".join(out)

    @classmethod
    def from_json_bytes(cls, raw: bytes) -> "Dataset":
        """Parses canonical JSON (e.g. a dataset downloaded from the coordinator)."""
        try:
            data = json.loads(raw)
        except ValueError as e:
            raise DataError(f"not JSON: {e}") from None
        return cls.from_canonical(data)

    @classmethod
    def from_canonical(cls, data: Dict[str, Any]) -> "Dataset":
        """From the canonical JSON object (a dict)."""
        if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
            raise DataError(f"not a canonical dataset (schema_version {SCHEMA_VERSION} expected)", "schema_version")
        try:
            episodes = data["episodes"]
            steps = [s for ep in episodes for s in ep["steps"]]
            lengths = [len(ep["steps"]) for ep in episodes]
            n_states = data.get("n_states")
            return cls._assemble(
                features=np.array([s["features"] for s in steps], dtype=np.float64).reshape(len(steps), data["feature_dim"]),
                actions=np.array([s.get("action", NONE) for s in steps], dtype=np.int64),
                rewards=np.array([s["reward"] for s in steps], dtype=np.float64),
                states=np.array([s.get("state", NONE) for s in steps], dtype=np.int64) if n_states is not None else None,
                propensities=(np.array([s.get("propensity", np.nan) for s in steps], dtype=np.float64)
                              if any("propensity" in s for s in steps) else None),
                feature_names=list(data.get("feature_names", [])),
                episode_ids=np.array([ep["id"] for ep in episodes], dtype=np.int64),
                episode_starts=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                ends=[ep["end"] for ep in episodes],
                gamma=data["gamma"],
                n_actions=data["n_actions"],
                n_states=n_states,
                where=lambda i, col: f"step {i}, {col}",
            )
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"not a canonical dataset: {e}") from None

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
        step: Optional[str] = NATIVE,
        state: Optional[str] = NATIVE,
        end: Optional[str] = NATIVE,
        propensity: Optional[str] = NATIVE,
        n_states: Optional[int] = None,
        feature_names: Union[None, bool, Sequence[str]] = None,
        exit_after_terminal: bool = True,
    ) -> "Dataset":
        """One row per step; the mapping names the columns, every other column is ignored
        (the rules of ``opesel dataset upload`` with a column mapping, so a DataFrame and its
        CSV give the same dataset).

        - ``episode``: episode id column (non-negative integers are kept as ids; any other
          values are numbered 0, 1, … in order of first appearance); episodes are kept in
          order of their first row;
        The optional roles (``step``, ``state``, ``end``, ``propensity``) use the column of
        their own name when there is one, unless given another column or None.

        - ``step``: optional step index within the episode (any increasing numbers: an
          export's ``bloc`` may start at 1); when given, rows are ordered by it; otherwise
          the DataFrame's row order is the time order and each episode's rows must be
          contiguous;
        - ``action``: integer action; missing (NaN/None) only on an episode's last row, which
          is then its final observation;
        - ``reward``: the step's reward;
        - ``features``: a list of columns, or a prefix (``"x_"`` takes every column starting
          with it, in DataFrame order); default: the columns ``f0, f1, …`` in numeric order;
        - ``state``: optional discrete state index (tabular studies need it);
        - ``end``: optional column with ``terminated``/``truncated`` or a done flag
          (1/true ends the episode as terminated; 0/false or empty says nothing) on an
          episode's last row; default: ``terminated`` if the last row has no action, else
          ``truncated``. With ``exit_after_terminal`` (the default), an episode that ends
          terminated on a row with an action gets an action-less exit step after it (reward
          0, the last features and state repeated, never bootstrapped from), so its last
          reward is a transition into a terminal state;
        - ``propensity``: optional logged behaviour probability of the step's action, in
          (0, 1] (empty on steps without one; studies with ``behavior="logged"`` need it on
          every step with an action);
        - ``n_actions`` / ``n_states``: default one more than the largest value seen;
        - ``feature_names``: the names the dataset carries for its features (reports show
          them): by default the feature columns' names unless they are opesel's unnamed
          ``f0, f1, …``; True always keeps them, False never, or give a list.

        Missing values are refused with the row (the DataFrame's index label) and column.
        """
        import pandas as pd

        columns = list(df.columns)
        # The optional roles default to their native column when the frame has one.
        step, state, end, propensity = (
            (name if name in columns else None) if col is NATIVE else col
            for name, col in (("step", step), ("state", state), ("end", end), ("propensity", propensity))
        )
        for role, col in (("episode", episode), ("action", action), ("reward", reward)):
            if col not in columns:
                raise DataError(f"no column {col!r} for the {role} (columns: {columns[:20]})", role)
        for role, col in (("step", step), ("state", state), ("end", end), ("propensity", propensity)):
            if col is not None and col not in columns:
                raise DataError(f"no column {col!r} for the {role}", role)
        feature_cols = _feature_columns(columns, features)
        labels = df.index

        def at(col: str, order=None) -> Callable[[int], str]:
            return lambda i: f"row {labels[int(order[i]) if order is not None else i]!r}, column {col!r}"

        codes, uniques = pd.factorize(df[episode], sort=False)
        if (codes < 0).any():
            raise DataError("episode is missing", at(episode)(int(np.argmax(codes < 0))))
        if step is not None:
            steps = _int_column(df[step], at(step), allow_missing=False)
            order = np.lexsort((steps, codes))
        else:
            order = np.argsort(codes, kind="stable")
            moved = order != np.arange(len(order))
            if moved.any():
                i = int(order[int(np.argmax(moved))])
                raise DataError(
                    f"the rows of episode {df[episode].iloc[i]!r} are not contiguous (give step= to order them)",
                    at(episode)(i),
                )
        codes = codes[order]
        starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]]) if len(codes) else np.zeros(0, np.int64)
        episode_starts = np.r_[starts, len(codes)].astype(np.int64)
        if step is not None:
            steps = steps[order]
            first_of_episode = np.zeros(len(codes), bool)
            first_of_episode[starts] = True
            repeated = ~first_of_episode & (np.r_[-1, steps[:-1]] == steps)
            if repeated.any():
                i = int(np.argmax(repeated))
                raise DataError(f"step {steps[i]} appears twice in its episode", at(step, order)(i))
        x = _numeric(df, feature_cols, "feature")[order]
        bad = ~np.isfinite(x)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise DataError("feature is missing or not finite", at(feature_cols[c], order)(r))
        rewards = _numeric(df, [reward], "reward")[order, 0]
        acts = _int_column(df[action].iloc[order], at(action, order), allow_missing=True)
        states = _int_column(df[state].iloc[order], at(state, order), allow_missing=True) if state is not None else None
        ends = df[end].iloc[order].tolist() if end is not None else None
        props = _numeric(df, [propensity], "propensity")[order, 0] if propensity is not None else None
        ids = _episode_ids(uniques)
        if feature_names is None:
            unnamed = all(isinstance(c, str) and c == f"f{k}" for k, c in enumerate(feature_cols))
            names = [] if unnamed else [str(c) for c in feature_cols]
        elif feature_names is True:
            names = [str(c) for c in feature_cols]
        elif feature_names is False:
            names = []
        else:
            names = list(feature_names)
        col_of = {"action": action, "reward": reward, "state": state or "state", "end": end or "end",
                  "propensity": propensity or "propensity"}
        return cls._assemble(
            features=x,
            actions=acts,
            rewards=rewards,
            states=states,
            episode_ids=ids,
            episode_starts=episode_starts,
            ends=ends,
            gamma=gamma,
            n_actions=n_actions,
            n_states=n_states,
            where=lambda i, col: at(col_of.get(col, col), order)(i),
            propensities=props,
            feature_names=names,
            exit_after_terminal=exit_after_terminal,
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
        propensities=None,
        feature_names: Optional[Sequence[str]] = None,
    ) -> "Dataset":
        """The d3rlpy ``MDPDataset`` / Minari flat layout (as ``opesel dataset upload
        x.npz`` reads it): N transitions in time order, ``observations`` (N, d), discrete
        ``actions`` (N,), ``rewards`` (N,), and the flags ``terminals`` / ``timeouts`` (N,)
        marking each episode's last transition; optionally ``states`` (N,) and the logged
        behaviour probabilities ``propensities`` (N,) (NaN where none was logged).

        A transition flagged terminal ends its episode as ``terminated`` and gets an
        action-less exit step after it (see :meth:`from_dataframe`), so the last action's
        reward is a transition into a terminal state, as in d3rlpy. A timeout (or the end of
        the arrays) ends it as ``truncated``; its last transition has no recorded successor.
        """
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim == 1:
            obs = obs[:, None]
        if obs.ndim != 2:
            raise DataError(f"observations must have shape (N, d), got {obs.shape}", "observations")
        n = obs.shape[0]
        if n == 0:
            raise DataError("no transitions", "observations")

        def flat(a, name):
            a = np.asarray(a)
            if a.ndim == 2 and a.shape[1] == 1:
                a = a[:, 0]
            if a.shape != (n,):
                raise DataError(f"{name} must have shape ({n},), got {a.shape}", name)
            return a

        bad = ~np.isfinite(obs).all(axis=1)
        if bad.any():
            raise DataError("observation is not finite", f"observations[{int(np.argmax(bad))}]")
        term = flat(terminals, "terminals").astype(bool) if terminals is not None else np.zeros(n, bool)
        tout = flat(timeouts, "timeouts").astype(bool) if timeouts is not None else np.zeros(n, bool)
        last = np.flatnonzero(term | tout)
        if len(last) == 0 or last[-1] != n - 1:
            last = np.append(last, n - 1)
        names = {"action": "actions", "reward": "rewards", "state": "states", "end": "terminals",
                 "propensity": "propensities"}
        return cls._assemble(
            features=obs,
            actions=_int_array(flat(actions, "actions"), "actions"),
            rewards=flat(rewards, "rewards").astype(np.float64),
            states=_int_array(flat(states, "states"), "states") if states is not None else None,
            episode_ids=np.arange(len(last), dtype=np.int64),
            episode_starts=np.r_[0, last + 1].astype(np.int64),
            ends=["terminated" if t else "truncated" for t in term[last].tolist()],
            gamma=gamma,
            n_actions=n_actions,
            n_states=n_states,
            where=lambda i, col: f"{names.get(col, col)}[{i}]",
            propensities=flat(propensities, "propensities").astype(np.float64) if propensities is not None else None,
            feature_names=list(feature_names or []),
            exit_after_terminal=True,
        )

    @classmethod
    def from_file(cls, path: Union[str, Path], **options) -> "Dataset":
        """By extension: ``.json`` (canonical), ``.csv`` (one row per step,
        read with pandas; ``options`` are those of :meth:`from_dataframe`, whose defaults are
        opesel's CSV columns ``episode, step, action, reward, f0…, state, end, propensity``),
        ``.npz`` (the arrays of :meth:`from_arrays`: ``observations, actions, rewards,
        terminals, timeouts`` and optionally ``states``, ``propensities``)."""
        p = Path(path)
        ext = p.suffix.lower()
        if ext == ".json":
            return cls.from_json_bytes(p.read_bytes())
        if ext == ".csv":
            import pandas as pd

            return cls.from_dataframe(pd.read_csv(p), **options)
        if ext == ".npz":
            with np.load(p, allow_pickle=False) as z:
                names = set(z.files)
                missing = {"observations", "actions", "rewards"} - names
                if missing:
                    raise DataError(f"{p.name} lacks the arrays {sorted(missing)}", str(p))
                arrays = {k: z[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "states",
                                            "propensities")
                          if k in names}
            return cls.from_arrays(**arrays, **options)
        raise DataError(f"{p.name}: unknown extension {ext!r} (json, csv or npz)", str(p))

    def to_dataframe(self):
        """One row per step: ``episode, step, action, reward, f0…, state, end, propensity``
        (opesel's CSV columns; the features under their names when the dataset has them;
        ``action`` and ``state`` are nullable integers, ``end`` is set on each episode's last
        row, ``propensity`` is NaN where none was logged)."""
        import pandas as pd

        lengths = np.diff(self.episode_starts)
        n = self.n_steps
        step = np.arange(n) - np.repeat(self.episode_starts[:-1], lengths)
        cols: Dict[str, Any] = {
            "episode": np.repeat(self.episode_ids, lengths),
            "step": step,
            "action": pd.array(np.where(self.actions == NONE, 0, self.actions), dtype="Int64"),
            "reward": self.rewards,
        }
        cols["action"][self.actions == NONE] = pd.NA
        names = self.feature_names or [f"f{k}" for k in range(self.feature_dim)]
        for k, name in enumerate(names):
            cols[name] = self.features[:, k]
        if self.states is not None:
            s = pd.array(np.where(self.states == NONE, 0, self.states), dtype="Int64")
            s[self.states == NONE] = pd.NA
            cols["state"] = s
        end = np.full(n, None, dtype=object)
        end[self.episode_starts[1:] - 1] = np.where(self.terminated, "terminated", "truncated")
        cols["end"] = end
        if self.propensities is not None:
            cols["propensity"] = self.propensities
        return pd.DataFrame(cols)

    # --- the one place that checks a dataset ------------------------------------------------

    @classmethod
    def _assemble(
        cls,
        *,
        features: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        states: Optional[np.ndarray],
        episode_ids: np.ndarray,
        episode_starts: np.ndarray,
        ends: Optional[list],
        gamma: float,
        n_actions: Optional[int],
        n_states: Optional[int],
        where: Callable[[int, str], str],
        propensities: Optional[np.ndarray] = None,
        feature_names: Sequence[str] = (),
        exit_after_terminal: bool = False,
    ) -> "Dataset":
        """Checks the invariants of the canonical format (the coordinator checks them again)
        and builds the dataset; ``where(row, column)`` names a row for an error. With
        ``exit_after_terminal``, a terminated episode whose last row has an action gets an
        action-less exit step (reward 0, features and state repeated) appended."""
        n = len(rewards)
        if n == 0:
            raise DataError("no rows", "episodes")
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 <= gamma <= 1.0:
            raise DataError(f"gamma must be in [0, 1], got {gamma!r}", "gamma")
        if features.ndim != 2 or features.shape[1] == 0:
            raise DataError("no feature columns", "features")
        f32 = features.astype(np.float32)
        overflow = ~np.isfinite(f32).all(axis=1)
        if overflow.any():
            raise DataError("feature overflows float32", where(int(np.argmax(overflow)), "features"))
        lengths = np.diff(episode_starts)
        if len(lengths) == 0 or (lengths <= 0).any():
            raise DataError("every episode needs at least one step", "episodes")
        last_rows = episode_starts[1:] - 1
        is_last = np.zeros(n, bool)
        is_last[last_rows] = True
        acted = actions != NONE
        if n_actions is None:
            n_actions = int(actions[acted].max()) + 1 if acted.any() else 1
        if (~acted & ~is_last).any():
            i = int(np.argmax(~acted & ~is_last))
            raise DataError("action is missing (only an episode's last row may have none)", where(i, "action"))
        high = acted & (actions >= n_actions)
        if high.any():
            i = int(np.argmax(high))
            raise DataError(f"action {actions[i]} is not below n_actions = {n_actions}", where(i, "action"))
        if states is not None:
            has = states != NONE
            if n_states is None:
                n_states = int(states[has].max()) + 1 if has.any() else None
            if n_states is not None:
                high = has & (states >= n_states)
                if high.any():
                    i = int(np.argmax(high))
                    raise DataError(f"state {states[i]} is not below n_states = {n_states}", where(i, "state"))
            if n_states is None:
                states = None
        if ends is None:
            terminated = ~acted[last_rows]
        else:
            ends_arr = np.array([_end_text(v) for v in ends], dtype=object)
            if len(ends_arr) == n:
                inner = (ends_arr != "") & ~is_last
                if inner.any():
                    i = int(np.argmax(inner))
                    raise DataError("end is only allowed on an episode's last row", where(i, "end"))
                ends_arr = ends_arr[last_rows]
            terminated = np.empty(len(last_rows), bool)
            for e, v in enumerate(ends_arr.tolist()):
                if v == "":
                    terminated[e] = not acted[last_rows[e]]
                elif v in ("terminated", "truncated"):
                    terminated[e] = v == "terminated"
                else:
                    raise DataError(
                        f"end must be 'terminated', 'truncated' or a done flag (1/0, true/false), got {v!r}",
                        where(int(last_rows[e]), "end"),
                    )
        exit_reward = ~terminated & ~acted[last_rows] & (rewards[last_rows] != 0.0)
        if exit_reward.any():
            i = int(last_rows[int(np.argmax(exit_reward))])
            raise DataError("the final observation of a truncated episode must have reward 0", where(i, "reward"))
        if len(np.unique(episode_ids)) != len(episode_ids):
            raise DataError("episode ids repeat", "episode")
        if propensities is not None:
            logged = ~np.isnan(propensities)
            if (logged & ~acted).any():
                i = int(np.argmax(logged & ~acted))
                raise DataError("a step without an action cannot have a propensity", where(i, "propensity"))
            bad = logged & ~((propensities > 0.0) & (propensities <= 1.0))
            if bad.any():
                i = int(np.argmax(bad))
                raise DataError(f"propensity {propensities[i]!r} is not in (0, 1]", where(i, "propensity"))
            if not logged.any():
                propensities = None
        names = [str(n) for n in feature_names]
        if names:
            if len(names) != f32.shape[1]:
                raise DataError(f"{len(names)} names for feature_dim = {f32.shape[1]} features", "feature_names")
            if any(not n for n in names) or len(set(names)) != len(names):
                raise DataError("feature names must be non-empty and distinct", "feature_names")
        if exit_after_terminal:
            need = np.asarray(terminated, bool) & acted[last_rows]
            if need.any():
                after = last_rows[need]
                src = np.insert(np.arange(n), after + 1, after)
                is_exit = np.zeros(len(src), bool)
                is_exit[after + 1 + np.arange(len(after))] = True
                f32, actions, rewards = f32[src], actions[src], rewards[src]
                actions[is_exit] = NONE
                rewards[is_exit] = 0.0
                if states is not None:
                    states = states[src]
                if propensities is not None:
                    propensities = propensities[src]
                    propensities[is_exit] = np.nan
                episode_starts = episode_starts.copy()
                episode_starts[1:] += np.cumsum(need)
        return cls(
            feature_dim=int(f32.shape[1]),
            n_actions=int(n_actions),
            gamma=float(gamma),
            n_states=int(n_states) if n_states is not None else None,
            features=f32,
            actions=actions.astype(np.int64),
            rewards=rewards.astype(np.float64),
            states=states.astype(np.int64) if states is not None else None,
            episode_ids=episode_ids.astype(np.int64),
            episode_starts=episode_starts.astype(np.int64),
            terminated=np.asarray(terminated, bool),
            propensities=propensities,
            feature_names=names,
        )


def _end_text(v) -> str:
    """An end cell as ``terminated``, ``truncated`` or "" (nothing said); done flags mapped."""
    if _missing(v):
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "terminated" if v else ""
    if isinstance(v, (int, float, np.integer, np.floating)) and v in (0, 1):
        return "terminated" if v == 1 else ""
    text = str(v)
    if text in ("1", "true", "True", "TRUE"):
        return "terminated"
    if text in ("0", "false", "False", "FALSE"):
        return ""
    return text


def _missing(v) -> bool:
    """None, NaN, or pandas' NA/NaT."""
    if v is None or type(v).__name__ in ("NAType", "NaTType"):
        return True
    return isinstance(v, float) and v != v


def _int_column(series, where: Callable[[int], str], allow_missing: bool) -> np.ndarray:
    """Non-negative integers from a column (:data:`NONE` where missing, when allowed)."""
    import pandas as pd

    missing = series.isna().to_numpy()
    values = pd.to_numeric(series, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    not_numeric = np.isnan(values) & ~missing
    if not_numeric.any():
        i = int(np.argmax(not_numeric))
        raise DataError(f"must be a non-negative integer, got {series.iloc[i]!r}", where(i))
    if missing.any() and not allow_missing:
        raise DataError("is missing", where(int(np.argmax(missing))))
    ok = missing | ((values >= 0) & (values == np.round(values)) & (values < 2**53))
    if not ok.all():
        i = int(np.argmax(~ok))
        raise DataError(f"must be a non-negative integer, got {series.iloc[i]!r}", where(i))
    out = np.where(missing, NONE, np.nan_to_num(values)).astype(np.int64)
    return out


def _int_array(a: np.ndarray, name: str) -> np.ndarray:
    """Non-negative integers from an array (integer-valued floats accepted)."""
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a) | (a != np.round(a))
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"must be integers (discrete values), got {a[i]!r}", f"{name}[{i}]")
    elif a.dtype.kind not in "iub":
        raise DataError(f"must be integers, got dtype {a.dtype}", name)
    a = a.astype(np.int64)
    if (a < 0).any():
        i = int(np.argmax(a < 0))
        raise DataError(f"{a[i]} is negative", f"{name}[{i}]")
    return a


def _episode_ids(uniques) -> np.ndarray:
    """Non-negative integer ids are kept (also when pandas made the column float); any other
    ids are numbered in order of first appearance."""
    vals = list(uniques)
    if all(
        isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and float(v).is_integer() and v >= 0
        for v in vals
    ):
        return np.array([int(v) for v in vals], dtype=np.int64)
    return np.arange(len(vals), dtype=np.int64)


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
        numbered = sorted((int(m.group(1)), c) for c in columns if isinstance(c, str) and (m := _FEATURE_COLUMN.match(c)))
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
