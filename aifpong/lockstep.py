"""The lockstep scheduler: cores in one process, in sim time, as the bus would run them.

The same cores that run as Zenoh nodes run here in sim time, which makes evaluation fast
and reproducible (DESIGN.md section 5). The scheduler mirrors the bus:

- each core ticks at its own rate, at sim times k / rate_hz (k = 0, 1, ...); at each
  scheduler time the cores that are due tick in the order they were given, so whatever an
  earlier core publishes reaches a later one in the same instant, and an earlier one at its
  next tick (physics first makes it the time source: every other core sees the state of
  "now");
- a core with a ``wake`` subscription also ticks at the first scheduler time after a message
  arrives on it (the node's reactive tick), without moving its periodic schedule;
- outputs are stamped (sender, sequence) and validated as the wire codec validates them;
  each subscriber is handed, just before its tick, what it would decode from the payload
  (``shared.messages.received`` builds it without the bytes; ``Lockstep(wire=True)``
  encodes and decodes every payload instead, and gives the same run). ``latest`` inboxes
  keep only the newest message (older ones count as drops), queues keep every message in
  order up to their bound.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

from shared.bus import true_state_read
from shared.messages import Message, MessageError, decode, encode, received, validate
from shared.service import Core, Stamper, Subscription

# Relative tolerance for "this core is due now": due times are k / rate, computed exactly
# once each, but two cores' grids may meet at times that differ in the last bits.
DUE_TOLERANCE = 1e-9
# Queued in place of a message the decoder would refuse: its subscriber counts it bad.
REFUSED = object()


class Inbox:
    """Payloads waiting for one core on one topic, kept as the subscription says."""

    def __init__(self, topic: str, sub: Subscription) -> None:
        self.topic, self.sub = topic, sub
        # Received messages (payloads with Lockstep's wire; REFUSED for a refused one).
        self.items: collections.deque[Any] = collections.deque(
            maxlen=1 if sub.latest else sub.queue_size
        )
        self.drops = 0

    def put(self, item: Any) -> None:
        if len(self.items) == self.items.maxlen:
            self.drops += 1  # latest: superseded; queue: overflow, the oldest is lost
        self.items.append(item)


class TruthLeak(ValueError):
    """An agent core that would read the world's true state without taking the oracle's
    evidence by design."""


def refuse_truth(core: Core) -> None:
    """Raise :class:`TruthLeak` when ``core`` is one of the agent's levels, does not take
    oracle evidence (its ``evidence`` attribute, "fovea" when it has none) and subscribes
    to a true-state topic: as on the secure bus, where the router denies it them, the agent
    senses the world only through its senses."""
    truth = true_state_read(core.name, core.subscriptions)
    if truth and getattr(core, "evidence", "fovea") != "oracle":
        raise TruthLeak(
            f"core {core.name!r} subscribes to the world's true state ({', '.join(truth)}); "
            "an agent level that sees through its fovea senses only physics/sense, "
            "physics/score and its levels' messages"
        )


@dataclasses.dataclass
class TopicCounts:
    """What the scheduler moved on one topic."""

    published: int = 0
    delivered: int = 0
    bad: int = 0


class Lockstep:
    """Deterministic scheduler of cores in sim time (see the module docstring)."""

    def __init__(
        self,
        cores: Sequence[Core],
        taps: Sequence[Callable[[str, Message], None]] = (),
        wire: bool = False,
    ) -> None:
        self.cores = list(cores)
        self.wire = wire
        if len({c.name for c in self.cores}) != len(self.cores):
            raise ValueError("core names must be unique")
        for core in self.cores:
            refuse_truth(core)
        self.taps = list(taps)
        self.t = 0.0
        self.ticks = [0] * len(self.cores)  # periodic ticks done: next due = ticks / rate
        self.stampers = [Stamper(c.name) for c in self.cores]
        self.inboxes: list[list[Inbox]] = []
        self.routes: dict[str, list[Inbox]] = collections.defaultdict(list)
        self.counts: dict[str, TopicCounts] = collections.defaultdict(TopicCounts)
        for core in self.cores:
            mine = [Inbox(topic, sub) for topic, sub in core.subscriptions.items()]
            self.inboxes.append(mine)
            for inbox in mine:
                self.routes[inbox.topic].append(inbox)

    def due(self, index: int) -> float:
        """Sim time of core ``index``'s next periodic tick: k / rate_hz."""
        return self.ticks[index] / self.cores[index].rate_hz

    def next_time(self) -> float:
        return min(self.due(i) for i in range(len(self.cores)))

    def step(self) -> float:
        """Run one scheduler instant: every due (or woken) core delivers, ticks, publishes."""
        t = self.next_time()
        limit = t + DUE_TOLERANCE * max(1.0, abs(t))
        for i, core in enumerate(self.cores):
            due = self.due(i) <= limit
            if not (due or self._woken(i)):
                continue
            self._deliver(i)
            outputs = core.tick(t)
            if due:
                self.ticks[i] += 1
            for topic, msg in outputs:
                self.publish(i, topic, msg)
        self.t = t
        return t

    def run(self, until: Callable[[], bool], t_max: float) -> float:
        """Step until ``until()`` holds (checked after every instant) or t passes t_max."""
        while not until() and self.t < t_max:
            self.step()
        return self.t

    def publish(self, index: int, topic: str, msg: Message) -> None:
        """Stamp and check an output; queue what each subscriber receives of it.

        By default the received message is built in process (:func:`received`, equal to
        decoding the payload); with ``wire`` every output is encoded and each subscriber
        decodes its own copy, the bytes a bus would carry.
        """
        msg = self.stampers[index].stamp(topic, msg)
        try:
            payload = encode(msg) if self.wire else None
            if not self.wire:
                validate(msg)  # what encode checks: the bytes are never needed in process
        except MessageError:  # as on the bus: an invalid output is dropped and counted
            self.counts[topic].bad += 1
            return
        self.counts[topic].published += 1
        for tap in self.taps:
            tap(topic, msg)
        item = payload if self.wire else self._received(msg)
        inboxes = self.routes.get(topic)
        if not inboxes:  # nobody listens: decoded once anyway, so every message round-trips
            if self._decoded(item, None) is REFUSED:
                self.counts[topic].bad += 1
            return
        for k, inbox in enumerate(inboxes):
            # Each subscriber its own message, as each decodes its own copy (arrays are
            # read-only, so a shallow copy is enough).
            inbox.put(item if k == 0 or not isinstance(item, Message) else _shallow(item))

    @staticmethod
    def _received(msg: Message) -> Message | object:
        try:
            return received(msg)
        except MessageError:  # the decoder would refuse it: each subscriber counts it bad
            return REFUSED

    @staticmethod
    def _decoded(item: Any, schema: type[Message] | None) -> Message | object:
        """What a subscriber expecting ``schema`` gets of a queued item, or REFUSED."""
        if item is REFUSED:
            return REFUSED
        if isinstance(item, bytes):
            try:
                return decode(item, schema)
            except MessageError:
                return REFUSED
        if schema is not None and type(item) is not schema:  # decode's schema check
            return REFUSED
        return item

    def _woken(self, index: int) -> bool:
        return any(inbox.sub.wake and inbox.items for inbox in self.inboxes[index])

    def _deliver(self, index: int) -> None:
        """Hand over what waits for core ``index``, subscription by subscription."""
        core = self.cores[index]
        for inbox in self.inboxes[index]:
            counts = self.counts[inbox.topic]
            while inbox.items:
                msg = self._decoded(inbox.items.popleft(), inbox.sub.schema)
                if msg is REFUSED:
                    counts.bad += 1
                    continue
                counts.delivered += 1
                core.handle(inbox.topic, msg)

    def drops(self) -> dict[str, int]:
        """Payloads superseded or overflowed, per (core, topic)."""
        return {
            f"{core.name}:{inbox.topic}": inbox.drops
            for core, mine in zip(self.cores, self.inboxes, strict=True)
            for inbox in mine
        }


def _shallow(msg: Message) -> Message:
    """A new message object holding the same field values."""
    copy = object.__new__(type(msg))
    copy.__dict__.update(msg.__dict__)
    return copy
