"""Secure aggregation's protocol, run between in-process parties (umeda_flwr/secure/secagg.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from umeda_flwr.secure.secagg import (
    SecAggClient,
    SecAggError,
    SecAggParams,
    SecAggServer,
    default_threshold,
    mask,
    neighbourhoods,
)

BITS = 20


def _round(vectors, *, threshold=3, neighbours=None, drop_after_sharing=(), drop_before=()):
    """Run the four stages; returns the server's unmasked sum and the masked vectors."""
    ids = tuple(sorted(vectors))
    params = SecAggParams(ids, threshold, BITS, neighbours, context=b"run-1/round-3")
    clients = {i: SecAggClient(i, params) for i in ids}
    server = SecAggServer(params)
    advertised = {i: c.advertise_keys() for i, c in clients.items() if i not in drop_before}
    keys = server.relay_keys(advertised)
    shares = {i: clients[i].share_keys(keys[i]) for i in keys}
    inbox = server.relay_shares(shares)
    masked = {
        i: clients[i].masked_input(vectors[i], inbox[i])
        for i in inbox
        if i not in drop_after_sharing
    }
    survivors, dropped = server.collect(masked)
    revealed = {i: clients[i].unmask(survivors, dropped) for i in survivors}
    return server.unmask(revealed, len(next(iter(vectors.values())))), masked


def _vectors(n, length=500, seed=0):
    rng = np.random.default_rng(seed)
    return {10 + 7 * i: rng.integers(0, 2**BITS, length, dtype=np.int64) for i in range(n)}


def _plain_sum(vectors, ids):
    return sum(vectors[i].astype(np.uint64) for i in ids) % np.uint64(2**BITS)


def test_the_unmasked_sum_is_exactly_the_plain_sum():
    vectors = _vectors(5)
    total, _ = _round(vectors)
    np.testing.assert_array_equal(total, _plain_sum(vectors, vectors))


def test_a_client_that_drops_after_sharing_is_unmasked_out_of_the_sum():
    vectors = _vectors(6)
    gone = sorted(vectors)[2]
    total, masked = _round(vectors, threshold=4, drop_after_sharing={gone})
    np.testing.assert_array_equal(total, _plain_sum(vectors, set(vectors) - {gone}))
    assert gone not in masked


def test_a_client_that_drops_before_sharing_and_sparse_neighbourhoods():
    vectors = _vectors(9)
    ids = sorted(vectors)
    total, _ = _round(
        vectors, threshold=3, neighbours=4, drop_before={ids[0]}, drop_after_sharing={ids[5]}
    )
    np.testing.assert_array_equal(total, _plain_sum(vectors, set(ids) - {ids[0], ids[5]}))


def test_too_few_survivors_cannot_unmask():
    vectors = _vectors(4)
    with pytest.raises(SecAggError, match="fewer than the threshold"):
        _round(vectors, threshold=4, drop_after_sharing={sorted(vectors)[0]})


def test_a_masked_vector_is_uniform_over_the_ring_and_hides_its_input():
    # An all-zero input: without masking its upload would be zeros; masked, each of the 16
    # top-bit bins of Z_(2^20) holds a sixteenth of the 4000 coordinates.
    vectors = {i: np.zeros(4000, dtype=np.int64) for i in (1, 2, 3)}
    total, masked = _round(vectors)
    assert not total.any()
    for y in masked.values():
        counts = np.bincount((y >> np.uint64(BITS - 4)).astype(np.int64), minlength=16)
        assert stats.chisquare(counts).pvalue > 1e-3
    a, b = (masked[i].astype(np.float64) for i in (1, 2))
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1  # two clients' masks are unrelated


def test_the_server_cannot_ask_for_both_shares_of_one_client():
    vectors = _vectors(3)
    ids = tuple(sorted(vectors))
    params = SecAggParams(ids, 2, BITS)
    client = SecAggClient(ids[0], params)
    with pytest.raises(SecAggError, match="both shares"):
        client.unmask([ids[1]], [ids[1]])


def test_masks_depend_on_seed_and_purpose_and_the_graph_is_symmetric():
    a = mask(b"s" * 32, b"self/1", 64, BITS)
    assert not np.array_equal(a, mask(b"s" * 32, b"self/2", 64, BITS))
    assert not np.array_equal(a, mask(b"t" * 32, b"self/1", 64, BITS))
    assert int(a.max()) < 2**BITS
    graph = neighbourhoods(list(range(11)), 4, b"order")
    assert all(len(v) == 4 and all(i in graph[j] for j in v) for i, v in graph.items())
    odd = neighbourhoods(list(range(9)), 3, b"order")
    assert all(all(i in odd[j] for j in v) and len(v) in (3, 4) for i, v in odd.items())
    assert default_threshold(10) == 8 and default_threshold(1) == 2
