"""The engine checkpoint's record of the global RNGs (protocol/checkpoint.py; docs/protocol.md)."""

from __future__ import annotations

import random
from collections.abc import Iterator

import numpy as np
import pytest

from tahsc.protocol.checkpoint import CheckpointError, global_rng_states, set_global_rng_states


@pytest.fixture
def global_generator() -> Iterator[None]:
    """Leaves numpy's and python's global generators as the test found them."""
    bit_generator = np.random.get_bit_generator()
    numpy_state, python_state = np.random.get_state(), random.getstate()
    try:
        yield
    finally:
        np.random.set_bit_generator(bit_generator)
        np.random.set_state(numpy_state)
        random.setstate(python_state)


def test_recorded_global_states_replay_the_same_draws(global_generator: None) -> None:
    np.random.seed(7)
    random.seed(7)
    np.random.random(3)  # a cached gaussian and a position inside the key block, too
    np.random.standard_normal()
    numpy_rng, python_rng = global_rng_states()
    first = (np.random.random(5).tolist(), np.random.standard_normal(), random.random())
    np.random.seed(0)
    random.seed(0)
    set_global_rng_states(numpy_rng, python_rng)
    assert (np.random.random(5).tolist(), np.random.standard_normal(), random.random()) == first


def test_another_global_bit_generator_is_refused_naming_it(global_generator: None) -> None:
    """numpy's global generator replaced by another one has a dict state, not MT19937's tuple:
    the checkpoint says so instead of failing to unpack it (or recording it wrong)."""
    np.random.set_bit_generator(np.random.PCG64(0))
    with pytest.raises(CheckpointError, match="PCG64, not the legacy MT19937"):
        global_rng_states()
