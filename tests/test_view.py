"""The live view: its pure snapshot from hand-made messages, then its page in a real
browser (Debian's Chromium driven by Playwright) against a real match, `aifpong up --view`
with the whole hierarchy on the small vision model, and a recording of that match played
and sought with `aifpong view RUN.mcap`; and the starts it refuses.

One match serves every browser test (a module fixture). Screenshots go to /tmp/view_shots.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
from conftest import ROOT, Children, free_port, make_state, run_aifpong, small_vision_settings

from aifpong import cli
from aifpong.recording.files import Recorder
from aifpong.view_core import (
    FRAME_KEY,
    INTERO_KEY,
    PROPRIO_KEY,
    SENSORY_KEY,
    STATE_KEY,
    Player,
    Timeline,
    ellipse_2sigma,
    snapshot,
)
from shared import geometry as geo
from shared.bus import connected_bus
from shared.config import Config
from shared.messages import Frame, InteroBelief, ProprioBelief, SensoryBelief, encode

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SHOTS = Path("/tmp/view_shots")
SERVICES = ("physics", "camera", "sensory", "proprio", "intero")
START_TIMEOUT_S = 90.0
GAME = ["--set", "opponent.speed=0.35"]  # a slow opponent: points come within seconds
CANVASES = ("camera", "table", "plot-f3", "plot-f4", "plot-err")


# --- the pure part ------------------------------------------------------------------------


def _sensory(t: float, cell: tuple[int, int]) -> SensoryBelief:
    q = np.full((16, 32), 1e-6, dtype=np.float32)
    q[cell] = 1.0
    return SensoryBelief(
        t=t, q_ball=q / q.sum(), fixation=cell[0] * 32 + cell[1], acuity=2,
        target=np.zeros(2), eye=np.array([0.1, -0.2]), what=np.array([0.1, 0.9, 0.0, 0.0]),
        where_cell=0, where_p=0.5, g_best=np.zeros(3), fixation_t=t, ball_mean=np.zeros(2),
        ball_cov=np.eye(2) * 1e-4, sample_t=t, block_lo=np.array([-0.3, -0.1]),
        block_hi=np.array([-0.1, 0.2]), block_ratio=5.0,
    )  # fmt: skip


def _proprio(t: float, y_star: float, cov2: np.ndarray) -> ProprioBelief:
    cov = np.eye(8) * 1e-4
    cov[:2, :2] = cov2
    return ProprioBelief(
        t=t, mean=np.array([0.5, 0.1, -1.0, 0.0, 0.2, 0.0, -0.1, 0.0]), cov=cov,
        y_star=y_star, target_source="prediction", free_energy=-12.5, action=0.0,
        ball_seen=True, evidence_age_s=0.0, pred_t=np.zeros(0), pred_mean=np.zeros((0, 2)),
        pred_cov=np.zeros((0, 2, 2)), crossing_known=True, crossing_y=0.1, crossing_var=0.0004,
    )  # fmt: skip


def _intero(t: float, y_star: float) -> InteroBelief:
    n = 4
    return InteroBelief(
        t=t, grid=np.array([2, 2, 1], dtype="<i4"), q_ball=np.full(4, 0.25, dtype=np.float32),
        q_crossing=np.full(n, 1 / n), q_paddle=np.full(n, 1 / n), q_target=np.full(n, 1 / n),
        y_star=y_star, y_star_var=0.09, G=np.zeros(n), q_pi=np.full(n, 1 / n),
        outcome="nothing", free_energy=2.5,
    )  # fmt: skip


def test_a_snapshot_holds_what_each_panel_draws() -> None:
    """Hand-made messages in, the snapshot out: the 2-sigma ellipse of a rotated
    covariance, q(B)'s heat on its cell, the block and gaze in image pixels, level 2's
    belief of the frame's time over the frame, and the target error against the true
    ball's crossing (heading straight at the player's line at y = 0.1)."""
    tl = Timeline()
    tl.add(STATE_KEY, make_state(1.0, ball=(0.0, 0.1, -1.5, 0.0), player_y=0.0))
    tl.add(SENSORY_KEY, _sensory(1.0, (3, 4)))
    tl.add(SENSORY_KEY, _sensory(1.1, (5, 6)))  # after the frame: not drawn over it
    image = np.zeros((128, 256), dtype=np.uint8)
    tl.add(FRAME_KEY, Frame(t=1.05, image=image, eye=np.array([0.5, 0.5]), acuity=3))
    angle = math.radians(30)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov2 = rot @ np.diag([0.04**2, 0.01**2]) @ rot.T
    tl.add(PROPRIO_KEY, _proprio(1.1, y_star=0.3, cov2=cov2))
    tl.add(INTERO_KEY, _intero(1.1, y_star=-0.2))
    snap = snapshot(tl, 1.1, mode="live", game={}, services={}, dropped={"x": 2})
    json.dumps(snap)  # JSON as it stands

    e = snap["proprio"]["ellipse"]
    assert (e["rx"], e["ry"]) == pytest.approx((0.08, 0.02), abs=1e-4)
    assert math.sin(e["angle"] - angle) == pytest.approx(0.0, abs=1e-3)  # the axis, either way
    over_frame, newest = snap["frame_sensory"], snap["sensory"]
    assert over_frame["t"] == 1.0 and newest["t"] == pytest.approx(1.1)
    heat = np.array(over_frame["heat"]).reshape(16, 32)
    assert heat[3, 4] == 255 and heat.sum() == 255  # 1e-6 lies below the scale's 1e-3
    row0, col0 = geo.world_to_pixel(-0.3, 0.2)
    row1, col1 = geo.world_to_pixel(-0.1, -0.1)
    assert over_frame["block"] == pytest.approx([row0, col0, row1, col1], abs=1e-3)
    assert snap["frame"]["gaze"] == pytest.approx(geo.world_to_pixel(0.75, 0.375), abs=1e-3)
    assert snap["state"]["crossing_y"] == pytest.approx(0.1)
    assert snap["plots"]["err3"] == [[1.1, pytest.approx(0.2)]]
    assert snap["plots"]["err4"] == [[1.1, pytest.approx(0.3)]]
    assert snap["intero"]["y_star_sd"] == pytest.approx(0.3)
    assert snap["dropped_total"] == 2 and snap["game"]["score"] is None


def test_the_ellipse_of_a_round_covariance_has_equal_axes() -> None:
    e = ellipse_2sigma(np.eye(2) * 0.0025)
    assert e["rx"] == pytest.approx(0.1) and e["ry"] == pytest.approx(0.1)


def test_a_live_timeline_keeps_only_its_window() -> None:
    tl = Timeline(keep_s=5.0)
    image = np.zeros((128, 256), dtype=np.uint8)
    for i in range(1000):
        t = i * 0.1
        tl.add(STATE_KEY, make_state(t, ball=(0.0, 0.0, -1.0, 0.0)))
        tl.add(PROPRIO_KEY, _proprio(t, 0.0, np.eye(2) * 1e-4))
        if i % 2 == 0:
            tl.add(FRAME_KEY, Frame(t=t, image=image, eye=np.zeros(2), acuity=5))
    assert len(tl.state) <= 52 and len(tl.series["f3"]) <= 52
    assert len(tl.images) == 1 and tl.span() == pytest.approx((94.9, 99.9))


def test_the_player_plays_pauses_seeks_and_stops_at_the_end() -> None:
    p = Player(10.0, 14.0, t=0.0)
    assert p.t == 10.0 and not p.advance(1.0)
    p.control({"cmd": "play"})
    assert p.advance(1.5) and p.t == 11.5
    p.control({"cmd": "speed", "speed": 2})
    p.advance(0.5)
    assert p.t == 12.5
    p.control({"cmd": "seek", "t": 13.9})
    p.advance(1.0)
    assert p.t == 14.0 and not p.playing  # the end pauses it
    p.control({"cmd": "play"})
    assert p.t == 10.0 and p.playing  # again from the start
    for junk in ({"cmd": "seek", "t": "x"}, {"cmd": "seek", "t": float("nan")}, {"cmd": 3}, {}):
        p.control(junk)
    assert p.t == 10.0


def test_bad_starts_end_with_one_line_and_status_2(tmp_path: Path, capsys, monkeypatch) -> None:
    """A missing, foreign or empty recording, a port in use (view and up --view), and the
    missing extra: each one line on stderr and exit status 2, never a traceback. (Before
    the match starts: they need no bus, and `up` in a child, as it takes the signals.)"""
    foreign = tmp_path / "notes.mcap"
    foreign.write_text("not a recording\n")
    empty, one_state = tmp_path / "empty.mcap", tmp_path / "state.mcap"
    Recorder(empty, "aifpong").close()
    with Recorder(one_state, "aifpong") as rec:
        rec.write("physics/state", encode(make_state(1.0)), 1_000_000_000)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = str(busy.getsockname()[1])
        up = subprocess.Popen(
            [sys.executable, "-m", "aifpong.cli", "up", "--services", "physics", "--no-monitor",
             "--view", "--view-port", port, "--listen", f"tcp/127.0.0.1:{free_port()}",
             "--run-dir", str(tmp_path / "run")],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        runs = {
            "missing": (["view", str(tmp_path / "none.mcap")], "no such file"),
            "foreign": (["view", str(foreign)], "is not an MCAP file"),
            "empty": (["view", str(empty)], "holds nothing the view draws"),
            "port": (["view", str(one_state), "--port", port], f"cannot serve on 127.0.0.1:{port}"),
        }
        results = {}
        for name, (argv, _) in runs.items():
            results[name] = (cli.main(argv), capsys.readouterr().err)
        up_err = up.communicate(timeout=60)[1]
        results["up port"] = (up.returncode, up_err)
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "aiohttp", None)  # as if the view extra were not installed
        for name, argv in (("no extra", ["view"]), ("up no extra", ["up", "--view"])):
            results[name] = (cli.main(argv), capsys.readouterr().err)
    expected = {name: text for name, (_, text) in runs.items()}
    expected["up port"] = f"cannot serve on 127.0.0.1:{port}"
    expected["no extra"] = "aifpong view needs the view extra: pip install -e '.[view]'"
    expected["up no extra"] = "up --view needs the view extra: pip install -e '.[view]'"
    for name, (code, err) in results.items():
        assert code == 2, (name, err)
        assert expected[name] in err, (name, err)
        assert "Traceback" not in err, (name, err)
        print(f"{name}: {err.strip().splitlines()[-1]}")


# --- a real match, a real browser ------------------------------------------------------------


class Match:
    """`aifpong up --view` on its own router; its stderr kept (read by a thread)."""

    def __init__(self, children: Children, settings: list[str], tmp: Path) -> None:
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.proc = children.start(
            "--set", f'bus.connect=["{self.endpoint}"]', *GAME, *settings,
            "up", "--services", ",".join(SERVICES), "--view", "--view-port", "0",
            "--no-monitor", "--listen", self.endpoint,
            "--log-dir", str(tmp / "logs"), "--run-dir", str(tmp / "run"),
        )  # fmt: skip
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.url = self._wait_for_url()

    def _read(self) -> None:
        for line in iter(self.proc.stderr.readline, b""):
            self.err.append(line.decode(errors="replace"))

    def _wait_for_url(self) -> str:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            for line in list(self.err):
                found = re.search(r"view on (http://127\.0\.0\.1:\d+/)", line)
                if found:
                    return found.group(1)
            assert self.proc.poll() is None, "".join(self.err)[-3000:]
            time.sleep(0.1)
        raise AssertionError("up never logged the view's address:\n" + "".join(self.err)[-3000:])

    def snapshot(self) -> dict[str, Any]:
        with urllib.request.urlopen(self.url + "snapshot.json", timeout=10) as reply:
            return json.loads(reply.read())

    def wait_playing(self) -> None:
        """Until every service is alive and every panel has something to draw."""
        deadline = time.monotonic() + START_TIMEOUT_S
        snap: dict[str, Any] = {}
        while time.monotonic() < deadline:
            snap = self.snapshot()
            alive = {n for n, s in snap["services"].items() if s["state"] == "alive"}
            panels = ("state", "frame", "frame_sensory", "proprio", "intero")
            if set(SERVICES) <= alive and all(snap[p] for p in panels):
                return
            assert self.proc.poll() is None, "".join(self.err)[-3000:]
            time.sleep(0.5)
        raise AssertionError(f"the match never fed every panel: {json.dumps(snap)[:2000]}")


@pytest.fixture(scope="module")
def match(small_vision_model, tmp_path_factory) -> Iterator[Match]:
    tmp = tmp_path_factory.mktemp("view")
    model_file = small_vision_model[0].save(tmp / "vision.npz")
    group = Children()
    try:
        m = Match(group, small_vision_settings(model_file), tmp)
        m.wait_playing()
        yield m
    finally:
        group.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.skip("no chromium: apt-get install chromium (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        # Debian's Chromium; Playwright's own browser download is never used.
        chromium = pw.chromium.launch(executable_path=CHROMIUM)
        try:
            yield chromium
        finally:
            chromium.close()


# A live page is ready once it has drawn a few snapshots and a frame; a recording's
# page once it has drawn its first snapshot (paused at the start, perhaps before a frame).
LIVE_READY = "window.aifView && window.aifView.frames > 0 && window.aifView.snapshots > 2"
RECORDING_READY = "window.aifView && window.aifView.snapshots > 0"


@contextlib.contextmanager
def opened(browser: Any, url: str, ready: str = LIVE_READY) -> Iterator[Any]:
    """A page on url once ``ready`` holds; errors on the page fail the test."""
    page = browser.new_page(viewport={"width": 1440, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(url)
        page.wait_for_function(ready, timeout=20_000)
        yield page
        assert errors == []
    finally:
        page.close()


# The spread of a canvas's pixel values (R+G+B, every 7th pixel): 0 for a blank one.
SPREAD_JS = """(id) => {
  const c = document.getElementById(id);
  const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  let n = 0, s = 0, s2 = 0;
  for (let i = 0; i < d.length; i += 28) {
    const v = d[i] + d[i + 1] + d[i + 2];
    n += 1; s += v; s2 += v * v;
  }
  const m = s / n;
  return Math.sqrt(Math.max(s2 / n - m * m, 0));
}"""

# How q(B)'s hottest cell (of the belief drawn over the frame) shows on the camera
# canvas: red minus blue at four points inside it.
HEAT_JS = """() => {
  const snap = window.aifView.last, q = snap.frame_sensory;
  const c = document.getElementById("camera"), g = c.getContext("2d");
  const [rows, cols] = q.grid, s = c.width / snap.layout.image[1];
  const i = q.heat.indexOf(Math.max(...q.heat));
  const cell = snap.layout.image[0] / rows, r = Math.floor(i / cols), k = i % cols;
  return [0.25, 0.75].flatMap((a) => [0.25, 0.75].map((b) => {
    const x = Math.round((k + a) * cell * s), y = Math.round((r + b) * cell * s);
    const d = g.getImageData(x, y, 1, 1).data;
    return d[0] - d[2];
  }));
}"""


def spreads(page: Any) -> dict[str, float]:
    return {name: page.evaluate(SPREAD_JS, name) for name in CANVASES}


def shown(page: Any) -> dict[str, Any]:
    """What the page shows as text: the score, hit rate, and per service its loop rate
    and its outputs' rates."""
    return page.evaluate(
        """() => {
      const text = (id) => document.getElementById(id).textContent;
      const services = {};
      for (const tr of document.querySelectorAll("#services tbody tr[data-service]")) {
        const name = tr.dataset.service;
        const svc = services[name] || (services[name] = { rate_hz: null, out: {} });
        const cell = (f) => tr.querySelector(`[data-field="${f}"]`);
        if (cell("rate_hz") && cell("rate_hz").textContent) {
          svc.rate_hz = Number(cell("rate_hz").textContent);
        }
        if (tr.dataset.topic && cell("dir").textContent === "out") {
          svc.out[tr.dataset.topic] = Number(cell("topic_hz").textContent);
        }
      }
      return { score: [Number(text("score-player")), Number(text("score-opponent"))],
               hit_rate: text("hit-rate"), services };
    }"""
    )


