"""`aifpong video IN.mcap --out FILE.mp4|FILE.gif`: a recording drawn as a film.

Each ``camera/frame`` of the recording becomes one picture, upscaled ``--scale`` times (4
by default for MP4: 1024 x 512, plus a caption strip), with what the agent thought at that
sim time laid over it: level 2's q(B) (the newest ``sensory/belief`` at or before the
frame's t) as a heat map on its 16 x 32 grid, the block it fixated outlined and the gaze
(the frame's eye position) as a cross; level 3's paddle target y* (the newest
``proprio/belief``) as a mark on the player's paddle line; and a caption with the sim time
and the score (the newest ``physics/state``). Messages are aligned by their sim time t, not
by the time they were logged.

The pure core is :class:`Timeline` (the newest context at a sim time) and :func:`compose`
(one picture, drawn with numpy; only the caption's text goes through Pillow). Encoding is
PyAV's (libx264, yuv420p) for MP4 and Pillow's for GIF. Prints a JSON summary (frames,
size, fps, duration) on stdout; a bad input or output ends with exit status 2 and one line
on stderr.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from aifpong.options import progress_option
from shared import geometry as geo
from shared.messages import Frame, Message, PhysicsState, ProprioBelief, SensoryBelief

FRAME_KEY = "camera/frame"
SENSORY_KEY = "sensory/belief"
PROPRIO_KEY = "proprio/belief"
STATE_KEY = "physics/state"
CONTEXT_KEYS = (SENSORY_KEY, PROPRIO_KEY, STATE_KEY)
FORMATS = (".mp4", ".gif")
DEFAULT_SCALE = {".mp4": 4, ".gif": 2}  # a GIF holds its frames in memory until written

# Colours (RGB) of what is drawn over the frame.
HEAT_LOW = np.array([200.0, 30.0, 30.0])  # q(B) of a cell near 10^-HEAT_DECADES
HEAT_HIGH = np.array([255.0, 230.0, 40.0])  # q(B) of a cell near 1
HEAT_DECADES = 3.0  # q(B) from 10^-3 (invisible) to 1 (HEAT_ALPHA opaque), log scale
HEAT_ALPHA = 0.75
BLOCK_COLOUR = (60, 230, 90)
GAZE_COLOUR = (40, 220, 255)
TARGET_COLOUR = (255, 60, 220)
CAPTION_BG = (18, 18, 18)
CAPTION_FG = (235, 235, 235)

# Sizes in image pixels (before the upscale).
GAZE_ARM_PX = 6.0  # the cross's arms reach this far from the eye
GAZE_GAP_PX = 1.5  # and leave the eye's own pixel free
TARGET_HALF_PX = 6.0  # half the y* bar's length along x
CAPTION_PX = 8  # height of the caption strip
CAPTION_MIN = 20  # picture pixels: the caption's text stays legible at small scales


class VideoError(Exception):
    """A recording or an output that cannot make a video (exit status 2)."""


# --- the context of a frame: the newest belief of each level at its sim time -----------------


@dataclass(frozen=True)
class Context:
    """What the overlay draws beside one frame (None: nothing of that kind yet)."""

    sensory: SensoryBelief | None = None
    y_star: float | None = None
    player_x: float = -1.3  # m, the player's paddle line (physics.player_x by default)
    score: tuple[int, int] | None = None
    serve: int | None = None


@dataclass(frozen=True)
class _Sighting:
    """The state's few fields the overlay uses (a recording holds 100 of them a second)."""

    player_x: float
    score: tuple[int, int]
    serve: int


@dataclass
class Track:
    """One topic's values in sim-time order, with their times for bisection."""

    times: list[float] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)

    def add(self, t: float, value: Any) -> None:
        if self.times and t < self.times[-1]:  # out of order (another sender): keep sorted
            i = bisect.bisect_right(self.times, t)
            self.times.insert(i, t)
            self.values.insert(i, value)
        else:
            self.times.append(t)
            self.values.append(value)

    def at(self, t: float) -> Any:
        """The newest value stamped at or before t, or None."""
        i = bisect.bisect_right(self.times, t)
        return self.values[i - 1] if i else None


