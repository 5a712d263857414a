"""`aifpong video`: frames of a real lockstep run composed with the beliefs over them, encoded
as MP4 and GIF and decoded back; the command's refusals."""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import av
import numpy as np
import pytest
from conftest import make_state, run_aifpong, small_vision_settings  # tests/ is on sys.path
from PIL import Image

from aifpong.lockstep import Lockstep
from aifpong.match import agent_cores, with_seed
from aifpong.recording import video
from shared import geometry as geo
from shared.config import load_config
from shared.messages import Frame, Message, SensoryBelief

RUN_S = 4.0  # sim seconds of play: the serve, a return and the opponent's (100 frames)
FRAME_HZ = 25.0
SCALE = 4
Recorded = list[tuple[str, float, Message]]


@pytest.fixture(scope="module")
def recorded(small_vision_model) -> Recorded:
    """(key, log time, message) of every frame, belief and state of RUN_S s of camera,
    sensory and proprio against the world, camera/frame raised to FRAME_HZ, as a tap on the
    scheduler saw them (log time: the message's own sim time)."""
    from services.physics.core import PhysicsCore

    cfg = load_config(overrides=[f"camera.frame_rate_hz={FRAME_HZ}", "proprio.evidence='fovea'"])
    cfg = with_seed(cfg, 0)
    physics = PhysicsCore(cfg)
    players = agent_cores(cfg, "aif", ("sensory", "proprio"), small_vision_model[0])
    keys = {video.FRAME_KEY, *video.CONTEXT_KEYS}
    got: Recorded = []

    def tap(topic: str, msg: Message) -> None:
        if topic in keys:
            got.append((topic, msg.t, msg))

    sched = Lockstep([physics, *players], taps=[tap])
    sched.run(lambda: False, RUN_S)
    for core in players:
        getattr(core, "close", lambda: None)()
    return got


def reader_of(recorded: Recorded):
    """A video.Reader over messages in memory (the path is ignored)."""

    def read(path: Path, keys: Sequence[str]) -> Iterable[tuple[str, float, Message]]:
        return [item for item in recorded if item[0] in keys]

    return read


def timeline_of(recorded: Recorded) -> video.Timeline:
    timeline = video.Timeline()
    for key, _, msg in recorded:
        timeline.add(key, msg)
    return timeline


def frames(recorded: Recorded) -> list[Frame]:
    return [msg for key, _, msg in recorded if key == video.FRAME_KEY]


def raw_picture(frame: Frame, scale: int = SCALE) -> np.ndarray:
    """The bare frame upscaled to the composed picture's image part."""
    return video.upscale(np.repeat(frame.image[:, :, None], 3, axis=2), scale)


def a_looked_at_frame(recorded: Recorded) -> tuple[Frame, video.Context]:
    """A frame with a belief of both levels whose fixated block lies inside the image."""
    timeline = timeline_of(recorded)
    for frame in frames(recorded):
        ctx = timeline.at(frame.t)
        s = ctx.sensory
        if s is None or ctx.y_star is None:
            continue
        inside = np.all(np.abs(s.block_lo) < [1.4, 0.7]) and np.all(np.abs(s.block_hi) < [1.4, 0.7])
        if inside and frame.t > 1.0:
            return frame, ctx
    raise AssertionError("no frame looked at a block inside the image")


def test_the_run_publishes_frames_at_the_raised_rate(recorded: Recorded) -> None:
    """camera/frame at 25 Hz (the rate the video takes by default), every level heard."""
    times = [f.t for f in frames(recorded)]
    assert len(times) == pytest.approx(RUN_S * FRAME_HZ, abs=2)
    assert video.frame_rate(times) == pytest.approx(FRAME_HZ, rel=1e-3)
    assert {key for key, _, _ in recorded} == {video.FRAME_KEY, *video.CONTEXT_KEYS}


