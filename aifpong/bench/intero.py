"""Level 4 benchmark: ``intero_step_ms``, one step of the intero core, everything included —
decoding level 3's belief, the BMR of it onto the coarse states, exact state inference,
learning the counts, G of every policy over the horizon, encoding ``intero/belief``.

Level 3's beliefs are recorded first from a lockstep match of physics, proprio (oracle
evidence) and intero (real play), then replayed at level 4's rate into a fresh core; the
figure is the median over rounds of the mean time per step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.config import Config
from shared.messages import Message, ProprioBelief, encode


def record_beliefs(cfg: Config, seconds: float) -> list[bytes]:
    """Encoded level 3 beliefs, one per level 4 step, of a lockstep match."""
    from aifpong.lockstep import Lockstep
    from services.intero.core import InteroCore
    from services.physics.core import PhysicsCore
    from services.proprio.core import ProprioCore

    payloads: list[bytes] = []
    period = 1.0 / cfg.intero.rate_hz

    def tap(topic: str, msg: Message) -> None:
        if isinstance(msg, ProprioBelief) and msg.t >= len(payloads) * period - 1e-9:
            payloads.append(encode(msg))

    cores = [PhysicsCore(cfg), ProprioCore(cfg), InteroCore(cfg)]
    Lockstep(cores, taps=[tap]).run(lambda: False, seconds)
    return payloads


def replay_ms(cfg: Config, payloads: list[bytes]) -> float:
    """Mean milliseconds per step for a fresh core: decode, handle, tick, encode."""
    from aifpong.bench.common import replay_seconds
    from services.intero.core import PROPRIO_TOPIC, InteroCore

    return replay_seconds(InteroCore(cfg), PROPRIO_TOPIC, ProprioBelief, payloads) * 1e3


def bench_intero(cfg: Config, quick: bool) -> dict[str, Any]:
    from aifpong.bench.common import oracle_evidence

    cfg = oracle_evidence(cfg)
    payloads = record_beliefs(cfg, 4.0 if quick else 20.0)
    rounds = [replay_ms(cfg, payloads) for _ in range(2 if quick else 5)]
    return {"intero_step_ms": float(np.median(rounds))}
