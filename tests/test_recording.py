"""Recordings: the MCAP format (channels, schemas, payloads byte for byte), reading a file cut
short, `aifpong record` then `aifpong replay` over real routers, `sim --record`, and the
command line's errors."""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import Children, in_process_router, make_state, run_aifpong
from mcap.reader import make_reader

from aifpong import cli, match, sim
from aifpong.recording.files import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    ReadStats,
    Record,
    Recorder,
    RecordingError,
    info,
    read_messages,
    read_metadata,
    read_records,
)
from shared.bus import Bus, connected_bus
from shared.config import Config, load_config
from shared.messages import EyeCmd, PaddleCmd, PhysicsState, encode

GARBAGE = b"\xc1 not msgpack \x00\xff"
TIMING_TOLERANCE_S = 0.02


def _payloads() -> list[tuple[str, bytes]]:
    """A known sequence of (key, payload): states, eye commands and garbage, interleaved."""
    out = []
    for i in range(30):
        if i % 3 == 0:
            out.append(("physics/state", encode(make_state(i * 0.01, ball=(0.1 * i, 0.02)))))
        elif i % 3 == 1:
            out.append(("camera/cmd/eye", encode(EyeCmd(t=i * 0.01, vx=i, vy=-i, acuity=2))))
        else:
            out.append(("test/raw", GARBAGE + bytes([i])))
    return out


# --- the file format ----------------------------------------------------------------------


def test_records_come_back_byte_for_byte_in_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    sent = _payloads()
    # Written slightly out of log-time order, as two zenoh threads may deliver them.
    times = [i * 10_000_000 + (3_000_000 if i % 5 == 0 else 0) for i in range(len(sent))]
    with Recorder(path, "aifpong", {"source": "test"}) as rec:
        for (key, payload), t in zip(sent, times, strict=True):
            rec.write(key, payload, t, publish_time_ns=t + 7)
    got = list(read_records(path))
    order = sorted(range(len(sent)), key=lambda i: times[i])
    assert got == [Record(sent[i][0], times[i], times[i] + 7, sent[i][1]) for i in order]
    assert read_metadata(path)["aifpong"] == {"prefix": "aifpong", "source": "test"}


