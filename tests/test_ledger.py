"""The node's ledger file and the server's run tally (umeda_flwr/privacy/ledger.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flwr.serverapp.strategy import FedAvg

from strategies.private_sum import PrivateSum
from umeda_flwr.privacy.accounting import exact_epsilon
from umeda_flwr.privacy.ledger import LedgerError, NodeLedger, Release, RunTally


def test_the_file_ledger_is_written_at_each_release_and_read_back(tmp_path):
    path = tmp_path / "sub" / "ledger.json"
    ledger = NodeLedger.open(path)
    ledger.record(Release(run="a", round=1, mechanism="spdp", z=2.0))
    ledger.record(Release(run="b", round=1, mechanism="spdp", z=2.0))
    again = NodeLedger.open(path)
    assert again.count() == 2 and again.count("a") == 1
    both = exact_epsilon(noise_multiplier=2.0, releases=2, delta=1e-5)
    assert again.epsilon(1e-5) == pytest.approx(both)
    assert again.epsilon(1e-5, run="a") < again.epsilon(1e-5)
    assert [p.name for p in path.parent.iterdir()] == ["ledger.json"]  # no temporary left


def test_a_ledger_of_another_schema_is_refused(tmp_path):
    path = tmp_path / "ledger.json"
    path.write_text('{"schema": 99, "releases": []}')
    with pytest.raises(LedgerError, match="schema"):
        NodeLedger.open(path)


def test_fewer_replies_weaken_only_that_runs_distributed_releases():
    ledger = NodeLedger()
    ledger.record(Release(run="a", round=1, mechanism="distributed", z=4.0, shares=8))
    ledger.record(Release(run="b", round=1, mechanism="distributed", z=4.0, shares=8))
    ledger.note_replies("a", {1: 2})
    assert ledger.releases[0].noise_multiplier == pytest.approx(4.0 * math.sqrt(2 / 8))
    assert ledger.releases[1].noise_multiplier == 4.0
    ledger.note_replies("a", {1: 20})  # a server cannot claim more than the node trusts
    assert ledger.releases[0].noise_multiplier == pytest.approx(2.0)


def test_the_run_tally_reports_the_worst_over_every_client_that_released():
    # Client 0 released in rounds 1 and 2, client 1 only in round 3: the last round's
    # repliers (client 1) would report one release; the worst client has two.
    tally = RunTally("spdp", 1.5, 1e-5)
    tally.sent(1, ["0", "2"])
    tally.replied(1, 1)  # client 2's reply was lost: it released anyway
    tally.sent(2, ["0"])
    tally.sent(3, ["1"])
    report = tally.report()
    two = exact_epsilon(noise_multiplier=1.5, releases=2, delta=1e-5)
    one = exact_epsilon(noise_multiplier=1.5, releases=1, delta=1e-5)
    assert report["epsilon"] == pytest.approx(two)
    assert report["epsilon_median"] == pytest.approx(one)
    assert report["released_clients"] == 3


def test_the_tally_accounts_the_noise_the_repliers_put_on_the_sum():
    tally = RunTally("distributed", 2.0, 1e-5)
    tally.sent(1, [str(i) for i in range(12)])
    tally.replied(1, 6)
    assert tally.round_multiplier(1) == pytest.approx(2.0 * math.sqrt(6 / 12))
    restored = RunTally("distributed", 2.0, 1e-5)
    restored.restore([{"round": 1, **tally.round_entry(1)}])
    assert restored.report() == tally.report()


def test_the_server_clips_at_exactly_the_clip():
    private = PrivateSum(FedAvg(), mechanism="central", clip=1.0, sigma=0.0)
    deltas = [{"w": np.array([1.0005, 0.0])}, {"w": np.array([0.5, 0.0])}]
    private._clip(1, deltas)
    assert np.linalg.norm(deltas[0]["w"]) == pytest.approx(1.0, abs=1e-12)
    assert deltas[1]["w"][0] == 0.5