def test_the_timeline_gives_the_newest_belief_at_or_before_the_frame(recorded: Recorded) -> None:
    """Each frame's context is the newest sensory/belief stamped at or before its sim time,
    none before the first; a message added out of order is still found by its time."""
    timeline = timeline_of(recorded)
    beliefs = [m for key, _, m in recorded if isinstance(m, SensoryBelief)]
    stamps = np.array([b.t for b in beliefs])
    for frame in frames(recorded):
        got = timeline.at(frame.t).sensory
        earlier = stamps[stamps <= frame.t]
        if not len(earlier):
            assert got is None
        else:
            assert got is not None and got.t == earlier.max()
    late = video.Timeline()
    for t in (1.0, 3.0, 2.0):
        late.add(video.PROPRIO_KEY, _proprio(t, y_star=t / 10))
    assert [late.at(t).y_star for t in (0.5, 1.5, 2.5, 3.5)] == [None, 0.1, 0.2, 0.3]


def _proprio(t: float, y_star: float) -> Message:
    from shared.messages import ProprioBelief

    return ProprioBelief(
        t=t,
        mean=np.zeros(8),
        cov=np.eye(8),
        y_star=y_star,
        target_source="tracking",
        free_energy=0.0,
        action=0.0,
        ball_seen=True,
        evidence_age_s=0.0,
        pred_t=np.zeros(0),
        pred_mean=np.zeros((0, 2)),
        pred_cov=np.zeros((0, 2, 2)),
    )


