"""Level 3 benchmark: ``proprio_step_us``, one 100 Hz step of the proprio core, everything
included — decoding the physics state, the filter step (walls, action, covariance), the
ball predictions for level 2, building and encoding the command and the belief.

The states are recorded first from a lockstep match of physics and proprio (real play:
serves, bounces, hits), then replayed as payloads into a fresh core; the figure is the
median over rounds of the mean time per state.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.config import Config
from shared.messages import Message, PhysicsState, encode


def record_states(cfg: Config, seconds: float) -> list[bytes]:
    """Encoded physics states of a lockstep match of physics + proprio."""
    from aifpong.lockstep import Lockstep
    from services.physics.core import PhysicsCore
    from services.proprio.core import ProprioCore

    payloads: list[bytes] = []

    def tap(topic: str, msg: Message) -> None:
        if isinstance(msg, PhysicsState):
            payloads.append(encode(msg))

    Lockstep([PhysicsCore(cfg), ProprioCore(cfg)], taps=[tap]).run(lambda: False, seconds)
    return payloads


def replay_us(cfg: Config, payloads: list[bytes]) -> float:
    """Mean microseconds per state for a fresh core: decode, handle, tick, encode."""
    from aifpong.bench.common import replay_seconds
    from services.proprio.core import STATE_TOPIC, ProprioCore

    return replay_seconds(ProprioCore(cfg), STATE_TOPIC, PhysicsState, payloads) * 1e6


def bench_proprio(cfg: Config, quick: bool) -> dict[str, Any]:
    from aifpong.bench.common import oracle_evidence

    cfg = oracle_evidence(cfg)
    payloads = record_states(cfg, 2.0 if quick else 10.0)
    rounds = [replay_us(cfg, payloads) for _ in range(2 if quick else 5)]
    return {"proprio_step_us": float(np.median(rounds))}
