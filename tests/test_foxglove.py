"""Foxglove: `aifpong export --foxglove` of a real lockstep recording read back and decoded
channel by channel (JSON against its JSON schema, protobuf by the schema's own descriptors),
`aifpong record --foxglove` writing what the export writes, `aifpong foxglove` serving a
real physics node to a WebSocket client speaking Foxglove's protocol, and the messages for
bad input and a missing extra."""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import io
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import SMALL_VISION, Children, make_state
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer
from websockets.sync.client import connect as ws_connect

from aifpong import cli, match
from aifpong.recording import foxglove_convert as fc
from aifpong.recording.files import Recorder, read_messages, read_records
from shared import geometry as geo
from shared import world
from shared.config import load_config
from shared.messages import Frame, InteroBelief, Message, ProprioBelief, Pyramid, decode, encode

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30's server speaks
EXPECTED_TOPICS = {
    "/physics/state",
    "/physics/event",
    "/physics/sense",
    "/physics/score",
    "/physics/cmd/paddle",
    "/camera/frame",
    "/camera/fovea",
    "/camera/cmd/eye",
    "/sensory/belief",
    "/sensory/q_ball",
    "/proprio/belief",
    "/intero/belief",
    "/scene/world",
    "/scene/belief",
    "/scene/intero",
    "/scene/gaze",
}


# --- decoding what Foxglove would read ------------------------------------------------------


_JSON_TYPES = {
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "string": lambda v: isinstance(v, str),
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
}