class Timeline:
    """The context messages of a recording, looked up by sim time (see :class:`Context`)."""

    def __init__(self, player_x: float = Context.player_x) -> None:
        self.player_x = player_x  # the paddle line until a physics/state says where it is
        self.sensory, self.proprio, self.state = Track(), Track(), Track()

    def add(self, key: str, msg: Message) -> None:
        """Keep what the overlay needs of a message; other keys and schemas are ignored."""
        if key == SENSORY_KEY and isinstance(msg, SensoryBelief):
            self.sensory.add(msg.t, msg)
        elif key == PROPRIO_KEY and isinstance(msg, ProprioBelief):
            self.proprio.add(msg.t, float(msg.y_star))
        elif key == STATE_KEY and isinstance(msg, PhysicsState):
            score = (int(msg.score_player), int(msg.score_opponent))
            self.state.add(msg.t, _Sighting(float(msg.player[0]), score, int(msg.serve)))

    def at(self, t: float) -> Context:
        """The newest of each kind stamped at or before sim time t."""
        state: _Sighting | None = self.state.at(t)
        return Context(
            sensory=self.sensory.at(t),
            y_star=self.proprio.at(t),
            player_x=state.player_x if state else self.player_x,
            score=state.score if state else None,
            serve=state.serve if state else None,
        )


def frame_rate(times: Sequence[float]) -> float:
    """The frames' own rate: 1 / the median spacing of their sim times (25 Hz for one
    frame or none, or times that do not advance)."""
    steps = np.diff(np.asarray(times, dtype=float))
    steps = steps[steps > 0]
    if not len(steps):
        return 25.0
    return round(float(1.0 / np.median(steps)), 3)


# --- one picture --------------------------------------------------------------------------


def compose(frame: Frame, ctx: Context, scale: int = 4) -> np.ndarray:
    """The RGB picture (uint8, (128 s + caption_height(s), 256 s, 3), s = scale) of one
    frame and its context: heat map, fixated block, gaze, y* mark and the caption below."""
    if scale < 1:
        raise ValueError(f"scale must be at least 1, got {scale}")
    rgb = np.repeat(frame.image[:, :, None].astype(np.float32), 3, axis=2)
    if ctx.sensory is not None:
        rgb = heat_overlay(rgb, ctx.sensory.q_ball)
    big = upscale(rgb.round().astype(np.uint8), scale)
    if ctx.sensory is not None:
        draw_block(big, ctx.sensory.block_lo, ctx.sensory.block_hi, scale)
    draw_gaze(big, frame.eye, scale)
    if ctx.y_star is not None:
        draw_target(big, ctx.player_x, ctx.y_star, scale)
    strip = caption(frame, ctx, big.shape[1], caption_height(scale))
    return np.concatenate([big, strip], axis=0)


def caption_height(scale: int) -> int:
    """The caption strip's height in picture pixels (even, as H.264's 4:2:0 wants)."""
    return max(CAPTION_PX * scale, CAPTION_MIN)


def upscale(image: np.ndarray, scale: int) -> np.ndarray:
    """Each pixel as a scale x scale square (nearest neighbour: the retina's pixels stay
    visible as pixels)."""
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def heat_weights(q: np.ndarray) -> np.ndarray:
    """v in [0, 1] per cell: log10 q(B) from -HEAT_DECADES (0) to 0 (1)."""
    with np.errstate(divide="ignore"):
        logq = np.log10(np.maximum(np.asarray(q, dtype=np.float64), 0.0))
    return np.clip(1.0 + logq / HEAT_DECADES, 0.0, 1.0)


