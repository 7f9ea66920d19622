"""Simulations too large for the coordinator run as jobs on a worker: the client waits for one
and returns its dataset, the same one the same request names again; without a worker it stays
pending and the wait says so."""

import pytest

import opesel


#: One episode over the coordinator's default inline cap (20,000).
LARGE = 20_001


def test_a_large_simulation_waits_for_the_worker_and_returns_its_dataset(client):
    ds = client.simulate_dataset(LARGE, seed=5, behavior="epsilon-greedy:0.2")
    assert ds.episodes == LARGE
    assert isinstance(ds.origin, opesel.models.SimulatedOrigin)
    assert ds.origin.request.episodes == LARGE
    again = client.simulate_dataset(LARGE, seed=5, behavior="epsilon-greedy:0.2")
    assert (again.id, again.steps) == (ds.id, ds.steps)
    assert client.dataset(ds.id).episodes == LARGE


def test_without_a_worker_a_large_simulation_stays_pending(idle_client):
    with pytest.raises(TimeoutError, match="still pending"):
        idle_client.simulate_dataset(LARGE, seed=6, timeout=1.0, interval=0.2)
