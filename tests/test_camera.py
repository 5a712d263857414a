"""The camera core in process (real renders, no bus), its eye plant, and its node on a router."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import pywt
from conftest import make_state  # tests/ is on sys.path (rootdir conftest)

from services.camera import core as cam
from services.camera.core import CameraCore
from shared import geometry as geo
from shared import world
from shared.bus import Bus, open_session
from shared.config import load_config
from shared.messages import EyeCmd, Fovea, Frame, PhysicsState, Pyramid, decode, encode
from shared.vision.render import FrameRenderer, grey_to_uint8

DT = 1.0 / 250.0  # the default eye tick


def state(t: float, ball=(0.3, -0.2), player_y=0.1, opponent_y=-0.25) -> PhysicsState:
    return make_state(t, (ball[0], ball[1], 1.0, 0.5), player_y, opponent_y)


def eye_cmd(t: float, vx: float, vy: float, acuity: int = 1) -> EyeCmd:
    return EyeCmd(t=t, vx=vx, vy=vy, acuity=acuity)


@pytest.fixture(scope="module")
def core_factory():
    """Cores over default or overridden configs; all renderers closed at the end."""
    made: list[CameraCore] = []

    def make(*overrides: str) -> CameraCore:
        core = CameraCore(load_config(overrides=list(overrides)))
        made.append(core)
        return core

    yield make
    for core in made:
        core.close()


def by_topic(outputs, topic):
    return [msg for name, msg in outputs if name == topic]


def run(core: CameraCore, t0: float, t1: float, cmd: EyeCmd | None = None, states=True):
    """Tick from t0 to t1 at the eye rate with a state every 10 ms; return every output."""
    outputs = []
    if cmd is not None:
        core.handle(cam.EYE_CMD_TOPIC, cmd)
    next_state = t0
    for i in range(round((t1 - t0) / DT) + 1):
        t = t0 + i * DT
        if states and t >= next_state - 1e-9:  # 100 Hz physics, 2.5 eye ticks per state
            core.handle(cam.STATE_TOPIC, state(t))
            next_state += 0.01
        outputs += core.tick(t)
    return outputs


# --- eye plant, pure --------------------------------------------------------------------


def test_speed_limit_caps_the_norm_and_keeps_the_direction():
    a = cam.limit_speed(np.array([30.0, 40.0]), 5.0)
    assert np.allclose(a, [3.0, 4.0])
    slow = np.array([0.3, -0.4])
    assert np.array_equal(cam.limit_speed(slow, 5.0), slow)


def test_command_in_force_only_until_its_timeout():
    assert cam.time_in_force(1.0, 1.004, cmd_t=0.9, timeout=0.2) == pytest.approx(0.004)
    assert cam.time_in_force(1.0, 1.3, cmd_t=0.9, timeout=0.2) == pytest.approx(0.1)
    assert cam.time_in_force(1.2, 1.3, cmd_t=0.9, timeout=0.2) == 0.0


def test_wall_blocks_only_outward_velocity():
    v = cam.wall_velocity(np.array([1.0, -1.0]), np.array([2.0, 3.0]))
    assert v.tolist() == [0.0, 3.0]
    v = cam.wall_velocity(np.array([1.0, -1.0]), np.array([-2.0, -3.0]))
    assert v.tolist() == [-2.0, 0.0]


# --- eye plant, through the core -----------------------------------------------------------


def test_eye_speed_limit_holds_every_tick(core_factory):
    core = core_factory("camera.eye_speed=2.0")
    outputs = run(core, 0.0, 0.3, eye_cmd(0.0, 300.0, -400.0))
    eyes = np.array([m.eye for m in by_topic(outputs, cam.FOVEA_TOPIC)])
    steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
    assert steps.max() <= 2.0 * DT * (1 + 1e-9)
    assert steps.max() >= 2.0 * DT * (1 - 1e-9)  # and the eye does move at the limit
    direction = eyes[-1] - eyes[0]
    assert np.allclose(direction / np.linalg.norm(direction), [0.6, -0.8])
    at_01 = by_topic(outputs, cam.FOVEA_TOPIC)[25]  # tick 25: t = 0.1, command in force
    assert np.allclose(at_01.eye_velocity, [1.2, -1.6])


def test_eye_clips_at_the_border_and_reports_zero_velocity_there(core_factory):
    core = core_factory("camera.eye_speed=20.0", "camera.command_timeout_s=5.0")
    outputs = run(core, 0.0, 0.4, eye_cmd(0.0, 50.0, 1.0))  # 20 u/s: border in 0.05 s
    last = by_topic(outputs, cam.FOVEA_TOPIC)[-1]
    assert last.eye[0] == 1.0 and -1.0 < last.eye[1] < 1.0
    assert last.eye_velocity[0] == 0.0 and last.eye_velocity[1] > 0.0
    assert all(np.abs(m.eye).max() <= 1.0 for m in by_topic(outputs, cam.FOVEA_TOPIC))
    # The right-most column of cells is what the fovea samples at e_x = 1.
    assert last.cells[:, 2].tolist() == [(geo.IMAGE_WIDTH >> k) - 1 for k in range(1, 6)]


def test_stale_command_stops_the_eye(core_factory):
    core = core_factory("camera.eye_speed=1.0", "camera.command_timeout_s=0.2")
    outputs = run(core, 0.0, 0.6, eye_cmd(0.0, 1.0, 0.0))
    foveas = by_topic(outputs, cam.FOVEA_TOPIC)
    # 1 u/s while in force (0.2 s), then still: e_x = 0.2 from t = 0.2 on.
    assert foveas[-1].eye[0] == pytest.approx(0.2, abs=1e-9)
    assert foveas[-1].eye_velocity.tolist() == [0.0, 0.0]
    moving = [m for m in foveas if m.eye_velocity[0] != 0.0]
    assert 0.19 <= len(moving) * DT <= 0.21
    # A fresh command starts it again.
    more = run(core, 0.6 + DT, 0.7, eye_cmd(0.6, -1.0, 0.0))
    assert by_topic(more, cam.FOVEA_TOPIC)[-1].eye[0] == pytest.approx(0.1, abs=1e-9)


def test_acuity_comes_from_the_command(core_factory):
    core = core_factory("camera.initial_acuity=2")
    first = by_topic(run(core, 0.0, 0.02), cam.FOVEA_TOPIC)[-1]
    assert first.acuity == 2 and first.cells[:, 0].tolist() == [2, 3, 4, 5]
    for h in (5, 1, 3):
        fovea = by_topic(
            run(core, 0.1 * h, 0.1 * h + 0.02, eye_cmd(0.1 * h, 0, 0, h)), "camera/fovea"
        )
        assert fovea[-1].acuity == h
        assert fovea[-1].cells[:, 0].tolist() == list(range(h, 6))
        assert fovea[-1].coeffs.shape == (6 - h, 3)
    # A stale command still sets the acuity (only its velocity lapses).
    fovea = by_topic(run(core, 2.0, 2.02, eye_cmd(0.5, 0, 0, 4)), cam.FOVEA_TOPIC)
    assert fovea[-1].acuity == 4


# --- the core end to end --------------------------------------------------------------


def test_no_output_before_the_first_state(core_factory):
    core = core_factory()
    core.handle(cam.EYE_CMD_TOPIC, eye_cmd(0.0, 1.0, 0.0))
    assert [core.tick(i * DT) for i in range(10)] == [[]] * 10
    with pytest.raises(LookupError):
        core.pyramid_message()
    assert core.tick(10 * DT) == []
    core.handle(cam.STATE_TOPIC, state(0.05))
    names = [name for name, _ in core.tick(11 * DT)]
    assert names == [cam.FOVEA_TOPIC, cam.FRAME_TOPIC]


def test_fovea_and_frame_are_the_rendered_state(core_factory):
    cfg = load_config()
    core = core_factory()
    ball = (-0.61, 0.33)
    core.handle(cam.STATE_TOPIC, state(1.5, ball=ball))
    core.handle(cam.EYE_CMD_TOPIC, eye_cmd(1.49, 0.0, 0.0, 1))
    # Look at the ball's right edge, so the finest cells hold more than flat grey.
    edge = geo.world_to_norm(ball[0] + world.BALL_RADIUS, ball[1])
    core.eye = cam.EyeState(np.array(edge, dtype=float), np.zeros(2), 1, 1.5)
    outputs = core.tick(1.5)
    (fovea,) = by_topic(outputs, cam.FOVEA_TOPIC)
    (frame,) = by_topic(outputs, cam.FRAME_TOPIC)
    assert isinstance(fovea, Fovea) and isinstance(frame, Frame)
    assert fovea.t == 1.5 and fovea.frame_t == 1.5 and frame.t == 1.5
    assert fovea.cells.shape == fovea.coeffs.shape == (5, 3)
    assert frame.image.shape == (128, 256) and frame.image.dtype == np.uint8
    for msg in (fovea, frame):
        assert decode(encode(msg), type(msg)).fields().keys() == msg.fields().keys()

    # An independent render of the same pose, through pywt directly.
    model = world.build_model(cfg.physics, cfg.opponent)
    data = mujoco.MjData(model)
    s = state(1.5, ball=ball)
    world.set_pose(
        model, data, world.Layout.of(model), cfg.physics.player_x, s.ball, s.player, s.opponent
    )
    renderer = FrameRenderer(model)
    try:
        grey = renderer.grey(data)
    finally:
        renderer.close()
    assert np.array_equal(frame.image, grey_to_uint8(grey))
    ref = pywt.wavedec2(grey, "haar", level=5)
    for (k, row, col), got in zip(fovea.cells.tolist(), fovea.coeffs, strict=True):
        want = [ref[6 - k][i][row, col] for i in range(3)]
        assert np.array_equal(got, np.float32(want))
    assert np.abs(fovea.coeffs[1]).max() > 0.5  # the ball's edge, at level 2

    pyr = core.pyramid_message()
    assert isinstance(pyr, Pyramid) and pyr.t == 1.5
    assert np.array_equal(pyr.approx, ref[0].astype(np.float32))
    assert np.array_equal(pyr.detail2[1], ref[4][1].astype(np.float32))
    decode(encode(pyr), Pyramid)


def test_stamps_are_the_newest_inputs(core_factory):
    core = core_factory()
    core.handle(cam.STATE_TOPIC, state(2.0))
    (fovea, _frame) = (m for _, m in core.tick(2.0))
    assert fovea.t == 2.0 and fovea.frame_t == 2.0
    core.handle(cam.EYE_CMD_TOPIC, eye_cmd(2.003, 0.5, 0.0))  # newer than the frame
    (fovea,) = (m for _, m in core.tick(2.004))
    assert fovea.t == 2.003 and fovea.frame_t == 2.0


def test_render_and_frame_rates_in_sim_time(core_factory):
    core = core_factory()  # render 60 Hz, eye 250 Hz, frame 5 Hz, states 100 Hz
    outputs = run(core, 0.0, 2.0 - DT)
    foveas = by_topic(outputs, cam.FOVEA_TOPIC)
    assert len(foveas) == 500 == core.samples
    assert abs(core.renderer.renders - 120) <= 2
    assert len(by_topic(outputs, cam.FRAME_TOPIC)) == 10
    frame_ts = sorted({m.frame_t for m in foveas})
    assert abs(len(frame_ts) - 120) <= 2 and np.diff(frame_ts).max() <= 0.02 + 1e-9
    for m in foveas:  # each sample comes from a state at or before its tick
        assert m.frame_t <= m.t
    # Without new states nothing is rendered, and the eye keeps sampling the last frame.
    # (The state of the last 10 ms may still be waiting for its render slot.)
    run(core, 2.0, 2.1, states=False)
    renders = core.renderer.renders
    quiet = run(core, 2.1, 2.5, states=False)
    assert core.renderer.renders == renders
    assert len({m.frame_t for m in by_topic(quiet, cam.FOVEA_TOPIC)}) == 1
    stats = core.extra_stats()
    assert stats["renders"] == renders and stats["samples"] == 500 + 26 + 101
    assert 0 < stats["render_ms"] < 50


def test_restarted_world_is_followed(core_factory):
    core = core_factory()
    run(core, 5.0, 5.2)
    renders = core.renderer.renders
    outputs = run(core, 0.0, 0.1)  # sim time starts over
    assert core.renderer.renders > renders
    assert 0.1 - 1 / 60 <= by_topic(outputs, cam.FOVEA_TOPIC)[-1].frame_t <= 0.1


# --- the node on a real router ----------------------------------------------------------


def test_node_serves_fovea_frames_and_pyramid(cfg, router):
    from services.camera import node

    runner = threading.Thread(target=node.main, args=(cfg, [router], 2.0), daemon=True)
    session = open_session(cfg.bus, connect=[router])
    bus = Bus(session, cfg.bus.prefix, "tester")
    got: dict[str, list] = {"fovea": [], "frame": []}
    try:
        bus.session.declare_subscriber(
            bus.key(cam.FOVEA_TOPIC), lambda s: got["fovea"].append(s.payload.to_bytes())
        )
        bus.session.declare_subscriber(
            bus.key(cam.FRAME_TOPIC), lambda s: got["frame"].append(s.payload.to_bytes())
        )
        runner.start()
        deadline = time.monotonic() + 1.5
        t = 0.0
        while time.monotonic() < deadline and len(got["frame"]) < 2:
            bus.publish(cam.STATE_TOPIC, state(t))
            bus.publish(cam.EYE_CMD_TOPIC, eye_cmd(t, 0.0, 0.0, 2))
            t += 0.01
            time.sleep(0.01)
        (reply,) = bus.query("camera/pyramid", Pyramid)
        assert reply.sender == "camera" and 0.0 <= reply.t <= t
        fovea = decode(got["fovea"][-1], Fovea)
        assert fovea.acuity == 2 and fovea.cells.shape == (4, 3)
        assert decode(got["frame"][-1], Frame).image.shape == (128, 256)
        assert len(got["fovea"]) > 10
    finally:
        bus.close()
        session.close()
        runner.join(timeout=10)
    assert not runner.is_alive()


def test_camera_import_selects_egl_before_mujoco_loads():
    """Importing the camera first (as a launcher may) must still render headless on EGL."""
    code = (
        "from services.camera.core import CameraCore\n"
        "from shared.config import load_config\n"
        "import os\n"
        "core = CameraCore(load_config())\n"
        "print(os.environ['MUJOCO_GL'], core.renderer.grey(core.data).shape)\n"
        "core.close()\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[0] == "egl" and "(128, 256)" in done.stdout