def check_json(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """Assert value satisfies the parts of JSON Schema our schemas use: type, properties,
    required, items (the jsonschema package is not a dependency)."""
    kind = schema.get("type")
    if kind is not None:
        assert _JSON_TYPES[kind](value), f"{where}: {value!r} is not {kind}"
    for name in schema.get("required", []):
        assert name in value, f"{where}: {name} missing"
    for name, sub in schema.get("properties", {}).items():
        if name in value:
            check_json(value[name], sub, f"{where}.{name}")
    if "items" in schema:
        for i, item in enumerate(value):
            check_json(item, schema["items"], f"{where}[{i}]")


def protobuf_class(name: str, descriptor_set: bytes) -> Any:
    """The message class of ``name`` built from a serialized FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:  # dependencies come first in the SDK's sets
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


class Decoder:
    """Decodes a channel's payloads by its declared schema, as Foxglove would."""

    def __init__(self, encoding: str, schema_name: str, schema_encoding: str, data: bytes):
        self.encoding = encoding
        if schema_encoding == "jsonschema":
            assert encoding == "json"
            self.schema = json.loads(data)
            assert self.schema["title"] == schema_name
        else:
            assert (encoding, schema_encoding) == ("protobuf", "protobuf")
            self.cls = protobuf_class(schema_name, data)

    def __call__(self, payload: bytes) -> Any:
        if self.encoding == "json":
            value = json.loads(payload)
            check_json(value, self.schema)
            return value
        return self.cls.FromString(payload)


def read_foxglove(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a Foxglove MCAP file decoded by its channel's schema: per topic
    (log time ns, decoded message)."""
    out: dict[str, list[tuple[int, Any]]] = {}
    decoders: dict[int, Decoder] = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            decoder = decoders.get(channel.id)
            if decoder is None:
                decoder = decoders[channel.id] = Decoder(
                    channel.message_encoding, schema.name, schema.encoding, schema.data
                )
            out.setdefault(channel.topic, []).append((message.log_time, decoder(message.data)))
    return out


def raw_foxglove(path: Path) -> set[tuple[str, int, bytes]]:
    with open(path, "rb") as fh:
        return {(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages()}


def entity(update: Any, entity_id: str) -> Any:
    (found,) = [e for e in update.entities if e.id == entity_id]
    return found


@contextlib.contextmanager
def own_signals() -> Iterator[None]:
    """Commands run in-process install SIGINT/SIGTERM handlers: give pytest its own back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)


# --- a real recording -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def fovea_run(small_vision_model, tmp_path_factory) -> Path:
    """One serve of the whole hierarchy from vision in lockstep (camera frames included),
    recorded by `sim`'s RecordTap."""
    path = tmp_path_factory.mktemp("foxglove") / "run.mcap"
    cfg = load_config(overrides=SMALL_VISION)
    match.simulate(cfg, "aif", serves=1, seed=0, vision_model=small_vision_model[0], record=path)
    return path


@pytest.fixture(scope="module")
def exported(fovea_run: Path) -> tuple[Path, dict[str, Any]]:
    """The recording exported by the command line, and the summary it printed."""
    out = fovea_run.with_name("fox.mcap")
    stdout, stderr = io.StringIO(), io.StringIO()
    with own_signals(), contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert cli.main(["export", str(fovea_run), "--foxglove", str(out)]) == 0
    assert "0 skipped (did not decode)" in stderr.getvalue()
    return out, json.loads(stdout.getvalue().splitlines()[-1])


def test_export_decodes_every_channel_and_matches_the_recording(fovea_run, exported) -> None:
    out, summary = exported
    got = read_foxglove(out)
    assert set(got) == EXPECTED_TOPICS
    assert summary["undecodable"] == 0 and summary["topics"] == {t: len(v) for t, v in got.items()}
    source: dict[str, dict[int, Message]] = {}
    for record in read_records(fovea_run):
        source.setdefault(record.key, {})[record.log_time_ns] = decode(record.payload)

    def at(key: str, log_ns: int) -> Any:
        return source[key][log_ns]

    # Every message's JSON view, at the recording's own log times.
    for key, messages in source.items():
        topic = fc.json_topic(key, next(iter(messages.values())))
        if topic != "/camera/frame":  # a frame is an image only
            assert sorted(ns for ns, _ in got[topic]) == sorted(messages), key

    states = got["/physics/state"]
    scenes = dict(got["/scene/world"])
    for log_ns, state in states[:: max(1, len(states) // 20)]:
        msg = at("physics/state", log_ns)
        assert state["ball"] == {
            "x": msg.ball[0], "y": msg.ball[1], "vx": msg.ball[2], "vy": msg.ball[3]
        }  # fmt: skip
        assert (state["score_player"], state["score_opponent"]) == (
            msg.score_player,
            msg.score_opponent,
        )
        ball = entity(scenes[log_ns], "ball").spheres[0]
        assert (ball.pose.position.x, ball.pose.position.y) == (msg.ball[0], msg.ball[1])
        assert ball.size.x == pytest.approx(2 * world.BALL_RADIUS)
        player = entity(scenes[log_ns], "player").cubes[0]
        assert player.pose.position.y == msg.player[1]
        assert player.size.y == pytest.approx(2 * world.PADDLE_HALF_LENGTH)
        assert {e.id for e in scenes[log_ns].entities} == {"table", "player", "opponent", "ball"}
    assert got["/physics/event"][0][1]["kind"] == "serve"

    beliefs = dict(got["/scene/belief"])
    for log_ns, belief in got["/proprio/belief"][::25]:
        msg = at("proprio/belief", log_ns)
        assert belief["y_star"] == msg.y_star and belief["free_energy"] == msg.free_energy
        assert belief["ball"]["x"] == msg.mean[0] and belief["mean"] == msg.mean.tolist()
        marker = entity(beliefs[log_ns], "y_star").cubes[0].pose.position
        assert (marker.x, marker.y) == (-1.3, msg.y_star)
        sphere = entity(beliefs[log_ns], "belief_ball").spheres[0].pose.position
        assert (sphere.x, sphere.y) == (msg.mean[0], msg.mean[1])

    for log_ns, intero in got["/intero/belief"]:
        msg = at("intero/belief", log_ns)
        assert intero["y_star"] == msg.y_star and intero["y_star_var"] == msg.y_star_var
        assert intero["q_target"] == msg.q_target.tolist()
    for log_ns, sensory in got["/sensory/belief"][::10]:
        msg = at("sensory/belief", log_ns)
        assert (sensory["fixation"], sensory["acuity"]) == (msg.fixation, msg.acuity)
        assert sensory["eye"] == {"x": msg.eye[0], "y": msg.eye[1]}
    grids = dict(got["/sensory/q_ball"])
    log_ns = got["/sensory/belief"][-1][0]
    grid = grids[log_ns]
    q = np.frombuffer(grid.data, dtype="<f4").reshape(16, 32)
    assert np.array_equal(q[::-1], at("sensory/belief", log_ns).q_ball)  # rows along +y
    corner = grid.pose.position
    assert (corner.x, corner.y) == (-geo.FIELD_HALF_X, -geo.FIELD_HALF_Y)
    assert grid.cell_size.x * grid.column_count == pytest.approx(2 * geo.FIELD_HALF_X)
    assert grid.cell_size.y * 16 == pytest.approx(2 * geo.FIELD_HALF_Y)

    frames = got["/camera/frame"]
    assert frames
    for log_ns, image in frames:
        msg = at("camera/frame", log_ns)
        assert (image.width, image.height, image.step, image.encoding) == (256, 128, 256, "mono8")
        assert image.data == msg.image.tobytes()
    assert len({image.data for _, image in frames}) > 1  # the ball moves between frames

    with open(out, "rb") as fh:
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    assert meta["aifpong"]["source"] == "sim" and meta["aifpong"]["exported_from"] == str(fovea_run)


def test_the_ellipse_and_the_crossing_follow_the_belief(fovea_run) -> None:
    """The 2-sigma ellipse's axes and angle for a known covariance; the crossing marker
    spans +-2 sigma while level 3 has a crossing and is deleted when it has none."""
    _, _, msg = next(m for m in read_messages(fovea_run, ["proprio/belief"]))
    angle = math.radians(30)
    turn = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov = msg.cov.copy()
    cov[:2, :2] = turn @ np.diag([0.1**2, 0.05**2]) @ turn.T
    tilted = dataclasses.replace(
        msg, cov=cov, crossing_known=True, crossing_y=0.3, crossing_var=0.01
    )
    major, minor, got_angle = fc.ellipse_axes(cov[:2, :2])
    assert (major, minor) == (pytest.approx(0.4), pytest.approx(0.2))
    assert math.tan(got_angle) == pytest.approx(math.tan(angle))
    scene = [o for o in fc.convert("proprio/belief", tilted, 5) if o.topic == fc.TOPIC_BELIEF]
    cls = protobuf_class("foxglove.SceneUpdate", scene[0].message.get_schema().data)
    update = cls.FromString(scene[0].message.encode())
    ellipse = entity(update, "belief_ball").spheres[1]
    assert (ellipse.size.x, ellipse.size.y) == (pytest.approx(0.4), pytest.approx(0.2))
    q = ellipse.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(got_angle)
    crossing = entity(update, "crossing").lines[0].points
    assert [p.y for p in crossing] == [pytest.approx(0.1), pytest.approx(0.5)]
    assert not update.deletions
    plain = dataclasses.replace(tilted, crossing_known=False)
    (out,) = [o for o in fc.convert("proprio/belief", plain, 5) if o.topic == fc.TOPIC_BELIEF]
    update = cls.FromString(out.message.encode())
    assert [d.id for d in update.deletions] == ["crossing"]
    assert "crossing" not in {e.id for e in update.entities}


def test_record_foxglove_writes_what_export_writes_and_serves_live(
    router: str, children: Children, tmp_path: Path
) -> None:
    """A real physics node on a real router: `aifpong foxglove` serves it to a WebSocket
    client (advertise, subscribe, message data decoded by the advertised schemas), and
    `aifpong record --foxglove` writes byte for byte what `export --foxglove` makes of
    the recording it wrote beside."""
    children.start("run", "physics", "--connect", router, "--duration", "40")
    server = children.start_text("foxglove", "--connect", router, "--port", "0", "--duration", "40")
    url = _served_url(server)
    with ws_connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        channels = _advertised(ws, {"/physics/state", "/scene/world", "/stats/physics"})
        record, fox = tmp_path / "live.mcap", tmp_path / "live_fox.mcap"
        recorder = children.start_text(
            "record", str(record), "--foxglove", str(fox), "--keys", "physics/**",
            "--connect", router, "--duration", "3",
        )  # fmt: skip
        subscriptions = dict(enumerate(["/physics/state", "/scene/world", "/stats/physics"]))
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sub_id, "channelId": channels[topic]["id"]}
                        for sub_id, topic in subscriptions.items()
                    ],
                }
            )
        )
        decoders = {
            sub_id: _channel_decoder(channels[topic]) for sub_id, topic in subscriptions.items()
        }
        received: dict[str, list[Any]] = {}
        deadline = time.monotonic() + 20
        while len(received) < len(subscriptions) and time.monotonic() < deadline:
            frame = ws.recv(timeout=10)
            if isinstance(frame, bytes) and frame[0] == 1:  # message data
                sub_id = int.from_bytes(frame[1:5], "little")
                log_ns = int.from_bytes(frame[5:13], "little")
                assert abs(log_ns / 1e9 - time.time()) < 5  # the receive wall time
                value = decoders[sub_id](frame[13:])
                received.setdefault(subscriptions[sub_id], []).append(value)
    state = received["/physics/state"][0]
    assert state["player"]["x"] == pytest.approx(-1.3) and state["serve"] >= 0
    assert {e.id for e in received["/scene/world"][0].entities} >= {"table", "ball", "player"}
    assert received["/stats/physics"][0]["service"] == "physics"
    assert received["/stats/physics"][0]["rate_hz"] > 0

    out, err = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["foxglove"]["undecodable"] == 0 and summary["foxglove"]["received"] > 100
    live = read_foxglove(fox)
    assert {"/physics/state", "/scene/world", "/stats/physics"} <= set(live)
    assert live["/stats/physics"][0][1]["rate_hz"] > 0
    states = {r.log_time_ns: decode(r.payload) for r in read_records(record, ["physics/state"])}
    for log_ns, state in live["/physics/state"]:
        assert state["ball"]["x"] == states[log_ns].ball[0] and state["t"] == states[log_ns].t

    again = tmp_path / "again.mcap"
    with own_signals():
        assert cli.main(["export", str(record), "--foxglove", str(again)]) == 0
    assert raw_foxglove(again) == raw_foxglove(fox)  # one converter, the same bytes