def test_the_overlay_draws_the_block_the_heat_the_gaze_and_the_target(
    recorded: Recorded,
) -> None:
    """Against the bare upscaled frame: the ring just outside the fixated block is the
    block's colour; the cell q(B) holds most likely is tinted (its table pixels) while the
    ball stays white (but where the gaze cross or another mark is drawn over it); cells
    q(B) rules out are untouched; the gaze cross and the y* bar are drawn where the
    geometry puts them; the caption strip lies below."""
    frame, ctx = a_looked_at_frame(recorded)
    picture = video.compose(frame, ctx, SCALE)
    height = geo.IMAGE_HEIGHT * SCALE
    assert picture.shape == (height + video.caption_height(SCALE), geo.IMAGE_WIDTH * SCALE, 3)
    image, raw = picture[:height].astype(int), raw_picture(frame).astype(int)
    changed = np.any(image != raw, axis=2)

    ring = _block_ring(ctx.sensory, SCALE)
    on_ring = np.all(image[ring] == video.BLOCK_COLOUR, axis=1)
    assert on_ring.mean() > 0.9  # the gaze cross or the y* bar may cross it

    q = ctx.sensory.q_ball
    rows, cols = np.unravel_index(np.argmax(q), q.shape)
    cell = _big(geo.cell_pixel_block(geo.Cell(3, int(rows), int(cols))), SCALE)
    table = raw[cell][:, :, 0] < 100
    assert changed[cell][table].mean() > 0.9
    ball = raw[cell][:, :, 0] == 255
    # The ball shows through the heat: each of its pixels white, or under a mark drawn on
    # top (the gaze cross sits on the ball when level 2 looks at it).
    marks = np.array([video.BLOCK_COLOUR, video.GAZE_COLOUR, video.TARGET_COLOUR])
    shown = image[cell][ball]
    marked = np.any(np.all(shown[:, None, :] == marks[None], axis=2), axis=1)
    assert np.all(np.all(shown >= 250, axis=1) | marked)
    assert np.all(shown >= 250, axis=1).mean() > 0.5
    unlikely = video.upscale(q < 1e-4, geo.IMAGE_HEIGHT // q.shape[0] * SCALE)
    assert unlikely.sum() > 0 and (~changed[unlikely]).mean() > 0.95

    row, col = geo.world_to_pixel(*geo.norm_to_world(*frame.eye))
    r, c = round(row * SCALE), round(col * SCALE)
    arm = slice(c + round(video.GAZE_GAP_PX * SCALE), c + round(video.GAZE_ARM_PX * SCALE))
    assert np.all(image[r, arm] == video.GAZE_COLOUR)
    row, col = geo.world_to_pixel(ctx.player_x, ctx.y_star)
    assert tuple(image[round(row * SCALE), round(col * SCALE)]) == video.TARGET_COLOUR


def _big(block: tuple[slice, slice], scale: int) -> tuple[slice, slice]:
    return tuple(slice(s.start * scale, s.stop * scale) for s in block)


def _block_ring(belief: SensoryBelief, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the one-line-wide ring just outside the block looked at."""
    r0, c0 = geo.world_to_pixel(belief.block_lo[0], belief.block_hi[1])
    r1, c1 = geo.world_to_pixel(belief.block_hi[0], belief.block_lo[1])
    r0, c0, r1, c1 = (round(float(v) * scale) for v in (r0, c0, r1, c1))
    w = video.line_width(scale)
    box = np.zeros((geo.IMAGE_HEIGHT * scale, geo.IMAGE_WIDTH * scale), bool)
    box[r0 - w : r1 + w, c0 - w : c1 + w] = True
    box[r0:r1, c0:c1] = False
    return np.nonzero(box)


def test_mp4_and_gif_decode_to_every_frame_at_its_size(recorded: Recorded, tmp_path) -> None:
    """The MP4 (H.264, 25 fps from the frames' times) and the GIF decode back to as many
    frames as the run published, at the composed size; the MP4's pictures are the composed
    ones up to the codec's loss (so the colours are not swapped)."""
    n = len(frames(recorded))
    read = reader_of(recorded)
    mp4 = video.make_video(Path("run.mcap"), tmp_path / "run.mp4", reader=read)
    assert mp4["frames"] == n and mp4["fps"] == pytest.approx(FRAME_HZ, rel=1e-3)
    assert (mp4["height"], mp4["width"]) == (544, 1024)
    assert mp4["duration_s"] == pytest.approx(n / FRAME_HZ, rel=1e-3)
    with av.open(str(tmp_path / "run.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.average_rate == FRAME_HZ
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(decoded) == n and decoded[0].shape == (544, 1024, 3)
    frame, ctx = a_looked_at_frame(recorded)
    i = next(i for i, f in enumerate(frames(recorded)) if f is frame)
    composed = video.compose(frame, ctx, SCALE).astype(int)
    assert np.abs(decoded[i].astype(int) - composed).mean() < 3

    gif = video.make_video(Path("run.mcap"), tmp_path / "run.gif", reader=read)
    assert gif["frames"] == n and (gif["height"], gif["width"]) == (276, 512)
    with Image.open(tmp_path / "run.gif") as image:
        assert image.n_frames == n and image.size == (512, 276)
        assert image.info["duration"] == 40


def test_a_window_and_a_rate_are_honoured(recorded: Recorded, tmp_path) -> None:
    """--start/--end keep the frames in the sim-time window; --fps sets the film's rate."""
    times = np.array([f.t for f in frames(recorded)])
    summary = video.make_video(
        Path("run.mcap"),
        tmp_path / "part.mp4",
        fps=10.0,
        scale=1,
        start=1.0,
        end=2.0,
        reader=reader_of(recorded),
    )
    assert summary["frames"] == int(np.sum((times >= 1.0) & (times <= 2.0)))
    assert summary["fps"] == 10.0 and summary["width"] == 256
    assert 1.0 <= summary["sim_start"] <= summary["sim_end"] <= 2.0
    with av.open(str(tmp_path / "part.mp4")) as container:
        assert container.streams.video[0].average_rate == 10


def write_mcap(path: Path, items: Recorded) -> Path:
    """An MCAP recording of these messages (aifpong.recording.files's writer), log time = t."""
    recording = pytest.importorskip("aifpong.recording.files")
    from shared.messages import encode

    with recording.Recorder(path, "aifpong") as recorder:
        for key, t, msg in items:
            recorder.write(key, encode(msg), round(t * 1e9))
    return path


def test_the_command_reads_a_recording_and_prints_its_summary(
    recorded: Recorded, tmp_path, capsys
) -> None:
    """`aifpong video` of an MCAP file: exit 0, the JSON summary on stdout, every frame."""
    from aifpong.cli import main

    source = write_mcap(tmp_path / "run.mcap", recorded)
    code = main(["video", str(source), "--out", str(tmp_path / "run.gif"), "--scale", "1"])
    out = capsys.readouterr().out
    summary = json.loads(out)
    assert code == 0 and summary["frames"] == len(frames(recorded))
    assert (summary["width"], summary["height"], summary["format"]) == (256, 148, "gif")


def test_a_recording_without_frames_says_how_to_get_them(tmp_path, capsys) -> None:
    """Only states: exit 2, the refusal naming camera/frame and `aifpong sim --record`; a
    window without frames says where they lie."""
    from aifpong.cli import main

    states: Recorded = [(video.STATE_KEY, 0.01 * i, make_state(0.01 * i)) for i in range(5)]
    source = write_mcap(tmp_path / "states.mcap", states)
    code = main(["video", str(source), "--out", str(tmp_path / "x.mp4")])
    err = capsys.readouterr().err
    assert code == 2 and "no camera/frame messages" in err and "--record" in err
    with pytest.raises(video.VideoError, match=r"from t=9 s to the end; its 1 frames"):
        video.make_video(
            Path("x.mcap"),
            tmp_path / "x.mp4",
            start=9.0,
            reader=reader_of([*states, (video.FRAME_KEY, 0.5, _frame(0.5))]),
        )


def _frame(t: float) -> Frame:
    image = np.zeros((geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH), np.uint8)
    return Frame(t=t, image=image, eye=np.zeros(2), acuity=3)


@pytest.mark.parametrize(
    ("make", "out", "words"),
    [
        (None, "film.mp4", "no such file"),
        ("not an mcap", "film.mp4", "not an MCAP file"),
        (None, "film.avi", "unknown extension '.avi'"),
        (None, "nowhere/film.gif", "does not exist"),
    ],
)
def test_the_command_refuses_bad_input_with_exit_2(
    tmp_path, capsys, make: str | None, out: str, words: str
) -> None:
    """A missing or non-MCAP input, an unknown extension, a missing folder: exit 2 and one
    line on stderr, no traceback."""
    from aifpong.cli import main

    source = tmp_path / "in.mcap"
    if make is not None:
        source.write_text(make)
    code = main(["video", str(source), "--out", str(tmp_path / out)])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err
    assert err.startswith("aifpong video: ")


@pytest.mark.skipif(
    importlib.util.find_spec("aifpong.recording.files") is None,
    reason="aifpong.recording.files missing",
)
def test_sim_record_then_video_end_to_end(small_vision_model, tmp_path) -> None:
    """`aifpong sim --record` one serve of the vision loop, then `aifpong video` of it: the
    summary's frames are the recording's camera/frame messages (25 Hz), the MP4 decodes."""
    model_file = small_vision_model[0].save(tmp_path / "vision.npz")
    recording, film = tmp_path / "run.mcap", tmp_path / "run.mp4"
    sets = small_vision_settings(model_file)
    sim = run_aifpong(
        *sets,
        "sim",
        "--agent",
        "aif",
        "--levels",
        "sensory,proprio",
        "--vision",
        "fovea",
        "--serves",
        "1",
        "--json",
        "--record",
        str(recording),
        timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    made = run_aifpong("video", str(recording), "--out", str(film), timeout=120)
    assert made.returncode == 0, made.stderr
    summary = json.loads(made.stdout)
    from aifpong.recording.files import read_messages

    n = sum(1 for _ in read_messages(recording, keys=[video.FRAME_KEY]))
    assert summary["frames"] == n > 0 and summary["fps"] == pytest.approx(25.0, rel=1e-2)
    with av.open(str(film)) as container:
        assert sum(1 for _ in container.decode(video=0)) == n