def test_channels_and_schemas_name_the_message_schema(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with Recorder(path, "aifpong") as rec:
        for i, (key, payload) in enumerate(_payloads()):
            rec.write(key, payload, i)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count == 30
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {"physics/state", "camera/cmd/eye", "test/raw"}
    assert all(c.message_encoding == MESSAGE_ENCODING for c in channels.values())
    state = summary.schemas[channels["physics/state"].schema_id]
    assert (state.name, state.encoding) == ("physics.state", SCHEMA_ENCODING)
    described = json.loads(state.data)
    assert described["version"] == PhysicsState.VERSION
    assert [f["name"] for f in described["fields"]][:4] == ["sender", "seq", "t", "ball"]
    assert channels["test/raw"].schema_id == 0  # garbage names no schema
    assert channels["physics/state"].metadata["key"] == "aifpong/physics/state"


def test_key_expressions_select_topics(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with Recorder(path, "aifpong") as rec:
        for i, key in enumerate(["physics/state", "physics/cmd/paddle", "camera/frame", "a/b"]):
            rec.write(key, encode(PaddleCmd(vy=0.5)), i)

    def keys(exprs: list[str] | None) -> list[str]:
        return [r.key for r in read_records(path, exprs)]

    assert (
        keys(None) == keys(["**"]) == ["physics/state", "physics/cmd/paddle", "camera/frame", "a/b"]
    )
    assert keys(["physics/*"]) == ["physics/state"]
    assert keys(["physics/**"]) == ["physics/state", "physics/cmd/paddle"]
    assert keys(["*/frame", "a/*"]) == ["camera/frame", "a/b"]
    with pytest.raises(RecordingError, match="not a valid key expression"):
        read_records(path, ["physics//state"])


def test_read_messages_decodes_and_counts_what_does_not(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with Recorder(path, "aifpong") as rec:
        for i, (key, payload) in enumerate(_payloads()):
            rec.write(key, payload, 2_000_000_000 + i * 10_000_000)
    stats = ReadStats()
    got = list(read_messages(path, stats=stats))
    assert len(got) == 20 and stats.undecodable == 10 and stats.records == 30
    key, t, msg = got[0]
    assert (key, t) == ("physics/state", 2.0) and isinstance(msg, PhysicsState)
    assert np.allclose(msg.ball[:2], [0.0, 0.02])
    assert stats.complete and stats.unreadable_bytes == 0


def test_info_counts_rates_and_bytes(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with Recorder(path, "aifpong") as rec:
        for i in range(101):  # 100 Hz for 1 s
            rec.write("physics/state", encode(make_state(i / 100)), i * 10_000_000)
        rec.write("test/raw", GARBAGE, 500_000_000)
    s = info(path)
    assert s["complete"] and s["messages"] == 102 and s["duration_s"] == pytest.approx(1.0)
    state = s["topics"]["physics/state"]
    assert state["count"] == 101 and state["rate_hz"] == pytest.approx(100.0)
    assert state["schema"] == "physics.state" and state["schema_version"] == 1
    assert s["topics"]["test/raw"] == {
        **s["topics"]["test/raw"],
        "schema": None,
        "count": 1,
        "rate_hz": None,
        "bytes": len(GARBAGE),
    }


def test_a_file_cut_anywhere_yields_every_whole_message(tmp_path: Path) -> None:
    """Cut the file at every offset, from its end down to nothing: each cut reads without
    raising and yields exactly the messages whose records lie wholly before it."""
    path = tmp_path / "cut.mcap"
    sent = _payloads()[:12]
    ends = []
    with Recorder(path, "aifpong") as rec:
        for i, (key, payload) in enumerate(sent):
            rec.write(key, payload, i * 1000)
            rec.flush()
            ends.append(path.stat().st_size)  # where this message's record ends
    whole = [p for _, p in sent]
    full = path.stat().st_size
    for cut in range(full, -1, -1):
        os.truncate(path, cut)
        stats = ReadStats()
        got = [r.payload for r in read_records(path, stats=stats)]
        expected = sum(end <= cut for end in ends)
        assert got == whole[:expected], f"cut at {cut}"
        assert stats.unreadable_bytes <= cut and stats.complete == (cut == full)
        if cut % 5 == 0:  # the decoding reader on top, at a fifth of the cuts
            decodable = sum(key != "test/raw" for key, _ in sent[:expected])
            assert len(list(read_messages(path))) == decodable
    assert info(path)["messages"] == 0  # an empty file: a recording cut before it began


# --- record and replay over real routers ----------------------------------------------------


def _wait_line(stream, needle: str, timeout: float = 20.0) -> None:
    """Read a child's pipe until a line holds ``needle`` (in a thread: no hang)."""
    found = threading.Event()

    def read() -> None:
        for line in stream:
            if needle in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    assert found.wait(timeout), f"no line with {needle!r} within {timeout} s"


@pytest.fixture
def second_router(cfg: Config) -> Iterator[str]:
    """Another router, for the replay: nothing of the recording session reaches it."""
    with in_process_router(cfg) as endpoint:
        yield endpoint


def _publish(bus: Bus, sent: list[tuple[str, bytes]], gaps_s: list[float]) -> list[float]:
    """Put each payload after its gap; the monotonic time of each put."""
    times = []
    start = time.monotonic()
    due = start
    for (key, payload), gap in zip(sent, gaps_s, strict=True):
        due += gap
        time.sleep(max(due - time.monotonic(), 0.0))
        times.append(time.monotonic())
        bus.put_raw(key, payload)
    return times


def _replay_into(cfg: Config, router: str, path: Path, *options: str) -> tuple[list, dict]:
    """Run `aifpong replay` to completion onto ``router``; what a subscriber there got,
    as (key, payload, receive wall time), and the replay's summary."""
    with connected_bus(cfg.bus, "test", connect=[router]) as bus:
        tap = bus.tap("**")
        time.sleep(0.3)
        result = run_aifpong("replay", str(path), "--connect", router, *options, timeout=60)
        time.sleep(0.2)
        got = [(key, payload, wall) for key, payload, wall, _ in tap.drain()]
    assert result.returncode == 0, result.stderr
    return got, json.loads(result.stdout.splitlines()[-1])


def test_record_then_replay_reproduces_payloads_and_timing(
    cfg: Config, router: str, second_router: str, children: Children, tmp_path: Path
) -> None:
    out = tmp_path / "bus.mcap"
    proc = children.start_text("record", str(out), "--connect", router)
    _wait_line(proc.stderr, "record: recording")
    time.sleep(1.0)  # the subscription travels to the router before the first put
    sent = _payloads()
    gaps = [(0.01, 0.04, 0.025)[i % 3] for i in range(len(sent))]
    with connected_bus(cfg.bus, "test", connect=[router]) as bus:
        put_at = _publish(bus, sent, gaps)
        time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)  # closes the file cleanly
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.splitlines()[-1])
    assert summary["messages"] == len(sent) and summary["drops"] == 0

    s = info(out)
    assert s["complete"] and {k: t["count"] for k, t in s["topics"].items()} == {
        "physics/state": 10,
        "camera/cmd/eye": 10,
        "test/raw": 10,
    }
    records = list(read_records(out))
    assert [(r.key, r.payload) for r in records] == sent
    logged = np.array([r.log_time_ns for r in records]) / 1e9
    assert np.abs(np.diff(logged) - np.diff(put_at)).max() < TIMING_TOLERANCE_S
    published = np.array([r.publish_time_ns for r in records]) / 1e9
    assert np.all(logged - published > -0.001) and np.all(logged - published < 0.5)

    got, played = _replay_into(cfg, second_router, out)
    assert [(key, payload) for key, payload, _ in got] == sent
    arrived = np.array([wall for _, _, wall in got])
    assert np.abs(np.diff(arrived) - np.diff(logged)).max() < TIMING_TOLERANCE_S
    assert played["messages"] == len(sent) and not played["interrupted"]

    got, played = _replay_into(cfg, second_router, out, "--rate", "4", "--keys", "physics/*")
    states = [(k, p) for k, p in sent if k == "physics/state"]
    assert [(key, payload) for key, payload, _ in got] == states
    arrived = np.array([wall for _, _, wall in got])
    wanted = np.diff(logged[[i for i, (k, _) in enumerate(sent) if k == "physics/state"]]) / 4
    assert np.abs(np.diff(arrived) - wanted).max() < TIMING_TOLERANCE_S
    assert played["topics"] == {"physics/state": 10}


# --- sim --record ---------------------------------------------------------------------------


def test_sim_record_writes_every_message_at_sim_time(tmp_path: Path) -> None:
    out = tmp_path / "sim.mcap"
    result = run_aifpong(
        "sim", "--agent", "aif", "--vision", "fovea", "--serves", "1", "--json",
        "--record", str(out), timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    run = json.loads(result.stdout.splitlines()[-1])
    s = info(out)
    assert s["complete"] and s["messages"] == run["messages"] == run["record"]["messages"]
    rates = {key: t["rate_hz"] for key, t in s["topics"].items()}
    expected = {
        "physics/state": 100.0,
        "physics/cmd/paddle": 100.0,
        "proprio/belief": 100.0,
        "camera/fovea": 250.0,
        "camera/cmd/eye": 250.0,
        "camera/frame": sim.RECORD_FRAME_RATE_HZ,
        "sensory/belief": 25.0,
        "intero/belief": 5.0,
    }
    for key, rate in expected.items():
        assert rates[key] == pytest.approx(rate, rel=0.02), key
    assert "physics/event" in rates
    assert s["duration_s"] == pytest.approx(run["sim_seconds"], abs=0.01)
    stats = ReadStats()
    for _, t, msg in read_messages(out, ["physics/state"], stats):
        assert t == pytest.approx(msg.t, abs=1e-9)  # the world publishes at its own time
    assert stats.undecodable == 0
    all_stats = ReadStats()
    assert sum(1 for _ in read_messages(out, stats=all_stats)) == run["messages"]
    assert all_stats.undecodable == 0
    meta = s["metadata"]["aifpong"]
    assert meta["source"] == meta["clock"] == "sim" and meta["agent"] == "aif"
    assert json.loads(meta["config"])["camera"]["frame_rate_hz"] == sim.RECORD_FRAME_RATE_HZ


def _sim_args(tmp_path: Path, overrides: list[str], config_text: str | None) -> argparse.Namespace:
    config = None
    if config_text is not None:
        config = tmp_path / "user.toml"
        config.write_text(config_text)
    return argparse.Namespace(config=config, overrides=overrides)


@pytest.mark.parametrize(
    ("overrides", "config_text", "rate"),
    [
        ([], None, sim.RECORD_FRAME_RATE_HZ),
        (["camera.frame_rate_hz=10"], None, 10.0),
        ([], "[camera]\nframe_rate_hz = 2.0\n", 2.0),
        (["physics.seed=3"], "[camera]\neye_speed = 5.0\n", sim.RECORD_FRAME_RATE_HZ),
    ],
)
def test_sim_record_raises_the_frame_rate_unless_it_was_set(
    tmp_path: Path, overrides: list[str], config_text: str | None, rate: float
) -> None:
    args = _sim_args(tmp_path, overrides, config_text)
    cfg = load_config(args.config, overrides)
    got = sim._for_recording(cfg, args, match.AIF_AGENT, match.LEVELS)
    assert got.camera.frame_rate_hz == rate


# --- errors ---------------------------------------------------------------------------------


def test_info_on_a_missing_or_foreign_file_is_a_message(tmp_path: Path) -> None:
    result = run_aifpong("info", str(tmp_path / "nothing.mcap"))
    assert result.returncode == 2 and "no such file" in result.stderr
    assert "Traceback" not in result.stderr
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    assert cli.main(["info", str(text)]) == 2
    assert cli.main(["replay", str(text), "--connect", "tcp/127.0.0.1:1"]) == 2
    assert cli.main(["info", str(tmp_path)]) == 2


@pytest.mark.parametrize("rate", ["0", "-2", "abc", "nan", "inf"])
def test_replay_refuses_a_bad_rate(tmp_path: Path, rate: str, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        cli.main(["replay", str(tmp_path / "x.mcap"), "--rate", rate])
    assert stop.value.code == 2 and "--rate" in capsys.readouterr().err


def test_record_refuses_a_missing_folder_and_a_bad_key(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "no" / "such" / "out.mcap"
    assert cli.main(["record", str(missing), "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = ["record", str(tmp_path / "x.mcap"), "--keys", "a//b", "--connect", "tcp/127.0.0.1:1"]
    assert cli.main(bad) == 2
    assert "not a valid key expression" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_sim_refuses_a_recording_it_cannot_write(tmp_path: Path, capsys) -> None:
    assert sim.main(["--record", str(tmp_path / "no" / "x.mcap"), "--serves", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert sim.main(["--compare", "--record", str(tmp_path / "x.mcap")]) == 2
    assert "drop --record" in capsys.readouterr().err