def test_the_live_page_draws_every_panel(match: Match, browser: Any) -> None:
    with opened(browser, match.url) as page:
        page.wait_for_timeout(1500)  # a few frames and plot points
        got = spreads(page)
        tint = page.evaluate(HEAT_JS)
        page.screenshot(path=str(SHOTS / "live.png"), full_page=True)
        page.locator("#camera").screenshot(path=str(SHOTS / "live_camera.png"))
        page.locator("#table").screenshot(path=str(SHOTS / "live_table.png"))
        services = page.locator("#services").inner_text()
        caption = page.locator(".plots").inner_text()
    print(f"\ncanvas spreads {got}; heat tint (R - B) {tint}")
    assert all(value > 5.0 for value in got.values()), got
    # The frame is grey (R = B) and the block and gaze are green and cyan (R < B): red
    # above blue is the heat map's, faint when q(B) is spread thin, strong when it is sure.
    assert max(tint) > 5, tint
    for name in SERVICES:
        assert name in services
    assert "true ball will cross" in caption  # the page says which error it plots


def _agrees(page: dict[str, Any], name: str, monitor: dict[str, Any]) -> bool:
    """Whether the page showed service ``name`` as the monitor did: its loop rate and
    every output's rate, to the page's one decimal."""
    ours, theirs = page["services"].get(name), monitor["services"][name]
    if ours is None or ours["rate_hz"] is None:
        return False
    close = lambda a, b: b is not None and abs(a - b) <= 0.051  # noqa: E731
    outs = {t: i["rate_hz"] for t, i in theirs["topics"].items() if i["dir"] == "out"}
    outs.pop(f"{name}/stats", None)
    return close(ours["rate_hz"], theirs["rate_hz"]) and all(
        close(ours["out"].get(t, math.nan), rate) for t, rate in outs.items()
    )


