"""The command line: config errors, discovery, lazy imports, and the bus tools over a real
router (echo, hz, monitor), plus the supervisor's restart and stop logic on real processes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
from conftest import Children, free_port, run_aifpong  # tests/ is on sys.path (rootdir conftest)

from aifpong import cli
from aifpong.monitor import GameTally, MonitorState, game_from_stats
from aifpong.up import Child, Supervisor, steady_cpu_cores
from shared.bus import Bus, connected_bus, open_session
from shared.config import Config, load_config
from shared.messages import Info, PhysicsEvent, Stats

ROOT = Path(__file__).resolve().parent.parent
SUBCOMMANDS = ("router", "run", "up", "monitor", "echo", "hz", "sim", "sweep", "bench")


@pytest.fixture
def bus(cfg: Config, router: str) -> Iterator[Bus]:
    """A Bus of this test over the router fixture."""
    with connected_bus(cfg.bus, "test", connect=[router]) as bus:
        yield bus


def wait_line(stream, needle: str, timeout: float = 20.0) -> str:
    """Read lines from a child's pipe until one holds ``needle`` (in a thread: no hang)."""
    found: list[str] = []

    def read() -> None:
        for line in stream:
            if needle in line:
                found.append(line)
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    assert found, f"no line with {needle!r} within {timeout} s"
    return found[0]


# --- the parser and the configuration --------------------------------------------------


def test_help_lists_every_subcommand() -> None:
    result = run_aifpong("--help")
    assert result.returncode == 0
    for name in SUBCOMMANDS:
        assert f"    {name} " in result.stdout, name


