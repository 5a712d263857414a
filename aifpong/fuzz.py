"""`aifpong fuzz`: a hostile publisher, to show that bad input is dropped and counted.

It first listens to the bus for a moment and keeps one real payload of every topic it
hears (``--keys`` narrows them). Then, at ``--rate`` messages per second until
``--duration`` ends, it sends on those topics corrupted copies, each kind in turn:

- ``random_bytes``: noise of random length;
- ``truncated``: the real payload cut short;
- ``wrong_schema``: a real payload of another schema;
- ``wrong_shape``: an array field reshaped;
- ``non_finite``: a number or array element set to NaN or an infinity;
- ``out_of_range``: a number or array element set to 1e300 or beyond its bounds;
- ``oversized``: an array field with more elements than any message may carry;
- ``stale``: the real message stamped at sim time 0;
- ``future``: the real message stamped 1000 s ahead.

None of them is a valid, timely message: a receiver must drop each one and count it (as
``bad`` or ``untimely`` in its stats). A JSON summary of what was sent goes to stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from aifpong.options import connect_option, wait_for_signal
from shared.bus import Bus, open_session
from shared.config import Config
from shared.messages import (
    ARRAY_EXT,
    MAX_ARRAY_ELEMENTS,
    REGISTRY,
    MessageError,
    Num,
    decode,
    layout,
)

LEARN_S = 1.5  # how long the fuzzer listens for real payloads before it starts
LEARN_POLL_S = 0.5  # how often it looks for topics heard for the first time while attacking
FUTURE_SHIFT_S = 1000.0
HUGE = 1e300
Body = dict[str, Any]
Rng = np.random.Generator


# --- payload surgery -------------------------------------------------------------------


def unpack(payload: bytes) -> Body:
    """A payload's msgpack map with its arrays left as raw extension objects."""
    return msgpack.unpackb(payload, raw=False)