def test_the_page_shows_what_the_monitor_shows(match: Match, browser: Any) -> None:
    """Score and per-service rates on the page against `aifpong monitor --once --json` on
    the same router: the page read every 0.2 s while the monitor runs and for a second and
    a half after, some reading shows each service's stats as the monitor printed them, and
    the score (stats come once a second, so the two may be a message apart)."""
    with opened(browser, match.url) as page:
        monitor = subprocess.Popen(
            [sys.executable, "-m", "aifpong.cli", "monitor", "--once", "--json",
             "--connect", match.endpoint],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        readings, until = [], None
        while until is None or time.monotonic() < until:
            readings.append(shown(page))
            if until is None and monitor.poll() is not None:
                until = time.monotonic() + 1.5
            page.wait_for_timeout(200)
        out, err = monitor.communicate()
    assert monitor.returncode == 0, err
    mon = json.loads(out)
    score = [mon["game"]["score"]["player"], mon["game"]["score"]["opponent"]]
    assert any(r["score"] == score for r in readings), (score, readings[0], readings[-1])
    for name in SERVICES:
        assert any(_agrees(r, name, mon) for r in readings), (name, mon["services"][name])


def test_the_page_follows_the_match(match: Match, browser: Any) -> None:
    """Over three seconds: sim time moves with the wall clock, the ball and level 3's
    belief move, frames come at about their 5 Hz and snapshots at about 10 Hz."""
    read = """() => ({ t: window.aifView.last.t, ball: window.aifView.last.state.ball,
      belief: window.aifView.last.proprio.ball, frames: window.aifView.frames,
      snapshots: window.aifView.snapshots, f3: window.aifView.last.plots.f3.length })"""
    with opened(browser, match.url) as page:
        # The window starts once the page has settled: what arrives as it connects (a
        # burst of queued frames) is not the rate.
        page.wait_for_timeout(1000)
        first = page.evaluate(read)
        page.wait_for_timeout(3000)
        last = page.evaluate(read)
    snapshots_hz = (last["snapshots"] - first["snapshots"]) / 3.0
    frames_hz = (last["frames"] - first["frames"]) / 3.0
    print(f"\nsnapshots {snapshots_hz:.1f} Hz, frames {frames_hz:.1f} Hz")
    assert 2.0 < last["t"] - first["t"] < 4.0
    assert last["ball"] != first["ball"] and last["belief"] != first["belief"]
    assert snapshots_hz >= 7.0 and 3.0 <= frames_hz <= 7.0
    assert last["f3"] > first["f3"] or last["f3"] >= 250  # the plot grows to its window


def test_a_message_that_fails_to_decode_is_dropped_and_counted(
    match: Match, browser: Any, cfg: Config
) -> None:
    with opened(browser, match.url) as page:
        before = int(page.locator("#dropped").get_attribute("data-total"))
        with connected_bus(cfg.bus, "test", connect=[match.endpoint]) as bus:
            time.sleep(0.5)  # the router learns of the subscribers
            for _ in range(5):
                bus.put_raw("sensory/belief", b"\xc1 not a belief")
            time.sleep(0.3)
        page.wait_for_function(
            f"Number(document.getElementById('dropped').dataset.total) >= {before + 5}",
            timeout=5000,
        )
        text = page.locator("#dropped").inner_text()
    assert "sensory/belief" in text


def _view(children: Children, *args: str) -> tuple[subprocess.Popen, str]:
    """`aifpong view ARGS --port 0` started; its page's address from its first line."""
    proc = children.start_text("view", *args, "--port", "0")
    line = proc.stdout.readline()
    found = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
    assert found, line + proc.stderr.read()[-2000:]
    return proc, found.group(1)


def test_a_recording_plays_and_seeks(match: Match, browser: Any, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    recorded = run_aifpong(
        "record", str(out), "--duration", "4", "--connect", match.endpoint, timeout=60
    )
    assert recorded.returncode == 0, recorded.stderr
    children = Children()
    try:
        proc, url = _view(children, str(out))
        with opened(browser, url, RECORDING_READY) as page:
            when = lambda: float(page.locator("#time").get_attribute("data-t"))  # noqa: E731
            playback = page.evaluate("window.aifView.last.playback")
            start, end = playback["start"], playback["end"]
            assert 3.0 < end - start < 5.0 and when() == pytest.approx(start)
            assert page.locator("#controls").is_visible()
            cpu0 = psutil.Process(proc.pid).cpu_times()
            clicked = time.monotonic()
            page.click("#play")
            page.wait_for_timeout(1500)
            page.click("#play")  # pause
            page.wait_for_function("document.getElementById('play').dataset.playing === 'false'")
            # Playback runs at 1x, so it can never play more than the wall time that passed
            # between the two clicks; a loaded machine only stretches that time.
            wall = time.monotonic() - clicked
            page.wait_for_timeout(200)
            played = when() - start
            cpu1 = psutil.Process(proc.pid).cpu_times()
            page.wait_for_timeout(500)
            assert when() - start == pytest.approx(played)  # paused: the time stands
            box = page.locator("#seek").bounding_box()
            page.mouse.click(box["x"] + 0.25 * box["width"], box["y"] + box["height"] / 2)
            page.wait_for_function(
                f"Math.abs(Number(document.getElementById('time').dataset.t) - {played + start})"
                " > 0.05",
                timeout=5000,
            )
            page.wait_for_timeout(300)
            sought = (when() - start) / (end - start)
            got = spreads(page)
            page.screenshot(path=str(SHOTS / "recording.png"), full_page=True)
        cores = sum(cpu1[:2]) - sum(cpu0[:2])
        print(
            f"\nplayed {played:.2f} s in {wall:.2f} s; sought to {sought:.2f};"
            f" view CPU {cores:.2f} s"
        )
        assert 1.0 < played < wall + 0.1
        assert sought == pytest.approx(0.25, abs=0.08)
        assert all(value > 5.0 for value in got.values()), got
    finally:
        children.close()