def heat_overlay(rgb: np.ndarray, q: np.ndarray) -> np.ndarray:
    """rgb (grey image pixels as float RGB) with q(B) blended over it, each grid cell over
    its pixels: colour from HEAT_LOW to HEAT_HIGH and opacity up to HEAT_ALPHA as v grows,
    times the pixel's darkness, so the heat tints the table and the white ball shows through
    it (at the corner of four cells it would otherwise vanish in the brightest)."""
    rows, cols = q.shape
    cell = geo.IMAGE_HEIGHT // rows
    if (rows * cell, cols * cell) != (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH):
        raise ValueError(f"q(B) of shape {q.shape} does not tile the image")
    v = upscale(heat_weights(q), cell)[:, :, None]
    colour = HEAT_LOW + v * (HEAT_HIGH - HEAT_LOW)
    alpha = HEAT_ALPHA * v * (1.0 - rgb[:, :, :1] / 255.0)
    return rgb * (1.0 - alpha) + colour * alpha


def _to_big(row: float, col: float, scale: int) -> tuple[int, int]:
    """Continuous image pixel coordinates as the upscaled picture's pixel indices."""
    return round(float(row) * scale), round(float(col) * scale)


def fill(img: np.ndarray, r0: int, r1: int, c0: int, c1: int, colour: Sequence[int]) -> None:
    """Paint img[r0:r1, c0:c1], clipped into the picture."""
    h, w = img.shape[:2]
    r0, r1 = max(r0, 0), min(r1, h)
    c0, c1 = max(c0, 0), min(c1, w)
    if r0 < r1 and c0 < c1:
        img[r0:r1, c0:c1] = colour


def outline(
    img: np.ndarray, r0: int, r1: int, c0: int, c1: int, colour: Sequence[int], width: int
) -> None:
    """A rectangle's border, ``width`` pixels wide inside the box [r0, r1) x [c0, c1)."""
    fill(img, r0, r0 + width, c0, c1, colour)
    fill(img, r1 - width, r1, c0, c1, colour)
    fill(img, r0, r1, c0, c0 + width, colour)
    fill(img, r0, r1, c1 - width, c1, colour)