def test_version() -> None:
    result = run_aifpong("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == "aifpong 0.1.0"


def test_unknown_config_key_exits_2_naming_it() -> None:
    result = run_aifpong("--set", "bus.no_such_key=1", "monitor", "--once")
    assert result.returncode == 2
    assert "bus.no_such_key" in result.stderr
    assert "Traceback" not in result.stderr


def test_wrong_type_exits_2_naming_the_key_after_the_subcommand() -> None:
    result = run_aifpong("echo", "x", "--set", 'bus.stats_period_s="fast"')
    assert result.returncode == 2
    assert "bus.stats_period_s" in result.stderr


def test_bad_config_file_exits_2_naming_the_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[camera]\neye_rate_hz = -5.0\n")
    result = run_aifpong("--config", str(path), "router")
    assert result.returncode == 2
    assert "camera.eye_rate_hz" in result.stderr


def test_options_before_and_after_the_subcommand_are_merged(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[bus]\nprefix = "fromfile"\n')
    parser = cli.build_parser([])
    argv = ["--config", str(path), "--set", "up.restart_backoff_s=1.5", "up"]
    args = parser.parse_args([*argv, "--set", "up.restart_backoff_max_s=3.0"])
    cli._merge_global_options(args)
    cfg = cli.config_from_args(args)
    assert cfg.bus.prefix == "fromfile"
    assert (cfg.up.restart_backoff_s, cfg.up.restart_backoff_max_s) == (1.5, 3.0)
    assert args.set == args.overrides


def test_services_are_discovered_from_their_node_files() -> None:
    on_disk = sorted(p.parent.name for p in (ROOT / "services").glob("*/node.py"))
    assert cli.known_services() == on_disk


def test_unknown_service_is_refused_listing_the_known_ones() -> None:
    result = run_aifpong("run", "no_such_service")
    assert result.returncode == 2
    assert "unknown service 'no_such_service'" in result.stderr
    for name in cli.known_services():
        assert name in result.stderr


def test_up_refuses_an_unknown_service_before_starting_anything() -> None:
    result = run_aifpong("up", "--services", "no_such_service", "--no-monitor", "--duration", "1")
    assert result.returncode == 2
    assert "no_such_service" in result.stderr
    assert result.stdout == ""


def test_up_refuses_two_players_for_one_paddle() -> None:
    result = run_aifpong(
        "up", "--services", "physics,proprio,baseline", "--no-monitor", "--duration", "1"
    )
    assert result.returncode == 2
    assert "proprio and baseline both command" in result.stderr
    assert result.stdout == ""


@pytest.mark.parametrize(
    ("services", "evidence", "words"),
    [
        ("physics,camera,sensory,proprio", "oracle", "add --set proprio.evidence='fovea'"),
        ("physics,proprio", "fovea", "add camera,sensory to --services"),
    ],
)
def test_up_refuses_a_level_three_that_would_not_hear_level_two(services, evidence, words):
    result = run_aifpong(
        "--set",
        f"proprio.evidence='{evidence}'",
        "up",
        "--services",
        services,
        "--no-monitor",
        "--duration",
        "1",
    )
    assert result.returncode == 2
    assert words in result.stderr
    assert result.stdout == ""


def test_up_refuses_level_four_without_level_three() -> None:
    result = run_aifpong("up", "--services", "physics,intero", "--no-monitor", "--duration", "1")
    assert result.returncode == 2
    assert "intero is started without proprio" in result.stderr


def test_the_intero_node_refuses_counts_it_cannot_use(tmp_path: Path) -> None:
    cut = tmp_path / "cut.npz"
    cut.write_bytes(b"PK\x03\x04 not a whole zip")
    for path, words in ((tmp_path / "none.npz", "no such counts file"), (cut, "not a level 4")):
        result = run_aifpong(
            "--set", f"intero.load_counts='{path}'", "run", "intero", "--duration", "1"
        )
        assert result.returncode != 0
        assert f"intero: cannot start from the counts: {path}" in result.stderr
        assert words in result.stderr and "Traceback" not in result.stderr


def test_the_intero_node_writes_its_counts_when_it_stops(router: str, tmp_path: Path) -> None:
    """Stopped by SIGTERM, level 4 leaves its counts at intero.save_counts, loadable."""
    from services.intero import model as m

    path = tmp_path / "counts.npz"
    save = f"intero.save_counts='{path}'"
    proc = subprocess.Popen(
        [sys.executable, "-m", "aifpong.cli", "--set", save, "run", "intero", "--connect", router],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_line(proc.stderr, "intero running")
    proc.terminate()
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    cfg = load_config()
    assert m.Counts.load(path, m.Bins.of(cfg.physics, cfg.intero)).a.sum() > 0


def test_lazy_subcommands_are_not_imported_for_the_others() -> None:
    code = (
        "import sys; from aifpong import cli; cli.build_parser(['echo']); "
        "lazy = ('aifpong.sim', 'aifpong.match', 'aifpong.lockstep', 'aifpong.bench', "
        "'aifpong.recording', 'mujoco'); "
        "print(sorted(m for m in sys.modules if m.startswith(lazy)))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_no_router_is_a_message_not_a_traceback() -> None:
    result = run_aifpong("echo", "x", "--connect", "tcp/127.0.0.1:1", "--duration", "1")
    assert result.returncode == 1
    assert "aifpong: zenoh:" in result.stderr
    assert "Traceback" not in result.stderr


# --- echo, hz, monitor over a real router ----------------------------------------------


def test_echo_prints_valid_messages_and_counts_garbage(
    router: str, bus: Bus, children: Children
) -> None:
    proc = children.start_text("echo", "tools/**", "--count", "3", "--json", "--connect", router)
    wait_line(proc.stderr, "subscribed to")
    time.sleep(1.0)  # the subscription travels to the router before the first put
    bus.put_raw("tools/a", b"\xc1 not msgpack")
    time.sleep(0.05)
    bus.put_raw("tools/b", b"\x81\xa6schema\xa4nope")  # a map of an unknown schema
    time.sleep(0.05)
    for i in range(3):
        bus.publish(f"tools/{'ab'[i % 2]}", Info(body={"i": i}))
        time.sleep(0.05)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert [(m["key"], m["schema"], m["body"]["i"]) for m in lines] == [
        ("tools/a", "service.info", 0),
        ("tools/b", "service.info", 1),
        ("tools/a", "service.info", 2),
    ]
    assert [m["seq"] for m in lines] == [1, 1, 2]  # per-topic sequence numbers
    assert err.count("bad message on") == 2
    assert "3 messages, 2 bad" in err


def test_hz_measures_a_50_hz_topic(router: str, bus: Bus, children: Children) -> None:
    proc = children.start_text("hz", "tools/tick", "--duration", "3", "--json", "--connect", router)
    wait_line(proc.stderr, "subscribed to")
    time.sleep(0.5)
    end = time.monotonic() + 2.8
    while time.monotonic() < end:
        bus.publish("tools/tick", Info(body={}))
        time.sleep(0.02)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    final = json.loads(out.splitlines()[-1])
    assert final["key"] == "tools/tick"
    assert 35.0 < final["rate_hz"] < 55.0
    # Sent every 20 ms; on a loaded machine two deliveries may bunch up or spread out.
    assert 0.0 < final["min_s"] <= final["max_s"] < 0.5
    assert final["count"] > 80


def _stats(service: str, rate: float, extra: dict | None = None) -> Stats:
    topics = {"x/out": {"dir": "out", "count": 10, "rate_hz": rate, "drops": 0, "bad": 0}}
    return Stats(service=service, rate_hz=rate, uptime_s=3.0, topics=topics, extra=extra or {})


def test_monitor_once_json_reports_stats_and_liveliness(
    cfg: Config, router: str, bus: Bus, children: Children
) -> None:
    bus.declare_token("physics")  # alive, and publishing stats below
    extra = {"score": [3, 1], "hit_rate": 0.75, "hits": 3, "misses": 1}
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.2):
            bus.publish("physics/stats", _stats("physics", 100.0, extra))
            bus.publish("ghost/stats", _stats("ghost", 7.0))  # no token: not alive

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        result = run_aifpong("monitor", "--once", "--json", "--connect", router, timeout=30)
    finally:
        stop.set()
        publisher.join()
    assert result.returncode == 0, result.stderr
    snap = json.loads(result.stdout)
    physics, ghost = snap["services"]["physics"], snap["services"]["ghost"]
    assert physics["alive"] is True and ghost["alive"] is False
    assert physics["rate_hz"] == 100.0 and ghost["rate_hz"] == 7.0
    assert physics["topics"]["x/out"]["rate_hz"] == 100.0
    assert snap["game"] == {
        "score": {"player": 3, "opponent": 1},
        "hit_rate": 0.75,
        "hits": 3,
        "misses": 1,
    }


# --- the monitor's state, pure ---------------------------------------------------------


def _event(kind: str, side: str, score: tuple[int, int]) -> PhysicsEvent:
    import numpy as np

    return PhysicsEvent(
        kind=kind,
        side=side,
        serve=1,
        score_player=score[0],
        score_opponent=score[1],
        ball=np.zeros(4),
    )


def test_game_tally_counts_player_hits_and_misses() -> None:
    tally = GameTally()
    for kind, side, score in [
        ("serve", "none", (0, 0)),
        ("hit", "player", (0, 0)),
        ("hit", "opponent", (0, 0)),
        ("hit", "player", (0, 0)),
        ("point", "player", (1, 0)),
        ("point", "opponent", (1, 1)),
    ]:
        tally.add(_event(kind, side, score))
    assert tally.figures() == {
        "score": {"player": 1, "opponent": 1},
        "hit_rate": 2 / 3,
        "hits": 2,
        "misses": 1,
    }


def test_game_figures_prefer_the_physics_stats_over_events() -> None:
    state = MonitorState(expected=("physics",))
    state.tally.add(_event("point", "opponent", (0, 9)))
    assert state.game()["score"] == {"player": 0, "opponent": 9}
    state.add_stats(_stats("physics", 100.0, {"score": [2, 5], "hit_rate": 0.5}))
    assert state.game()["score"] == {"player": 2, "opponent": 5}
    assert game_from_stats({"score": {"player": 1, "opponent": 0}})["score"]["player"] == 1
    assert game_from_stats({"hits": 3}) is None


def test_a_restarted_world_adds_its_figures_to_the_earlier_ones() -> None:
    """A new physics pid starts its scoreboard at zero: the match is the sum."""
    state = MonitorState(expected=("physics",))
    first = {"score": [2, 1], "hits": 4, "misses": 1, "hit_rate": 0.8, "pid": 10}
    state.add_stats(_stats("physics", 100.0, first))
    state.add_stats(_stats("physics", 100.0, {**first, "score": [3, 1], "hits": 6}))
    restarted = {"score": [0, 1], "hits": 1, "misses": 1, "hit_rate": 0.5, "pid": 11}
    state.add_stats(_stats("physics", 100.0, restarted))
    game = state.game()
    assert game["score"] == {"player": 3, "opponent": 2}
    assert (game["hits"], game["misses"], game["incarnations"]) == (7, 2, 2)
    assert game["hit_rate"] == pytest.approx(7 / 9)


def test_replayed_old_stats_do_not_replace_newer_ones() -> None:
    """A copy of older stats (less uptime, or from a process since replaced) is refused:
    a fuzzer or a replay on the bus cannot roll the monitor's figures back."""
    state = MonitorState(expected=("physics",))

    def stats(pid: int, uptime: float, hits: int) -> Stats:
        extra = {"score": [hits, 0], "hits": hits, "misses": 0, "pid": pid}
        return Stats(service="physics", rate_hz=100.0, uptime_s=uptime, topics={}, extra=extra)

    state.add_stats(stats(10, 5.0, 3))
    state.add_stats(stats(10, 2.0, 1))  # a replay of this process's older stats
    assert state.game()["hits"] == 3
    state.add_stats(stats(11, 1.0, 2))  # a restart
    state.add_stats(stats(10, 6.0, 4))  # a replay from the process that was replaced
    assert state.game()["hits"] == 3 + 2
    assert state.replayed_stats == 2


def test_a_service_whose_stats_stop_is_marked_silent() -> None:
    state = MonitorState(stats_period_s=1.0)
    state.add_stats(_stats("camera", 250.0), now=100.0)
    state.set_alive(["camera"])
    assert state.snapshot(now=101.0)["services"]["camera"]["silent"] is False
    assert state.snapshot(now=104.0)["services"]["camera"]["silent"] is True


# --- the supervisor on real processes --------------------------------------------------


def _crasher(marker: str) -> list[str]:
    return [sys.executable, "-c", f"import sys; sys.exit(3)  # {marker}"]


def _wait_exit(child: Child, timeout: float = 10.0) -> None:
    child.proc.wait(timeout=timeout)


def test_backoff_doubles_up_to_its_maximum_and_counts_restarts() -> None:
    cfg = load_config(overrides=["up.restart_backoff_s=0.5", "up.restart_backoff_max_s=2.0"])
    child = Child("crasher", _crasher("backoff"), cfg.up.restart_backoff_s)
    sup = Supervisor(cfg, [child], log_dir=None)
    try:
        sup.spawn(child)
        delays = []
        for _ in range(4):
            _wait_exit(child)
            now = time.monotonic()
            sup.supervise(now)  # notices the exit: schedules the restart
            delays.append(round(child.restart_at - now, 3))
            sup.supervise(now + delays[-1] - 0.01)  # not yet due
            assert not child.running and child.restart_at is not None
            sup.supervise(now + delays[-1])  # due: restarted
            assert child.proc.poll() is None or child.proc.returncode == 3
        assert delays == [0.5, 1.0, 2.0, 2.0]
        assert child.restarts == 4
        assert child.exit_codes == [3, 3, 3, 3]
    finally:
        sup.stop_all()


def test_stop_kills_the_whole_group_even_what_ignores_sigterm(tmp_path: Path) -> None:
    marker = f"aifpong-test-stubborn-{os.getpid()}"
    stubborn = (
        "import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        f"subprocess.Popen([sys.executable, '-c', 'import signal, time; "
        f"signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)  # {marker}']); "
        f"time.sleep(60)  # {marker}"
    )
    cfg = load_config()
    child = Child("stubborn", [sys.executable, "-c", stubborn], cfg.up.restart_backoff_s)
    sup = Supervisor(cfg, [child], log_dir=tmp_path)
    sup.grace_s = 0.5
    sup.spawn(child)
    deadline = time.monotonic() + 10
    while len(_with_marker(marker)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(_with_marker(marker)) == 2  # the child and its grandchild
    started = time.monotonic()
    sup.stop_all()
    assert time.monotonic() - started < 3.0
    deadline = time.monotonic() + 5
    while _with_marker(marker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _with_marker(marker) == []
    assert (tmp_path / "stubborn.log").exists()


def _with_marker(marker: str) -> list[int]:
    found = []
    for proc in psutil.process_iter(["pid", "cmdline", "status"]):
        cmdline = " ".join(proc.info["cmdline"] or [])
        if marker in cmdline and proc.info["status"] != psutil.STATUS_ZOMBIE:
            found.append(proc.info["pid"])
    return found


def test_router_carries_messages_and_stops_cleanly_on_sigterm(
    cfg: Config, children: Children
) -> None:

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = children.start_text("router", "--listen", endpoint)
    wait_line(proc.stderr, "router listening")
    sessions = [open_session(cfg.bus, connect=[endpoint]) for _ in range(2)]
    sender, receiver = (Bus(s, cfg.bus.prefix, f"side{i}") for i, s in enumerate(sessions))
    try:
        tap = receiver.tap("tools/ping")
        time.sleep(0.5)
        sender.publish("tools/ping", Info(body={"n": 1}))
        deadline = time.monotonic() + 5
        items = []
        while not items and time.monotonic() < deadline:
            items = tap.drain()
            time.sleep(0.02)
        assert [key for key, *_ in items] == ["tools/ping"]
    finally:
        for bus, session in zip((sender, receiver), sessions, strict=True):
            bus.close()
            session.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert "router closed" in proc.stderr.read()


def test_steady_cpu_cores_is_per_process_and_none_across_a_restart() -> None:
    """Cores between two samples of the same process; None where the pid changed (a
    restart: its CPU clock began again), the process was gone, or it was not sampled."""
    before = {"physics": (10, 1.0, 100.0), "camera": (11, 2.0, 100.0), "up": (9, 0.5, 100.0)}
    after = {
        "physics": (10, 1.5, 110.0),
        "camera": (12, 0.2, 110.0),  # restarted
        "up": (9, None, 110.0),  # gone
        "intero": (13, 3.0, 110.0),  # not sampled before
    }
    cores = steady_cpu_cores(before, after)
    assert cores == {"physics": pytest.approx(0.05), "camera": None, "up": None, "intero": None}
