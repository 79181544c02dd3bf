"""The one seed-derivation helper reproduces each stream it replaced, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from umeda_flwr.seeds import derive_seed, derived_generator


def _word(entropy, dtype):
    return int(np.random.SeedSequence(list(entropy)).generate_state(1, dtype)[0])


@pytest.mark.parametrize("entropy", [(0,), (0, 3, 7), (12345, 11, 20), (2**40, 1)])
def test_widths_are_the_top_bits_of_the_first_word(entropy):
    assert derive_seed(*entropy) == _word(entropy, np.uint32)
    assert derive_seed(*entropy, bits=31) == _word(entropy, np.uint32) >> 1
    assert derive_seed(*entropy, bits=63) == _word(entropy, np.uint64) >> 1
    assert derive_seed(*entropy, bits=64) == _word(entropy, np.uint64)
    assert 0 <= derive_seed(*entropy, bits=8) < 2**8


def test_streams_differ_and_repeat():
    seeds = {derive_seed(0, client, rnd) for client in range(12) for rnd in range(1, 21)}
    assert len(seeds) == 240
    assert derive_seed(5, 1, 2) == derive_seed(5, 1, 2) != derive_seed(5, 2, 1)


def test_generator_draws_the_derived_stream():
    expected = torch.Generator().manual_seed(derive_seed(3, 4, bits=63))
    got = derived_generator(3, 4, bits=63)
    assert torch.equal(torch.rand(5, generator=got), torch.rand(5, generator=expected))


@pytest.mark.parametrize("bits", [0, 65, 3.0, True])
def test_bad_width_is_refused(bits):
    with pytest.raises(ValueError, match="bits"):
        derive_seed(1, bits=bits)


def test_no_entropy_is_refused():
    with pytest.raises(ValueError, match="entropy"):
        derive_seed()