def line_width(scale: int) -> int:
    """Lines a little over half an image pixel wide, at least one picture pixel."""
    return max(1, (scale + 1) // 2)


def draw_block(img: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: int) -> None:
    """The fixated block, world corners lo (min x, min y) and hi (max x, max y), outlined
    just outside its pixels so the heat inside stays visible."""
    r0, c0 = _to_big(*geo.world_to_pixel(lo[0], hi[1]), scale)
    r1, c1 = _to_big(*geo.world_to_pixel(hi[0], lo[1]), scale)
    w = line_width(scale)
    outline(img, r0 - w, r1 + w, c0 - w, c1 + w, BLOCK_COLOUR, w)


def draw_gaze(img: np.ndarray, eye: np.ndarray, scale: int) -> None:
    """A cross at the eye's position (normalised), its centre left open."""
    row, col = geo.world_to_pixel(*geo.norm_to_world(eye[0], eye[1]))
    r, c = _to_big(row, col, scale)
    w = line_width(scale)
    arm, gap = round(GAZE_ARM_PX * scale), round(GAZE_GAP_PX * scale)
    lo, hi = -(w // 2), w - w // 2
    fill(img, r - arm, r - gap, c + lo, c + hi, GAZE_COLOUR)
    fill(img, r + gap, r + arm, c + lo, c + hi, GAZE_COLOUR)
    fill(img, r + lo, r + hi, c - arm, c - gap, GAZE_COLOUR)
    fill(img, r + lo, r + hi, c + gap, c + arm, GAZE_COLOUR)


def draw_target(img: np.ndarray, player_x: float, y_star: float, scale: int) -> None:
    """Level 3's paddle target y*: a bar across the player's paddle line at y = y*."""
    row, col = geo.world_to_pixel(player_x, y_star)
    r, c = _to_big(row, col, scale)
    half, w = round(TARGET_HALF_PX * scale), line_width(scale)
    fill(img, r - w, r + w, c - half, c + half, TARGET_COLOUR)


def caption_text(frame: Frame, ctx: Context) -> str:
    """The caption: sim time, score, serve, acuity, y* and the peak of q(B)."""
    parts = [f"t {frame.t:.2f} s"]
    if ctx.score is not None:
        parts.append(f"score {ctx.score[0]}:{ctx.score[1]}  serve {ctx.serve}")
    parts.append(f"gaze h={frame.acuity}")
    if ctx.sensory is not None:
        parts.append(f"q(B) max {float(ctx.sensory.q_ball.max()):.2f}")
    if ctx.y_star is not None:
        parts.append(f"y* {ctx.y_star:+.2f} m")
    return "   ".join(parts)


LEGEND = (
    ("q(B)", HEAT_HIGH),
    ("block", BLOCK_COLOUR),
    ("gaze", GAZE_COLOUR),
    ("y*", TARGET_COLOUR),
)


def caption(frame: Frame, ctx: Context, width: int, height: int) -> np.ndarray:
    """The caption strip (height x width RGB): the text on the left, a colour legend of the
    overlay on the right."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (width, height), CAPTION_BG)
    draw = ImageDraw.Draw(strip)
    font = _font(max(8, round(height * 0.6)))
    pad = max(2, height // 6)
    draw.text((pad, height / 2), caption_text(frame, ctx), fill=CAPTION_FG, font=font, anchor="lm")
    x = width - pad
    for name, colour in reversed(LEGEND):
        x -= draw.textlength(name, font=font)
        draw.text((x, height / 2), name, fill=tuple(int(v) for v in colour), font=font, anchor="lm")
        x -= 2 * pad
    return np.asarray(strip)


_FONTS: dict[int, Any] = {}


def _font(size: int) -> Any:
    """Pillow's built-in font at a pixel size (cached: one per picture size)."""
    font = _FONTS.get(size)
    if font is None:
        from PIL import ImageFont

        font = _FONTS[size] = ImageFont.load_default(size=size)
    return font


# --- encoding -----------------------------------------------------------------------------


class Writer(Protocol):
    """Takes RGB pictures of one size in order; close() finishes the file."""

    def write(self, rgb: np.ndarray) -> None: ...

    def close(self) -> None: ...


class Mp4Writer:
    """H.264 in MP4 through PyAV (libx264, yuv420p: even sizes; constant rate fps)."""

    def __init__(self, path: Path, fps: float, crf: int = 20) -> None:
        import av

        self.rate = Fraction(fps).limit_denominator(1001)
        self.container = av.open(str(path), mode="w")
        self.stream: Any = None
        self.crf = crf
        self.count = 0

    def _open_stream(self, height: int, width: int) -> None:
        stream = self.container.add_stream("libx264", rate=self.rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": str(self.crf), "preset": "fast"}
        self.stream = stream

    def write(self, rgb: np.ndarray) -> None:
        import av

        if self.stream is None:
            self._open_stream(*rgb.shape[:2])
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.count
        frame.time_base = 1 / self.rate
        self.count += 1
        self.container.mux(self.stream.encode(frame))

    def close(self) -> None:
        if self.stream is not None:
            self.container.mux(self.stream.encode(None))
        self.container.close()


class GifWriter:
    """An animated GIF through Pillow (an adaptive palette per frame; looping). Pillow
    writes the file at close(), holding the frames (1 byte a pixel) until then."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.frames: list[Any] = []

    def write(self, rgb: np.ndarray) -> None:
        from PIL import Image

        self.frames.append(Image.fromarray(rgb).quantize(colors=256, dither=Image.Dither.NONE))

    def close(self) -> None:
        if not self.frames:
            return
        first, *rest = self.frames
        duration = round(1000.0 / self.fps)  # ms; GIF keeps hundredths of a second
        first.save(self.path, save_all=True, append_images=rest, duration=duration, loop=0)
        self.frames = []


def open_writer(path: Path, fps: float) -> Writer:
    """The writer for the output's extension (.mp4 or .gif)."""
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        return Mp4Writer(path, fps)
    if suffix == ".gif":
        return GifWriter(path, fps)
    raise VideoError(f"--out {path}: unknown extension {path.suffix!r} (use .mp4 or .gif)")


def render(
    frames: Iterable[tuple[Frame, Context]],
    writer: Writer,
    scale: int,
    advance: Callable[[], None] = lambda: None,
) -> tuple[int, tuple[int, int] | None]:
    """Compose and write every frame; returns (count, (height, width) of a picture)."""
    count, size = 0, None
    try:
        for frame, ctx in frames:
            picture = compose(frame, ctx, scale)
            writer.write(picture)
            count, size = count + 1, picture.shape[:2]
            advance()
    finally:
        writer.close()
    return count, size


# --- reading a recording ------------------------------------------------------------------


def check_recording(path: Path) -> None:
    """Refuse a path that is not an MCAP file (aifpong.recording.files's check, as a VideoError)."""
    from aifpong.recording.files import RecordingError, check_input

    try:
        check_input(path)
    except RecordingError as exc:
        raise VideoError(f"{exc} (make one with `aifpong sim ... --record OUT.mcap`)") from None


# A recording's reader: (path, keys) -> (key, log time, message) in log-time order.
Reader = Callable[[Path, Sequence[str]], Iterable[tuple[str, float, Message]]]


def read_recording(path: Path, keys: Sequence[str]) -> Iterator[tuple[str, float, Message]]:
    """The messages of an MCAP recording on these keys (aifpong.recording.files), a failure to
    read it as a VideoError."""
    from aifpong.recording.files import RecordingError, read_messages

    try:
        yield from read_messages(path, keys=list(keys))
    except (RecordingError, OSError) as exc:
        raise VideoError(f"{path}: cannot read the recording: {exc}") from None


def in_window(t: float, start: float | None, end: float | None) -> bool:
    """Whether sim time t lies in [start, end] (an open side when None)."""
    return (start is None or t >= start) and (end is None or t <= end)


def scan(
    path: Path, player_x: float = Context.player_x, reader: Reader = read_recording
) -> tuple[Timeline, list[float]]:
    """First pass: the context timeline and the sim times of every frame."""
    timeline, times = Timeline(player_x), []
    for key, _, msg in reader(path, (FRAME_KEY, *CONTEXT_KEYS)):
        if key == FRAME_KEY:
            if isinstance(msg, Frame):
                times.append(msg.t)
        else:
            timeline.add(key, msg)
    return timeline, times


def frames_of(
    path: Path,
    timeline: Timeline,
    start: float | None,
    end: float | None,
    reader: Reader = read_recording,
) -> Iterator[tuple[Frame, Context]]:
    """Second pass: each frame in the window with its context."""
    for key, _, msg in reader(path, (FRAME_KEY,)):
        if key == FRAME_KEY and isinstance(msg, Frame) and in_window(msg.t, start, end):
            yield msg, timeline.at(msg.t)


def no_frames_message(
    path: Path, times: Sequence[float], start: float | None, end: float | None
) -> str:
    """Why there is nothing to draw: no frames at all (and how to record them), or none in
    the window (and where the frames lie)."""
    if times:
        lo = "the start" if start is None else f"t={start:g} s"
        hi = "the end" if end is None else f"t={end:g} s"
        return (
            f"{path}: no {FRAME_KEY} messages from {lo} to {hi}; its {len(times)} frames "
            f"lie between t={min(times):.3f} and t={max(times):.3f} s"
        )
    return (
        f"{path}: no {FRAME_KEY} messages, which the video is made of: record with "
        "`aifpong sim ... --record OUT.mcap` (it publishes camera/frame at 25 Hz)"
    )


def check_request(out: Path, start: float | None, end: float | None) -> str:
    """Refuse an output or a window that cannot be made (before reading anything); the
    output's format (its lower-case extension)."""
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise VideoError(f"--out {out}: unknown extension {out.suffix!r} (use .mp4 or .gif)")
    if not out.parent.is_dir():
        raise VideoError(f"--out {out}: folder {out.parent} does not exist")
    if start is not None and end is not None and end <= start:
        raise VideoError(f"--end {end} must come after --start {start}")
    return suffix


def make_video(
    source: Path,
    out: Path,
    fps: float | None = None,
    scale: int | None = None,
    start: float | None = None,
    end: float | None = None,
    progress: bool = False,
    player_x: float = Context.player_x,
    reader: Reader | None = None,
) -> dict[str, Any]:
    """The whole command without its parsing: check, scan, compose, encode; the summary.

    ``player_x`` is the paddle line where the recording has no physics/state; ``reader``
    reads the messages (None: the MCAP file at ``source``, checked first).
    """
    suffix = check_request(out, start, end)
    if reader is None:
        check_recording(source)
        reader = read_recording
    timeline, every = scan(source, player_x, reader)
    times = [t for t in every if in_window(t, start, end)]
    if not times:
        raise VideoError(no_frames_message(source, every, start, end))
    rate = fps if fps is not None else frame_rate(times)
    scale = scale if scale is not None else DEFAULT_SCALE[suffix]
    with _Progress(progress, len(times)) as advance:
        count, size = render(
            frames_of(source, timeline, start, end, reader), open_writer(out, rate), scale, advance
        )
    height, width = size or (0, 0)
    return {
        "out": str(out),
        "format": suffix[1:],
        "frames": count,
        "width": width,
        "height": height,
        "fps": round(rate, 6),
        "duration_s": round(count / rate, 6),
        "sim_start": times[0],
        "sim_end": times[-1],
        "bytes": out.stat().st_size,
    }


class _Progress:
    """A rich progress bar of frames written, on stderr (or nothing)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Callable[[], None]:
        if self.enabled:
            from rich.console import Console
            from rich.progress import Progress

            self._bar = Progress(console=Console(stderr=True), transient=True)
            self._bar.start()
            self._task = self._bar.add_task("frames", total=self.total)
        return self.advance

    def advance(self) -> None:
        if self._bar is not None:
            self._bar.advance(self._task)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()


# --- command line -------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not a positive number")
    return value


def _scale(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 16:
        raise argparse.ArgumentTypeError(f"{text} is not an integer in 1..16")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `aifpong video`."""
    parser.add_argument("recording", metavar="IN.mcap", help="a recording (aifpong sim --record)")
    parser.add_argument(
        "--out", required=True, metavar="FILE", help="the video: FILE.mp4 (H.264) or FILE.gif"
    )
    parser.add_argument(
        "--fps",
        type=_positive_float,
        default=None,
        help="frames per second (default: the frames' own rate, from their sim times)",
    )
    parser.add_argument(
        "--scale",
        type=_scale,
        default=None,
        help="each image pixel as SCALE x SCALE (default: 4 for MP4, 2 for GIF)",
    )
    parser.add_argument("--start", type=float, default=None, metavar="T", help="from sim time T s")
    parser.add_argument("--end", type=float, default=None, metavar="T", help="up to sim time T s")
    progress_option(parser)


def run(args: argparse.Namespace) -> int:
    """`aifpong video`: the summary as JSON on stdout; exit 2 with one line on stderr when
    the recording or the output will not do."""
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    cfg = getattr(args, "cfg", None)
    player_x = cfg.physics.player_x if cfg is not None else Context.player_x
    try:
        summary = make_video(
            Path(args.recording),
            Path(args.out),
            fps=args.fps,
            scale=args.scale,
            start=args.start,
            end=args.end,
            progress=progress,
            player_x=player_x,
        )
    except VideoError as exc:
        print(f"aifpong video: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m aifpong.recording.video ...`: the same as `aifpong video ...`."""
    parser = argparse.ArgumentParser(prog="aifpong video", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