def pack(body: Body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def array_field(dtype: str, shape: list[int], raw: bytes) -> msgpack.ExtType:
    """An array in the codec's wire form: extension ARRAY_EXT holding [dtype, shape, raw]."""
    return msgpack.ExtType(ARRAY_EXT, msgpack.packb([dtype, shape, raw], use_bin_type=True))


def _arrays(body: Body) -> list[str]:
    return [k for k, v in body.items() if isinstance(v, msgpack.ExtType)]


def _floats(body: Body) -> list[str]:
    return [k for k, v in body.items() if isinstance(v, float)]


def _numbers(body: Body) -> list[str]:
    return [k for k, v in body.items() if isinstance(v, int | float) and not isinstance(v, bool)]


def _below_bounds(body: Body) -> list[str]:
    """The number fields that -HUGE (or -2^63) puts out of their schema's range: all but a
    float field bounded by nothing below (a free energy may be any finite number)."""
    cls = REGISTRY.get(body.get("schema"))
    specs = dict(layout(cls).specs) if cls is not None else {}
    return [
        k for k in _numbers(body) if not (isinstance(specs.get(k), Num) and specs[k].lo <= -HUGE)
    ]


def _decoded_array(ext: msgpack.ExtType) -> tuple[str, list[int], np.ndarray]:
    dtype, shape, raw = msgpack.unpackb(ext.data, raw=False)
    return dtype, shape, np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def _set_element(body: Body, rng: Rng, value: float) -> bool:
    """Set one element of a float array field to ``value``; False if there is none."""
    for name in rng.permutation(_arrays(body)):
        dtype, shape, arr = _decoded_array(body[name])
        if arr.dtype.kind == "f" and arr.size:
            with np.errstate(over="ignore"):  # 1e300 in a float32 array: an infinity
                arr.flat[int(rng.integers(arr.size))] = value
            body[name] = array_field(dtype, shape, arr.tobytes())
            return True
    return False


def random_bytes(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    return rng.bytes(int(rng.integers(0, 512)))


def truncated(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    return payload[: int(rng.integers(0, max(len(payload) - 1, 1)))]


def wrong_schema(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    """A payload of another schema (noise when the bus carries no other)."""
    mine = unpack(payload).get("schema")
    foreign = [p for p in others if unpack(p).get("schema") != mine]
    if not foreign:
        return random_bytes(payload, rng, others)
    return foreign[int(rng.integers(len(foreign)))]


def wrong_shape(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    """An array field given a leading axis of one (a dimension no spec has); a message
    without arrays gets its time as one."""
    body = unpack(payload)
    names = _arrays(body)
    if names:
        name = names[int(rng.integers(len(names)))]
        dtype, shape, arr = _decoded_array(body[name])
        body[name] = array_field(dtype, [1, *shape], arr.tobytes())
    else:
        body["t"] = array_field("<f8", [1], np.zeros(1).tobytes())
    return pack(body)


def non_finite(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    """A float field, or an element of a float array, set to NaN or an infinity."""
    body = unpack(payload)
    value = [float("nan"), float("inf"), float("-inf")][int(rng.integers(3))]
    if rng.random() < 0.5 and _set_element(body, rng, value):
        return pack(body)
    floats = _floats(body) or ["t"]
    body[floats[int(rng.integers(len(floats)))]] = value
    return pack(body)


def out_of_range(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    """A number far beyond any field's bounds, or an array element at 1e300."""
    body = unpack(payload)
    if rng.random() < 0.5 and _set_element(body, rng, HUGE):
        return pack(body)
    numbers = _below_bounds(body)
    name = numbers[int(rng.integers(len(numbers)))] if numbers else "t"
    body[name] = -(2**63) if isinstance(body.get(name), int) else -HUGE
    return pack(body)


def oversized(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    """An array field of MAX_ARRAY_ELEMENTS + 1 bytes (1 MB)."""
    body = unpack(payload)
    names = _arrays(body)
    name = names[int(rng.integers(len(names)))] if names else "extra"
    n = MAX_ARRAY_ELEMENTS + 1
    body[name] = array_field("|u1", [n], bytes(n))
    return pack(body)


def stale(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    body = unpack(payload)
    body["t"] = 0.0
    return pack(body)


def future(payload: bytes, rng: Rng, others: list[bytes]) -> bytes:
    body = unpack(payload)
    body["t"] = float(body.get("t", 0.0)) + FUTURE_SHIFT_S
    return pack(body)


Mutation = Callable[[bytes, Rng, list[bytes]], bytes]
MUTATIONS: dict[str, Mutation] = {
    f.__name__: f
    for f in (
        random_bytes,
        truncated,
        wrong_schema,
        wrong_shape,
        non_finite,
        out_of_range,
        oversized,
        stale,
        future,
    )
}
# Kinds a receiver's decoder refuses; the other two decode but are dropped as untimely.
UNTIMELY_KINDS = ("stale", "future")


# --- the command -----------------------------------------------------------------------


class Learner:
    """One valid payload per key heard on the given key expressions, kept listening: a
    topic that speaks rarely (the scoreboard's events) joins when it first does."""

    def __init__(self, bus: Bus, keys: list[str]) -> None:
        self.taps = [bus.tap(k, queue_size=256) for k in keys]
        self.found: dict[str, bytes] = {}

    def poll(self) -> bool:
        """Take what the taps heard; True when a new key was found."""
        new = False
        for tap in self.taps:
            for key, payload, _, _ in tap.drain():
                if key.startswith("alive/") or key in self.found:
                    continue
                try:
                    decode(payload)
                except MessageError:
                    continue
                self.found[key] = payload
                new = True
        return new

    def listen(self, seconds: float) -> dict[str, bytes]:
        """Poll for ``seconds``; the keys found so far."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.poll()
            time.sleep(0.01)
        return self.found


def attack(
    bus: Bus, learner: Learner, rate_hz: float, duration_s: float, seed: int, stop
) -> dict[str, Any]:
    """Send corrupted copies round-robin over keys and kinds, taking in keys heard for the
    first time on the way (checked every LEARN_POLL_S); return the counts."""
    rng = np.random.default_rng(seed)
    real, kinds = learner.found, list(MUTATIONS)
    keys, others = sorted(real), list(real.values())
    sent = {kind: 0 for kind in kinds}
    per_key = {key: 0 for key in keys}
    period, n = 1.0 / rate_hz, 0
    start = polled = time.monotonic()
    while not stop.is_set() and time.monotonic() - start < duration_s:
        if time.monotonic() - polled >= LEARN_POLL_S:
            polled = time.monotonic()
            if learner.poll():
                keys, others = sorted(real), list(real.values())
                per_key.update({key: 0 for key in keys if key not in per_key})
        key, kind = keys[n % len(keys)], kinds[(n // len(keys)) % len(kinds)]
        bus.put_raw(key, MUTATIONS[kind](real[key], rng, others))
        sent[kind] += 1
        per_key[key] += 1
        n += 1
        delay = start + n * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return {"sent": n, "by_kind": sent, "by_key": per_key, "duration_s": time.monotonic() - start}


def add_arguments(p: argparse.ArgumentParser) -> None:
    connect_option(p)
    p.add_argument("--duration", type=float, default=30.0, metavar="S", help="attack length (s)")
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ", help="messages per second")
    p.add_argument(
        "--keys", nargs="+", default=["**"], metavar="KEYEXPR", help="topics to attack (default **)"
    )
    p.add_argument("--seed", type=int, default=0, help="the corruptions' generator")
    p.add_argument("--learn", type=float, default=LEARN_S, metavar="S", help="listening time (s)")


def run(args: argparse.Namespace) -> int:
    cfg: Config = args.cfg
    if not (args.rate > 0 and args.duration > 0 and args.learn > 0):
        print("fuzz: --rate, --duration and --learn must be positive", file=sys.stderr)
        return 2
    stop = wait_for_signal()
    session = open_session(cfg.bus, connect=args.connect)
    bus = Bus(session, cfg.bus.prefix, "fuzz")
    try:
        learner = Learner(bus, args.keys)
        real = learner.listen(args.learn)
        if not real:
            print(f"fuzz: heard nothing on {args.keys} in {args.learn} s", file=sys.stderr)
            return 1
        print(f"fuzz: attacking {len(real)} topics: {', '.join(sorted(real))}", file=sys.stderr)
        summary = attack(bus, learner, args.rate, args.duration, args.seed, stop)
    finally:
        bus.close()
        session.close()
    print(json.dumps(summary))
    return 0
