"""The coordinator's REST API as one class, :class:`Client`.

Every method is one request (``watch`` polls one) and returns a dataclass of
:mod:`opesel.models`; every failure raises an :class:`~opesel.errors.OpeselError`: the
coordinator's refusals as :class:`~opesel.errors.ApiError` subclasses carrying its JSON error
(``code``, ``message``, ``field``), an unreachable coordinator as
:class:`~opesel.errors.CoordinatorUnreachable`, a body that does not parse as the protocol says
as :class:`~opesel.errors.DecodeError`.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Union

import requests

from . import _wire
from .datasets import Dataset
from .errors import CoordinatorUnreachable, DecodeError, OpeselError, error_class
from .models import (
    ArtifactInfo,
    ConstantBehavior,
    DatasetInfo,
    EpsilonGreedyBehavior,
    SimBehavior,
    SimulateRequest,
    Simulation,
    StudyList,
    StudyReport,
    StudySpec,
    StudyStatus,
    StudySummary,
    UniformBehavior,
    UploadedPolicies,
    UploadedPolicy,
)
from .policies import Policy
from . import presets as _presets


@dataclass
class Exchange:
    """One request and its answer, handed to ``Client(on_exchange=…)`` (the drift test
    checks each against ``/openapi.json``)."""

    method: str
    #: The path template of the route, e.g. ``/v1/studies/{id}``.
    route: str
    request_json: Any
    status: int
    response_json: Any


#: Every route the client calls: (method, path template, request, response), where a request or
#: response is the dataclass it is sent or parsed as, ``"bytes"`` for raw bodies, ``"Dataset"``
#: for canonical dataset JSON, ``"Health"`` / ``"OpenApiDocument"`` for the plain documents, or
#: None. The drift test compares this table with ``/openapi.json``.
ROUTES = [
    ("post", "/v1/datasets", "Dataset", DatasetInfo),
    ("post", "/v1/datasets/simulate", SimulateRequest, DatasetInfo),
    ("get", "/v1/datasets/{id}", None, DatasetInfo),
    ("get", "/v1/simulations/{id}", None, Simulation),
    ("put", "/v1/artifacts/{sha256}", "bytes", ArtifactInfo),
    ("get", "/v1/artifacts/{sha256}", None, "bytes"),
    ("post", "/v1/studies", StudySpec, StudyStatus),
    ("get", "/v1/studies", None, StudyList),
    ("get", "/v1/studies/{id}", None, StudyStatus),
    ("get", "/v1/studies/{id}/report", None, StudyReport),
    ("post", "/v1/studies/{id}/cancel", None, StudyStatus),
    ("get", "/readyz", None, "Health"),
    ("get", "/openapi.json", None, "OpenApiDocument"),
]


def _behavior(b: Union[str, SimBehavior]) -> SimBehavior:
    if not isinstance(b, str):
        return b
    if b == "uniform":
        return UniformBehavior()
    if b.startswith("epsilon-greedy:"):
        return EpsilonGreedyBehavior(epsilon=float(b.split(":", 1)[1]))
    if b.startswith("constant:"):
        return ConstantBehavior(action=int(b.split(":", 1)[1]))
    raise ValueError(f"behavior {b!r}: expected uniform, epsilon-greedy:EPS or constant:A")


class Client:
    """A connection to one coordinator.

    ``url`` and ``token`` default to ``$OPESEL_COORDINATOR`` and ``$OPESEL_TOKEN`` (as the
    CLI's). ``timeout`` is per request, in seconds.
    """

    def __init__(
        self,
        url: Optional[str] = None,
        token: Optional[str] = None,
        *,
        timeout: float = 60.0,
        on_exchange: Optional[Callable[[Exchange], None]] = None,
    ):
        url = url or os.environ.get("OPESEL_COORDINATOR") or "http://127.0.0.1:8080"
        token = token if token is not None else os.environ.get("OPESEL_TOKEN")
        if not token:
            raise ValueError("no token: pass token= or set OPESEL_TOKEN")
        if not url.startswith(("http://", "https://")):
            raise ValueError(f"url {url!r} is not a URL like http://127.0.0.1:8080")
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.on_exchange = on_exchange
        self._http = requests.Session()
        self._http.headers["Authorization"] = f"Bearer {token}"

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    # --- transport ------------------------------------------------------------------------

    def _request(
        self,
        method: str,
        route: str,
        params: Optional[Dict[str, str]] = None,
        *,
        json_body: Any = None,
        data: Optional[bytes] = None,
        content_type: Optional[str] = None,
        query: Optional[Dict[str, Any]] = None,
        raw: bool = False,
    ) -> Any:
        path = route.format(**(params or {}))
        headers = {}
        body = data
        if json_body is not None:
            body = json.dumps(json_body, allow_nan=False).encode()
            headers["Content-Type"] = "application/json"
        elif content_type:
            headers["Content-Type"] = content_type
        try:
            resp = self._http.request(
                method, self.url + path, data=body, headers=headers, params=query, timeout=self.timeout
            )
        except requests.RequestException as e:
            raise CoordinatorUnreachable(self.url, _root_cause(e)) from None
        parsed: Any = None
        if not raw or resp.status_code >= 400:
            try:
                parsed = resp.json()
            except ValueError:
                parsed = None
        if self.on_exchange is not None:
            self.on_exchange(Exchange(method.lower(), route, json_body, resp.status_code, parsed))
        if resp.status_code >= 400:
            err = parsed.get("error") if isinstance(parsed, dict) else None
            cls = error_class(resp.status_code)
            if isinstance(err, dict) and isinstance(err.get("code"), str):
                raise cls(
                    resp.status_code,
                    err["code"],
                    str(err.get("message", "")),
                    err.get("field"),
                    resp.headers.get("x-request-id"),
                )
            raise cls(resp.status_code, resp.reason or "error", resp.text[:200], None, resp.headers.get("x-request-id"))
        if raw:
            return resp.content
        if parsed is None:
            raise DecodeError(f"{method} {path}: the answer is not JSON")
        return parsed

    def _get(self, cls, route, params=None, **kw):
        return _wire.decode(cls, self._request("GET", route, params, **kw))

    # --- health ---------------------------------------------------------------------------

    def health(self) -> bool:
        """True when the coordinator answers ``/readyz`` with ready."""
        try:
            return self._request("GET", "/readyz").get("status") == "ready"
        except OpeselError:
            return False

    def openapi(self) -> Dict[str, Any]:
        """The coordinator's OpenAPI document."""
        return self._request("GET", "/openapi.json")

    # --- datasets -------------------------------------------------------------------------

    def upload_dataset(self, dataset: Union[Dataset, Dict[str, Any], bytes]) -> DatasetInfo:
        """Uploads a dataset (a :class:`Dataset`, or canonical JSON as a dict or bytes, sent
        as given: the coordinator validates it); uploads are idempotent (``created`` is False
        when it was stored already)."""
        if isinstance(dataset, Dataset):
            body = dataset.to_json_bytes()
        elif isinstance(dataset, dict):
            body = json.dumps(dataset, separators=(",", ":"), allow_nan=False).encode()
        elif isinstance(dataset, (bytes, bytearray)):
            body = bytes(dataset)
        else:
            raise TypeError("upload_dataset takes a Dataset, a canonical dict or JSON bytes; build one with Dataset.from_dataframe/from_arrays/from_file")
        raw = self._request("POST", "/v1/datasets", data=body, content_type="application/json")
        return _wire.decode(DatasetInfo, raw)

    def upload_dataframe(self, df, **mapping) -> DatasetInfo:
        """``upload_dataset(Dataset.from_dataframe(df, **mapping))``."""
        return self.upload_dataset(Dataset.from_dataframe(df, **mapping))

    def upload_arrays(self, **arrays) -> DatasetInfo:
        """``upload_dataset(Dataset.from_arrays(**arrays))`` (d3rlpy/Minari layout)."""
        return self.upload_dataset(Dataset.from_arrays(**arrays))

    def upload_file(self, path, **options) -> DatasetInfo:
        """``upload_dataset(Dataset.from_file(path, **options))``."""
        return self.upload_dataset(Dataset.from_file(path, **options))

    def simulate_dataset(
        self,
        episodes: int,
        seed: int,
        *,
        behavior: Union[str, SimBehavior] = "uniform",
        skip: int = 0,
        convention: str = "native",
        timeout: Optional[float] = None,
        interval: float = 0.5,
    ) -> DatasetInfo:
        """Episodes of the built-in sepsis simulator (``behavior``: ``uniform``,
        ``epsilon-greedy:EPS``, ``constant:A`` or a behaviour dataclass); a large simulation runs
        on a worker and is waited for (see ``simulate``)."""
        req = SimulateRequest(behavior=_behavior(behavior), episodes=episodes, seed=seed, skip=skip, convention=convention)
        return self.simulate(req, timeout=timeout, interval=interval)

    def simulate(
        self, request: SimulateRequest, *, timeout: Optional[float] = None, interval: float = 0.5
    ) -> DatasetInfo:
        """``POST /v1/datasets/simulate`` with a prepared request. A small simulation is answered
        with its dataset at once; a larger one runs as a job on a worker (202), which this waits
        for (``wait_simulation``) and returns the dataset of."""
        raw = self._request("POST", "/v1/datasets/simulate", json_body=_wire.encode(request))
        if isinstance(raw, dict) and "state" in raw:
            return self.wait_simulation(_wire.decode(Simulation, raw), timeout=timeout, interval=interval)
        return _wire.decode(DatasetInfo, raw)

    def simulation(self, simulation_id: str) -> Simulation:
        """A simulation run as a job (``GET /v1/simulations/{id}``)."""
        return self._get(Simulation, "/v1/simulations/{id}", {"id": simulation_id})

    def wait_simulation(
        self, simulation: Simulation, *, timeout: Optional[float] = None, interval: float = 0.5
    ) -> DatasetInfo:
        """Reads a simulation until it is done and returns its dataset; raises OpeselError when
        it failed (with the reason) and TimeoutError after ``timeout`` seconds."""
        start = time.monotonic()
        while True:
            if simulation.state == "done" and simulation.dataset is not None:
                return simulation.dataset
            if simulation.state == "failed":
                raise OpeselError(f"simulation {simulation.id} failed: {simulation.error}")
            if timeout is not None and time.monotonic() - start >= timeout:
                raise TimeoutError(f"simulation {simulation.id} still {simulation.state} after {timeout} s")
            time.sleep(interval)
            simulation = self.simulation(simulation.id)

    def dataset(self, dataset_id: str) -> DatasetInfo:
        """A stored dataset's summary."""
        return self._get(DatasetInfo, "/v1/datasets/{id}", {"id": dataset_id})

    def download_dataset(self, dataset_id: str) -> Dataset:
        """A stored dataset's canonical content (its id is also its artifact hash)."""
        return Dataset.from_json_bytes(self.artifact(dataset_id))

    # --- policies and artifacts -----------------------------------------------------------

    def upload_artifact(self, data: bytes) -> ArtifactInfo:
        """Stores bytes under their SHA-256 (verified by the coordinator)."""
        sha = hashlib.sha256(data).hexdigest()
        raw = self._request("PUT", "/v1/artifacts/{sha256}", {"sha256": sha}, data=bytes(data), content_type="application/octet-stream")
        return _wire.decode(ArtifactInfo, raw)

    def upload_policy(self, policy: Union[Policy, bytes]) -> str:
        """Uploads a candidate policy; returns its artifact hash for a study spec."""
        data = policy.data if isinstance(policy, Policy) else bytes(policy)
        return self.upload_artifact(data).sha256

    def upload_policies(self, policies: Dict[str, Union[Policy, bytes]]) -> UploadedPolicies:
        """Uploads named policies (in the dict's order) and returns the spec's ``candidates``."""
        return UploadedPolicies(policies=[UploadedPolicy(name=n, policy=self.upload_policy(p)) for n, p in policies.items()])

    def artifact(self, sha256: str) -> bytes:
        """An artifact's bytes."""
        return self._request("GET", "/v1/artifacts/{sha256}", {"sha256": sha256}, raw=True)

    # --- studies --------------------------------------------------------------------------

    def submit(
        self,
        spec: Union[StudySpec, Dict[str, Any], None] = None,
        preset: Optional[str] = None,
        *,
        run: int = 0,
    ) -> str:
        """Submits a study and returns its id: a ``spec`` (a :class:`StudySpec` or the same as
        a dict), or a built-in ``preset`` as the CLI's ``--preset`` (``sepsis-paper``,
        ``sepsis-demo``, ``sepsis-demo-tabular``; its datasets, replication ``run``, are
        simulated on the coordinator first)."""
        return self.submit_study(spec, preset, run=run).id

    def submit_study(self, spec=None, preset=None, *, run: int = 0) -> StudyStatus:
        """As :meth:`submit`, returning the new study's whole status."""
        if (spec is None) == (preset is None):
            raise ValueError("give exactly one of spec= and preset=")
        if preset is not None:
            spec = _presets.spec(self, preset, run)
        body = _wire.encode(spec) if isinstance(spec, StudySpec) else spec
        if not isinstance(body, dict):
            raise TypeError("spec must be a StudySpec or a dict")
        return _wire.decode(StudyStatus, self._request("POST", "/v1/studies", json_body=body))

    def study(self, study_id: str) -> StudyStatus:
        """A study's status and progress."""
        return self._get(StudyStatus, "/v1/studies/{id}", {"id": study_id})

    def studies(self, limit: int = 100) -> List[StudySummary]:
        """The newest studies, newest first."""
        return self._get(StudyList, "/v1/studies", query={"limit": limit}).studies

    def cancel(self, study_id: str) -> StudyStatus:
        """Cancels a study's unfinished jobs."""
        return _wire.decode(StudyStatus, self._request("POST", "/v1/studies/{id}/cancel", {"id": study_id}))

    def study_report(self, study_id: str) -> StudyReport:
        """The report as a dataclass (available at any time; fills in as jobs complete)."""
        return self._get(StudyReport, "/v1/studies/{id}/report", {"id": study_id})

    def report(self, study_id: str):
        """The report as a pandas DataFrame, one row per candidate (see
        :func:`opesel.report.to_frame`); ``df.attrs["report"]`` is the whole
        :class:`StudyReport` and ``df.attrs["study"]`` the study's :class:`StudyStatus`."""
        from .report import to_frame

        status = self.study(study_id)
        return to_frame(self.study_report(study_id), status)

    def watch(
        self,
        study_id: str,
        *,
        timeout: Optional[float] = None,
        interval: float = 0.5,
        progress: bool = True,
        file=None,
    ) -> StudyStatus:
        """Follows a study until it leaves ``running`` and returns its last status, drawing a
        tqdm progress bar per stage (jobs finished / planned) when tqdm is installed and
        ``progress`` is true (otherwise one line per change). Raises TimeoutError after
        ``timeout`` seconds."""
        from .progress import StageBars

        start = time.monotonic()
        bars = StageBars(enabled=progress, file=file if file is not None else sys.stderr)
        try:
            while True:
                status = self.study(study_id)
                bars.update(status)
                if status.state != "running":
                    return status
                if timeout is not None and time.monotonic() - start >= timeout:
                    raise TimeoutError(f"study {study_id} still running after {timeout} s")
                time.sleep(interval)
        finally:
            bars.close()


def _root_cause(e: BaseException) -> str:
    """The innermost cause, which says what happened ("Connection refused")."""
    seen = set()
    cause: BaseException = e
    while True:
        nxt = cause.__cause__ or cause.__context__
        if nxt is None and cause.args and isinstance(cause.args[0], BaseException):
            nxt = cause.args[0]
        if nxt is None or id(nxt) in seen:
            break
        seen.add(id(nxt))
        cause = nxt
    text = str(cause)
    if isinstance(e, requests.Timeout):
        return f"timed out ({text})"
    return text
