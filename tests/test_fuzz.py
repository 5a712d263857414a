"""The fuzzer's corruptions: every one is refused by the codec or is untimely."""

from __future__ import annotations

import numpy as np
import pytest
from test_messages import sample_messages  # tests/ is on sys.path

from aifpong import fuzz
from shared.messages import MessageError, decode, encode

SAMPLES = sample_messages()
PAYLOADS = [encode(m) for m in SAMPLES]


@pytest.mark.parametrize("kind", [k for k in fuzz.MUTATIONS if k not in fuzz.UNTIMELY_KINDS])
@pytest.mark.parametrize("index", range(len(SAMPLES)), ids=[m.SCHEMA for m in SAMPLES])
def test_every_corruption_is_refused_by_the_decoder(kind: str, index: int) -> None:
    rng = np.random.default_rng(index)
    for _ in range(5):  # the kinds draw which field they spoil
        payload = fuzz.MUTATIONS[kind](PAYLOADS[index], rng, PAYLOADS)
        with pytest.raises(MessageError):
            decode(payload, type(SAMPLES[index]))


@pytest.mark.parametrize("index", range(len(SAMPLES)), ids=[m.SCHEMA for m in SAMPLES])
def test_stale_and_future_copies_decode_with_a_moved_stamp(index: int) -> None:
    rng = np.random.default_rng(0)
    original = SAMPLES[index]
    old = decode(fuzz.stale(PAYLOADS[index], rng, PAYLOADS), type(original))
    ahead = decode(fuzz.future(PAYLOADS[index], rng, PAYLOADS), type(original))
    assert old.t == 0.0
    assert ahead.t == pytest.approx(original.t + fuzz.FUTURE_SHIFT_S)
    assert old.SCHEMA == ahead.SCHEMA == original.SCHEMA