def _served_url(proc: subprocess.Popen) -> str:
    """The ws:// URL `aifpong foxglove` says it serves on (its stderr line)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            raise AssertionError(f"aifpong foxglove ended: exit {proc.poll()}")
        if line.startswith("foxglove: serving"):
            return line.split(" on ", 1)[1].split()[0]
    raise AssertionError("aifpong foxglove did not start")


def _advertised(ws: Any, topics: set[str]) -> dict[str, dict[str, Any]]:
    """The advertised channels, by topic, once all of ``topics`` are among them."""
    channels: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + 30
    while not topics <= set(channels) and time.monotonic() < deadline:
        frame = ws.recv(timeout=30)
        if isinstance(frame, str):
            body = json.loads(frame)
            if body["op"] == "advertise":
                channels.update({c["topic"]: c for c in body["channels"]})
    assert topics <= set(channels), sorted(channels)
    return channels


def _channel_decoder(channel: dict[str, Any]) -> Decoder:
    """A decoder of an advertised channel: a protobuf schema travels base64-encoded."""
    schema = channel["schema"]
    data = base64.b64decode(schema) if channel["encoding"] == "protobuf" else schema.encode()
    return Decoder(channel["encoding"], channel["schemaName"], channel["schemaEncoding"], data)


# --- bad input and the missing extra --------------------------------------------------------


def test_export_skips_and_counts_what_does_not_decode(tmp_path: Path, capsys) -> None:
    path, out = tmp_path / "a.mcap", tmp_path / "fox.mcap"
    with Recorder(path, "aifpong", {"source": "test"}) as rec:
        for i in range(5):
            rec.write("physics/state", encode(make_state(i / 100, ball=(0.1 * i, 0.2))), i * 10**7)
            rec.write("physics/state", b"\xc1 garbage", i * 10**7 + 1)
    with own_signals():
        assert cli.main(["export", str(path), "--foxglove", str(out)]) == 0
    captured = capsys.readouterr()
    assert "5 skipped (did not decode)" in captured.err
    assert json.loads(captured.out)["undecodable"] == 5
    got = read_foxglove(out)
    assert [round(m["ball"]["x"], 9) for _, m in got["/physics/state"]] == [0, 0.1, 0.2, 0.3, 0.4]
    assert [t for t, _ in got["/scene/world"]] == [i * 10**7 for i in range(5)]


def test_export_refuses_bad_paths_with_a_message(tmp_path: Path, capsys) -> None:
    ours = tmp_path / "ours.mcap"
    with Recorder(ours, "aifpong") as rec:
        rec.write("physics/state", encode(make_state(0.0)), 0)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        writer = Writer(fh)
        writer.start()
        writer.finish()
    cases = [
        ([str(tmp_path / "none.mcap"), "--foxglove", str(tmp_path / "x.mcap")], "no such file"),
        ([str(foreign), "--foxglove", str(tmp_path / "x.mcap")], "not an aifpong recording"),
        ([str(ours), "--foxglove", str(tmp_path / "no" / "x.mcap")], "does not exist"),
        ([str(ours), "--foxglove", str(ours)], "the recording itself"),
    ]
    for argv, words in cases:
        with own_signals():
            assert cli.main(["export", *argv]) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err
    assert ours.stat().st_size > 0


def test_without_the_extra_every_command_says_what_to_install(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    """`import foxglove` failing (as without the extra): each command names the extra and
    exits 2 before touching a file or the bus."""
    monkeypatch.setitem(sys.modules, "foxglove", None)  # what an absent package makes import do
    src = tmp_path / "ours.mcap"
    with Recorder(src, "aifpong") as rec:
        rec.write("physics/state", encode(make_state(0.0)), 0)
    hint = "needs the foxglove extra: pip install -e '.[foxglove]'"
    nowhere = ["--connect", "tcp/127.0.0.1:9"]  # never reached: the extra is checked first
    cases = [
        (["export", str(src), "--foxglove", str(tmp_path / "x.mcap")], "aifpong export --foxglove"),
        (["record", str(tmp_path / "r.mcap"), "--foxglove", str(tmp_path / "f.mcap"), *nowhere],
         "aifpong record: --foxglove"),
        (["foxglove", "--port", "0", *nowhere], "aifpong foxglove"),
    ]  # fmt: skip
    for argv, who in cases:
        with own_signals():
            assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert f"{who} {hint}" in err and "Traceback" not in err
    assert not any(tmp_path.glob("[xrf].mcap"))


def test_generic_views_keep_small_fields_and_leave_big_arrays_out() -> None:
    frame = Frame(t=1.0, image=np.zeros((128, 256), np.uint8), eye=np.zeros(2), acuity=3)
    (image,) = fc.convert("camera/frame", frame, 10**9)
    assert image.topic == "/camera/frame" and type(image.message).__name__ == "RawImage"
    props = fc.generic_schema(InteroBelief)["properties"]  # a generic view, as if it had none
    assert "q_target" in props and "grid" in props and "q_ball" not in props  # 2048 states
    assert set(fc.generic_schema(Pyramid)["properties"]) == {"t", "approx"}  # not the details
    assert fc.generic_schema(ProprioBelief)["properties"]["cov"] == {
        "type": "array",
        "items": {"type": "array", "items": {"type": "number"}},
    }
