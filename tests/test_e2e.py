"""End to end: the real services as subprocesses over a real router, and `aifpong up`.

Every child runs in its own session and its whole process group is killed when the test
ends, whatever happened; the `up` tests also check that `up` itself left nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
from conftest import (  # tests/ is on sys.path
    Children,
    free_port,
    run_aifpong,
    small_vision_settings,
)

from shared.bus import Bus, open_session
from shared.config import Config
from shared.messages import MessageError, PhysicsState, Stats, decode
from shared.service import Subscription

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
# The world, the eye and level 3 on the true ball: what the tests of the plumbing run.
SERVICES = ("physics", "camera", "proprio")
ORACLE = ["--set", "proprio.evidence='oracle'"]
START_TIMEOUT_S = 60.0
MEASURE_S = 10.0
# A slow opponent misses now and then, so the score moves within the measured window.
GAME = ["--set", "opponent.speed=0.35"]


@contextlib.contextmanager
def own_bus(cfg: Config, endpoint: str, retry_s: float = 0.0) -> Iterator[Bus]:
    """This test's own Bus on a router (retrying while the router comes up)."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            session = open_session(cfg.bus, connect=[endpoint])
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    bus = Bus(session, cfg.bus.prefix, "e2e")
    try:
        yield bus
    finally:
        bus.close()
        session.close()


def wait_alive(bus: Bus, names: tuple[str, ...], procs: list[subprocess.Popen]) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if set(names) <= set(bus.alive()):
            return
        for proc in procs:
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        time.sleep(0.2)
    pytest.fail(f"not alive within {START_TIMEOUT_S} s: {set(names) - set(bus.alive())}")


def record(taps: dict) -> tuple[dict[str, list], float]:
    """What the taps hear over MEASURE_S from now (earlier samples dropped: every service
    is up), per topic, and the seconds it took."""
    for tap in taps.values():
        tap.drain()
    start = time.monotonic()
    got: dict[str, list] = {topic: [] for topic in taps}
    while time.monotonic() - start < MEASURE_S:
        time.sleep(0.05)
        for topic, tap in taps.items():
            got[topic].extend(tap.drain())
    return got, time.monotonic() - start


def leftovers(marker: str) -> list[str]:
    """Live processes (not zombies) whose command line holds ``marker``."""
    found = []
    for proc in psutil.process_iter(["pid", "cmdline", "status"]):
        cmdline = " ".join(proc.info["cmdline"] or [])
        if marker in cmdline and proc.info["status"] != psutil.STATUS_ZOMBIE:
            found.append(f"{proc.info['pid']}: {cmdline}")
    return found


# --- the services over a router --------------------------------------------------------


def test_services_play_over_the_router(cfg: Config, router: str, children: Children) -> None:
    procs = [children.start(*GAME, *ORACLE, "run", name, "--connect", router) for name in SERVICES]
    with own_bus(cfg, router) as bus:
        taps = {
            topic: bus.tap(topic)
            for topic in ("physics/state", "physics/event", "camera/frame", "camera/fovea")
        }
        stats = bus.subscribe("*/stats", Subscription(Stats, latest=False))
        wait_alive(bus, SERVICES, procs)
        got, elapsed = record(taps)
        alive = bus.alive()
        latest_stats = {msg.service: msg for msg, _ in bus.receive(stats)}

    decoded = {topic: [_decode(item[1]) for item in items] for topic, items in got.items()}
    for topic, msgs in decoded.items():
        assert all(m is not None for m in msgs), f"undecodable payloads on {topic}"

    state_rate = len(got["physics/state"]) / elapsed
    assert abs(state_rate - cfg.physics.state_rate_hz) < 0.15 * cfg.physics.state_rate_hz
    fovea_rate = len(got["camera/fovea"]) / elapsed
    assert fovea_rate > 0.5 * cfg.camera.eye_rate_hz
    frame_rate = len(got["camera/frame"]) / elapsed
    assert frame_rate > 0.5 * cfg.camera.frame_rate_hz

    events = Counter(m.kind for m in decoded["physics/event"])
    assert events["serve"] >= 1 and events["hit"] >= 1, events
    states: list[PhysicsState] = decoded["physics/state"]
    ts = [s.t for s in states]
    assert ts == sorted(ts) and ts[-1] - ts[0] > 0.8 * MEASURE_S  # sim time keeps real time
    first, last = states[0], states[-1]
    assert (last.score_player + last.score_opponent) > (first.score_player + first.score_opponent)
    assert events["point"] >= 1, events
    assert any(s.cmd_fresh for s in states), "physics never saw a fresh agent command"
    # Everything downstream carries the physics sim time (design: t travels in every message).
    assert abs(decoded["camera/fovea"][-1].t - last.t) < 0.5

    assert set(SERVICES) <= set(alive)
    assert set(SERVICES) <= set(latest_stats)
    assert latest_stats["physics"].extra["pid"] == procs[0].pid


