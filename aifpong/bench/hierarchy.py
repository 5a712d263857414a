"""The sensorimotor latency along the hierarchy, from a real-time run over a real router.

physics, camera, sensory, proprio (fovea evidence) and intero run as subprocesses; this
process taps their topics and pairs messages by the sim-time stamps they carry, each
message timed by its publisher's timestamp (one clock: the machine's):

- ``camera``: a physics state at t0 -> the first foveal sample of the frame rendered from
  it (``camera/fovea`` with frame_t = t0);
- ``sensory``: that sample -> the level 2 belief whose finding came from the frame
  (``sensory/belief`` with sample_t = t0; it waits for the fixation to end);
- ``proprio``: that belief -> the first level 3 belief holding the sighting
  (``proprio/belief`` with t - evidence_age_s = t0);
- ``motor``: that level 3 belief (t1) -> the first physics state with its command in force
  (``physics/state`` with cmd_t >= t1);
- ``sensorimotor``: the state at t0 -> that state: the world as photographed to the world
  moved by what the photograph showed (the sum of the four, end to end);
- ``intero``: a level 3 belief at t -> level 4's belief of it (``intero/belief`` at t), and
  ``intero_to_proprio``: that -> the next level 3 belief steering by it.

Each figure is ``latency_<hop>_ms_p50`` / ``_p99`` (wall ms); the first seconds, while the
services start and before every topic has spoken, are left out.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from shared.config import Config
from shared.messages import (
    Fovea,
    InteroBelief,
    MessageError,
    PhysicsState,
    ProprioBelief,
    SensoryBelief,
    decode,
)

SERVICES = ("physics", "camera", "sensory", "proprio", "intero")
TOPICS = {
    "physics/state": PhysicsState,
    "camera/fovea": Fovea,
    "sensory/belief": SensoryBelief,
    "proprio/belief": ProprioBelief,
    "intero/belief": InteroBelief,
}
HOPS = ("camera", "sensory", "proprio", "motor", "sensorimotor", "intero", "intero_to_proprio")
SETTLE_S = 1.0  # after every topic has first spoken, before pairing starts


def _key(t: float) -> float:
    """Sim times as keys: stamps derived by subtraction (t - age) round to the same key."""
    return round(t, 6)


@dataclasses.dataclass
class Timeline:
    """Each tapped message with its publish wall time, by topic, in arrival order."""

    by_topic: dict[str, list[tuple[float, Any]]]

    @classmethod
    def of(cls, items: list[tuple[str, bytes, float, Any]]) -> Timeline:
        """From tap items (key, payload, receive wall, publisher timestamp); undecodable
        payloads are left out."""
        by_topic: dict[str, list[tuple[float, Any]]] = {topic: [] for topic in TOPICS}
        for key, payload, received, stamp in items:
            schema = TOPICS.get(key)
            if schema is None:
                continue
            try:
                msg = decode(payload, schema)
            except MessageError:
                continue
            wall = stamp.get_time().timestamp() if stamp is not None else received
            by_topic[key].append((wall, msg))
        for rows in by_topic.values():
            rows.sort(key=lambda row: row[0])
        return cls(by_topic)

    def start(self) -> float:
        """Wall time from which every topic has spoken (plus SETTLE_S)."""
        firsts = [rows[0][0] for rows in self.by_topic.values() if rows]
        if len(firsts) < len(TOPICS):
            silent = [topic for topic, rows in self.by_topic.items() if not rows]
            raise RuntimeError(f"no messages on {', '.join(silent)}: did every service start?")
        return max(firsts) + SETTLE_S


def hop_latencies(timeline: Timeline) -> dict[str, list[float]]:
    """Wall milliseconds of every hop (see the module docstring) from the settled part."""
    start = timeline.start()
    rows = timeline.by_topic
    states = rows["physics/state"]
    state_wall = {_key(m.t): w for w, m in states}
    first_fovea: dict[float, float] = {}
    for w, m in rows["camera/fovea"]:
        first_fovea.setdefault(_key(m.frame_t), w)
    level3_by_evidence: dict[float, tuple[float, ProprioBelief]] = {}
    for w, m in rows["proprio/belief"]:
        level3_by_evidence.setdefault(_key(m.t - m.evidence_age_s), (w, m))
    cmd_times = np.array([m.cmd_t for _, m in states])
    out: dict[str, list[float]] = {hop: [] for hop in HOPS}
    for w_s, s in rows["sensory/belief"]:
        t0 = _key(s.sample_t)
        if w_s < start or t0 not in state_wall or t0 not in first_fovea:
            continue
        found = level3_by_evidence.get(t0)
        if found is None:
            continue
        w_p, p = found
        in_force = np.flatnonzero(cmd_times >= p.t - 1e-9)
        if not len(in_force):
            continue
        w_m = states[in_force[0]][0]
        out["camera"].append(first_fovea[t0] - state_wall[t0])
        out["sensory"].append(w_s - first_fovea[t0])
        out["proprio"].append(w_p - w_s)
        out["motor"].append(w_m - w_p)
        out["sensorimotor"].append(w_m - state_wall[t0])
    _level_four_hops(timeline, start, out)
    return {hop: [1e3 * v for v in values] for hop, values in out.items()}


def _level_four_hops(timeline: Timeline, start: float, out: dict[str, list[float]]) -> None:
    """proprio -> intero (same t) and intero -> the next level 3 belief steering by it."""
    level3 = timeline.by_topic["proprio/belief"]
    level3_wall = {_key(m.t): w for w, m in level3}
    steering = np.array([w for w, m in level3 if m.target_source == "intero"])
    for w_i, i in timeline.by_topic["intero/belief"]:
        w_p = level3_wall.get(_key(i.t))
        if w_i < start or w_p is None:
            continue
        out["intero"].append(w_i - w_p)
        later = steering[np.searchsorted(steering, w_i) :]
        if len(later):
            out["intero_to_proprio"].append(later[0] - w_i)


def summarise(latencies: dict[str, list[float]]) -> dict[str, Any]:
    """latency_<hop>_ms_p50 / _p99 (None for a hop never observed) and the pair counts."""
    out: dict[str, Any] = {}
    for hop, values in latencies.items():
        p50, p99 = np.percentile(values, [50, 99]) if values else (None, None)
        out[f"latency_{hop}_ms_p50"] = None if p50 is None else float(p50)
        out[f"latency_{hop}_ms_p99"] = None if p99 is None else float(p99)
    out["latency_sightings"] = len(latencies["sensorimotor"])
    return out


def bench_hierarchy(cfg: Config, quick: bool, config_args: list[str]) -> dict[str, Any]:
    """The whole hierarchy in real time for 10 s (quick) or 30 s, then the latencies."""
    from aifpong.bench.common import running_services
    from aifpong.vision import ensure_default_model

    ensure_default_model(cfg)  # the sensory service loads it; train it before the clock runs
    args = [*config_args, "--set=proprio.evidence='fovea'"]
    with running_services(cfg, SERVICES, args) as bus:
        taps = [bus.tap(topic) for topic in TOPICS]
        time.sleep(10.0 if quick else 30.0)
        items = [item for tap in taps for item in tap.drain()]
    return summarise(hop_latencies(Timeline.of(items)))
