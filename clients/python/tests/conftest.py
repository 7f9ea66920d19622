"""A real coordinator and a real worker for the tests: ``opesel server`` and ``opesel worker``
from the release binary, as processes on loopback, on a fresh SQLite file.

The binary is ``$OPESEL_BIN``, else ``target/release/opesel`` of the repository. When it is
missing the tests are skipped with one line, except under CI (``CI=true``), where that fails.

Every request the test clients send and every answer they parse is checked against the
coordinator's own ``/openapi.json`` as it happens (see ``schema_check.py``), so every test is
also a drift test for the traffic it makes.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import opesel  # noqa: E402
from schema_check import SchemaCheck  # noqa: E402

REPO = Path(__file__).resolve().parents[3]


def opesel_bin() -> Path:
    env = os.environ.get("OPESEL_BIN")
    return Path(env) if env else REPO / "target" / "release" / "opesel"


class Service:
    """One ``opesel server`` (and optionally a worker) with its URL and token."""

    def __init__(self, workdir: Path, token: str, workers: int = 1, concurrency: int = 2):
        self.workdir = workdir
        self.token = token
        self.bin = str(opesel_bin())
        self.procs = []
        self.logs = []
        server_log = open(workdir / "server.log", "wb")
        self.logs.append(server_log)
        self.server = subprocess.Popen(
            [self.bin, "server", "--db", str(workdir / "opesel.db"), "--listen", "127.0.0.1:0", "--token", token,
             "--drain-timeout-ms", "2000"],
            stdout=subprocess.PIPE,
            stderr=server_log,
        )
        self.procs.append(self.server)
        line = self.server.stdout.readline().decode()
        if "listening on " not in line:
            self.stop()
            raise RuntimeError(f"the coordinator did not start: {line!r}; see {workdir / 'server.log'}")
        self.url = line.split("listening on ", 1)[1].split()[0]
        for i in range(workers):
            log = open(workdir / f"worker{i}.log", "wb")
            self.logs.append(log)
            self.procs.append(
                subprocess.Popen(
                    [self.bin, "worker", "--coordinator", self.url, "--concurrency", str(concurrency),
                     "--cache-dir", str(workdir / f"cache{i}"), "--grace-seconds", "1"],
                    env={**os.environ, "OPESEL_TOKEN": token},
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )

    def stop(self) -> None:
        """SIGTERM to every process (workers first), then wait; kill what does not stop."""
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(self.procs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self.logs:
            f.close()


def _require_binary() -> None:
    b = opesel_bin()
    if not b.exists():
        msg = f"{b} not found: build it with `cargo build --release` (or set OPESEL_BIN)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def service():
    """A coordinator with one worker (two job slots)."""
    _require_binary()
    with tempfile.TemporaryDirectory(prefix="opesel-py-") as d:
        svc = Service(Path(d), secrets.token_hex(16))
        try:
            yield svc
        finally:
            svc.stop()


@pytest.fixture(scope="session")
def idle_service():
    """A coordinator without workers: studies submitted there are planned but never run
    (for specs, cancellation and presets, without spending CPU on their jobs)."""
    _require_binary()
    with tempfile.TemporaryDirectory(prefix="opesel-py-idle-") as d:
        svc = Service(Path(d), secrets.token_hex(16), workers=0)
        try:
            yield svc
        finally:
            svc.stop()


@pytest.fixture(scope="session")
def schema(service):
    """The coordinator's OpenAPI document, fetched over HTTP, as a checker."""
    import requests

    doc = requests.get(service.url + "/openapi.json", timeout=10).json()
    return SchemaCheck(doc)


@pytest.fixture(scope="session")
def client(service, schema):
    """A client whose every exchange is validated against the schema."""
    return opesel.Client(service.url, service.token, on_exchange=schema.check_exchange)


@pytest.fixture(scope="session")
def idle_client(idle_service, schema):
    return opesel.Client(idle_service.url, idle_service.token, on_exchange=schema.check_exchange)


@pytest.fixture(scope="session")
def sim_pair(service, schema):
    """Small simulated training and validation datasets (tabular sepsis, uniform behaviour)."""
    c = opesel.Client(service.url, service.token, on_exchange=schema.check_exchange)
    return c.simulate_dataset(300, seed=1), c.simulate_dataset(300, seed=2)


@pytest.fixture(scope="session")
def logged(client, sim_pair):
    """The uniform-behaviour validation data as an export: named features, the known
    behaviour probability 1/8 of every action logged."""
    _, val = sim_pair
    df = client.download_dataset(val.id).to_dataframe()
    df = df.rename(columns={f"f{k}": f"x_{k:02d}" for k in range(21)})
    df["mu"] = np.where(df["action"].isna(), np.nan, 0.125)
    return df


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return False
