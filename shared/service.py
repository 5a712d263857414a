"""The contract between a service's pure core and whatever drives it.

A core never touches the bus, files or clocks. Its driver (the Zenoh node in
``shared.bus`` or the deterministic scheduler in ``aifpong.lockstep``) does three things:

1. before each tick, hands it the messages that arrived on its subscriptions
   (``handle(topic, msg)``), honouring each subscription's delivery mode: *latest* keeps only
   the newest message since the last tick (state, samples, commands), *queue* keeps all of
   them in order (events);
2. calls ``tick(t)`` at the core's rate, t being the physics sim time (the world core
   advances the simulation to t; the others use it as "now");
3. publishes what ``tick`` returned, stamping sender and sequence numbers.

Topics are relative names such as ``physics/state``; the bus adds the prefix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from shared.messages import Message


@dataclass(frozen=True)
class Subscription:
    """What a core listens to: the schema it expects and how samples are delivered."""

    schema: type[Message]
    latest: bool = True  # True: only the newest since the last tick; False: every message
    queue_size: int = 1024  # bound for latest=False; overflow is dropped and counted
    wake: bool = False  # True: an arrival wakes the loop to tick at once (reactive cores)


Output = tuple[str, Message]


class Core(Protocol):
    """A service's model: pure state machine fed messages, ticked at its own rate."""

    name: str
    rate_hz: float
    subscriptions: dict[str, Subscription]

    def handle(self, topic: str, msg: Message) -> None:
        """Take one delivered message (already validated against its schema)."""

    def tick(self, t: float) -> list[Output]:
        """Advance to sim time t; return the messages to publish."""

    def extra_stats(self) -> dict[str, Any]:
        """Figures for the service's stats message (score, hit rate, ...)."""


class Stamper:
    """Sets sender and per-topic sequence numbers on outgoing messages."""

    def __init__(self, sender: str) -> None:
        self.sender = sender
        self._seq: dict[str, int] = {}

    def stamp(self, topic: str, msg: Message) -> Message:
        seq = self._seq.get(topic, 0) + 1
        self._seq[topic] = seq
        msg.sender, msg.seq = self.sender, seq
        return msg