def _decode(payload: bytes):
    try:
        return decode(payload)
    except MessageError:
        return None


# --- aifpong up ------------------------------------------------------------------------


def _up_args(port: int, duration: float, settings: list[str], up: list[str]) -> list[str]:
    endpoint = f"tcp/127.0.0.1:{port}"
    return [
        "--set",
        f'bus.connect=["{endpoint}"]',
        *GAME,
        *settings,
        "up",
        *up,
        "--duration",
        str(duration),
        "--no-monitor",
        "--listen",
        endpoint,
    ]


def _summary(proc: subprocess.Popen, timeout: float) -> tuple[dict[str, Any], str]:
    out, err = proc.communicate(timeout=timeout)
    err_text = err.decode(errors="replace")
    assert proc.returncode == 0, err_text[-3000:]
    lines = out.decode().splitlines()
    assert len(lines) == 1, f"stdout is not one JSON line: {out[:500]!r}"
    return json.loads(lines[0]), err_text


def _assert_no_leftovers(port: int) -> None:
    deadline = time.monotonic() + 5
    while leftovers(str(port)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert leftovers(str(port)) == []


def test_up_runs_for_its_duration_and_prints_a_summary(
    cfg: Config, children: Children, small_vision_model, tmp_path: Path
) -> None:
    """`aifpong up` with its defaults: the world and the whole hierarchy from vision (the
    sensory node reading a small model from a file)."""
    port = free_port()
    model_file = small_vision_model[0].save(tmp_path / "vision.npz")
    settings = small_vision_settings(model_file)
    proc = children.start(*_up_args(port, 8, settings, []), stdout=subprocess.PIPE)
    summary, err = _summary(proc, timeout=START_TIMEOUT_S + 40)

    assert summary["ok"] is True
    assert 8.0 <= summary["duration_s"] < 9.0
    assert set(summary["score"]) == {"player", "opponent"}
    assert summary["score"]["player"] + summary["score"]["opponent"] >= 1  # a point in 8 s
    assert summary["hits"] >= 1
    assert 0.0 <= summary["hit_rate"] <= 1.0
    whole = ["physics", "camera", "sensory", "proprio", "intero"]
    assert sorted(summary["services"]) == sorted(cfg.up.services) == sorted(whole)
    for name, service in summary["services"].items():
        assert service["alive"] is True, name
        assert service["restarts"] == 0, (name, err[-2000:])
        assert service["rate_hz"] > 0, name
    # What each service publishes, at its rate (the loop may tick more often than it says).
    out = {name: service["out_hz"] for name, service in summary["services"].items()}
    assert out["physics"]["physics/state"] > 0.8 * 100.0
    assert out["proprio"]["proprio/belief"] > 0.8 * 100.0
    assert out["proprio"]["physics/cmd/paddle"] > 0.8 * 100.0
    assert 0.1 < summary["cpu_cores"] <= psutil.cpu_count()
    assert summary["cpu_seconds"] == pytest.approx(
        summary["cpu_cores"] * summary["wall_s"], rel=1e-6
    )
    # Per process in the steady state: each service its share; they and `up` sum up.
    steady = {name: service["cpu_cores"] for name, service in summary["services"].items()}
    assert all(0.0 < cores <= psutil.cpu_count() for cores in steady.values()), steady
    assert steady["camera"] > steady["physics"]  # it renders; physics only steps
    assert summary["steady_cpu_cores"] == pytest.approx(
        sum(steady.values()) + summary["up_cpu_cores"], rel=1e-9
    )
    _assert_no_leftovers(port)
    assert leftovers("aifpong.cli run") == []


def test_up_restarts_a_killed_service(cfg: Config, children: Children) -> None:
    port = free_port()
    up = ["--services", ",".join(SERVICES)]
    proc = children.start(*_up_args(port, 14, ORACLE, up), stdout=subprocess.PIPE)
    with own_bus(cfg, f"tcp/127.0.0.1:{port}", retry_s=20) as bus:
        stats = bus.subscribe("physics/stats", Subscription(Stats, latest=True))
        deadline = time.monotonic() + START_TIMEOUT_S
        victim = None
        while victim is None and time.monotonic() < deadline:
            assert proc.poll() is None, "up ended before physics reported"
            for msg, _ in bus.receive(stats):
                victim = msg.extra["pid"]
            time.sleep(0.1)
        assert victim is not None, "no physics stats"
        kids = {p.pid for p in psutil.Process(proc.pid).children(recursive=True)}
        assert victim in kids  # the pid physics reports is one of up's children
        os.kill(victim, signal.SIGKILL)
        summary, err = _summary(proc, timeout=60)

    physics = summary["services"]["physics"]
    assert physics["restarts"] >= 1, err[-2000:]
    assert -signal.SIGKILL in physics["exit_codes"]
    assert physics["alive"] is True
    assert physics["pid"] != victim
    assert summary["services"]["camera"]["restarts"] == 0
    _assert_no_leftovers(port)


def test_level_three_plays_over_the_router(cfg: Config, router: str, children: Children) -> None:
    """physics + proprio as subprocesses: level 3 alone returns balls, its belief comes at the
    state rate and holds the ball within a centimetre, and its commands reach the world fresh."""
    names = ("physics", "proprio")
    procs = [children.start(*GAME, *ORACLE, "run", name, "--connect", router) for name in names]
    with own_bus(cfg, router) as bus:
        taps = {t: bus.tap(t) for t in ("physics/state", "physics/event", "proprio/belief")}
        wait_alive(bus, names, procs)
        got, elapsed = record(taps)
    decoded = {topic: [_decode(item[1]) for item in items] for topic, items in got.items()}
    assert all(m is not None for msgs in decoded.values() for m in msgs)
    beliefs, states = decoded["proprio/belief"], decoded["physics/state"]
    assert len(beliefs) / elapsed > 0.8 * cfg.proprio.rate_hz
    hits = [e for e in decoded["physics/event"] if e.kind == "hit" and e.side == "player"]
    assert hits, "level 3 never returned the ball"
    assert sum(s.cmd_fresh for s in states) > 0.9 * len(states)
    truth = {s.t: s.ball[:2] for s in states}
    errors = [np.hypot(*(b.mean[:2] - truth[b.t])) for b in beliefs if b.t in truth]
    assert len(errors) > 0.8 * len(beliefs) and np.median(errors) < 0.01


def play_with_vision(
    cfg: Config,
    router: str,
    children: Children,
    model: Any,
    tmp_path: Path,
    names: tuple[str, ...],
    topics: tuple[str, ...],
) -> tuple[dict[str, list], float]:
    """Start ``names`` as subprocesses with fovea evidence, the sensory node reading
    ``model`` from a file; once all are alive, what ``topics`` carried over MEASURE_S,
    decoded (every payload must decode), and the seconds it took."""
    model_file = model.save(tmp_path / "vision.npz")
    extra = [*small_vision_settings(model_file), "--set", "proprio.evidence='fovea'"]
    procs = [children.start(*GAME, *extra, "run", name, "--connect", router) for name in names]
    with own_bus(cfg, router) as bus:
        taps = {t: bus.tap(t) for t in topics}
        wait_alive(bus, names, procs)
        got, elapsed = record(taps)
    decoded = {topic: [_decode(item[1]) for item in items] for topic, items in got.items()}
    assert all(m is not None for msgs in decoded.values() for m in msgs)
    return decoded, elapsed


def test_levels_one_to_three_run_over_the_router(
    cfg: Config, router: str, children: Children, small_vision_model, tmp_path: Path
) -> None:
    """physics, camera, sensory and proprio (fovea evidence) as subprocesses, the sensory
    node reading a small model from a file: level 2 decides at its 25 Hz, commands the eye
    at 250 Hz, the camera follows its acuity, level 3 hears from it, and the gaze follows
    the ball: over half the fixations in play find it, and level 3's believed ball lies
    within 0.1 m of the true one (median over its beliefs in play, matched by sim time)."""
    names = ("physics", "camera", "sensory", "proprio")
    topics = ("sensory/belief", "camera/cmd/eye", "camera/fovea", "proprio/belief", "physics/state")
    decoded, elapsed = play_with_vision(
        cfg, router, children, small_vision_model[0], tmp_path, names, topics
    )
    assert len(decoded["sensory/belief"]) / elapsed > 0.8 * cfg.sensory.mdp_rate_hz
    assert len(decoded["camera/cmd/eye"]) / elapsed > 0.8 * cfg.sensory.rate_hz
    chosen = {b.acuity for b in decoded["sensory/belief"]}
    sampled = {f.acuity for f in decoded["camera/fovea"]}
    assert chosen <= sampled | {cfg.camera.initial_acuity}  # the eye samples as told
    assert len(decoded["proprio/belief"]) / elapsed > 0.8 * cfg.proprio.rate_hz
    states = {round(m.t, 3): m for m in decoded["physics/state"]}
    # A fixation's time is level 2's own clock; the frame its finding came from is a state's.
    in_play = [b for b in decoded["sensory/belief"] if _state_at(states, b.sample_t, "in_play")]
    found = np.mean([b.what[1] >= 0.5 for b in in_play])
    errors = [
        np.hypot(*(b.mean[:2] - states[round(b.t, 3)].ball[:2]))
        for b in decoded["proprio/belief"]
        if _state_at(states, b.t, "in_play")
    ]
    print(
        f"\nfixations finding the ball {found:.2f}, level 3 error median {np.median(errors):.3f} m"
    )
    assert len(in_play) > 50 and found > 0.5
    assert np.median(errors) < 0.1


def test_the_whole_hierarchy_plays_over_the_router(
    cfg: Config, router: str, children: Children, small_vision_model, tmp_path: Path
) -> None:
    """All five services as subprocesses (physics, camera, sensory, proprio with fovea
    evidence, intero): level 4 speaks at its rate, level 3 steers by its target, and the
    player returns the ball."""
    names = ("physics", "camera", "sensory", "proprio", "intero")
    topics = ("intero/belief", "proprio/belief", "physics/event")
    decoded, elapsed = play_with_vision(
        cfg, router, children, small_vision_model[0], tmp_path, names, topics
    )
    assert len(decoded["intero/belief"]) / elapsed > 0.8 * cfg.intero.rate_hz
    steered = [b.target_source == "intero" for b in decoded["proprio/belief"]]
    assert len(steered) > 0.8 * cfg.proprio.rate_hz * elapsed and np.mean(steered) > 0.9
    hits = [e for e in decoded["physics/event"] if e.kind == "hit" and e.side == "player"]
    assert hits, "the hierarchy never returned the ball"


def _state_at(states: dict, t: float, field: str) -> bool:
    """The field of the physics state stamped t (to the ms), False when none was heard."""
    state = states.get(round(t, 3))
    return bool(state is not None and getattr(state, field))


def test_the_sensory_node_refuses_a_missing_model_saying_what_to_do(tmp_path: Path) -> None:
    missing = tmp_path / "none.npz"
    result = run_aifpong(
        "--set", f"vision.model_path='{missing}'", "run", "sensory", "--duration", "1"
    )
    assert result.returncode != 0
    assert "no vision model" in result.stderr and "aifpong vision train" in result.stderr


def test_the_sensory_node_refuses_a_model_of_another_configuration(
    small_vision_model, tmp_path: Path
) -> None:
    """The small model, read under the default config (other training keys): refused,
    naming both hashes and what to do, never used silently."""
    model_file = small_vision_model[0].save(tmp_path / "vision.npz")
    result = run_aifpong(
        "--set", f"vision.model_path='{model_file}'", "run", "sensory", "--duration", "1"
    )
    assert result.returncode != 0
    assert "trained under another configuration" in result.stderr, result.stderr[-2000:]
    assert small_vision_model[0].meta["config_hash"] in result.stderr
    assert "aifpong vision train" in result.stderr


def test_the_sensory_node_refuses_a_truncated_model(small_vision_model, tmp_path: Path) -> None:
    model_file = small_vision_model[0].save(tmp_path / "vision.npz")
    data = model_file.read_bytes()
    model_file.write_bytes(data[: len(data) // 2])
    result = run_aifpong(
        "--set", f"vision.model_path='{model_file}'", "run", "sensory", "--duration", "1"
    )
    assert result.returncode != 0
    assert "cannot read the vision model" in result.stderr, result.stderr[-2000:]
