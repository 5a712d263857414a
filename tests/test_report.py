"""`aifpong report`: the figures and index.html of a real lockstep match, a missing topic
skipping just its figure, the crossing points and counts on made-up messages, the
command line's refusals, and `aifpong sim --record` + `aifpong report` end to end."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
from conftest import make_state, run_aifpong

from aifpong import cli
from aifpong.recording import report
from shared.config import Config, load_config
from shared.messages import Message, PhysicsEvent

SEED = 1
SERVES = 2
PNG = b"\x89PNG\r\n\x1a\n"
ALL_FIGURES = {spec.name for spec in report.FIGURES}

Messages = list[tuple[str, float, Message]]


def play(cfg: Config, model: Any, serves: int) -> Messages:
    """A real lockstep match of the whole hierarchy (camera, sensory, proprio, intero)
    against the world, every published (topic, msg.t, msg) collected by a tap."""
    from aifpong.lockstep import Lockstep
    from aifpong.match import LEVELS, agent_cores, with_seed
    from services.physics.core import PhysicsCore

    cfg = with_seed(cfg, SEED)
    physics = PhysicsCore(cfg)
    messages: Messages = []
    sched = Lockstep(
        [physics, *agent_cores(cfg, "aif", LEVELS, model)],
        taps=[lambda topic, msg: messages.append((topic, msg.t, msg))],
    )
    while physics.rallies_done < serves and sched.t < 30.0 * serves:
        sched.step()
    return messages


@pytest.fixture(scope="module")
def match(small_vision_model) -> Messages:
    """Two serves, camera/frame at 25 Hz as in a recording (sim --record)."""
    cfg = load_config(overrides=["camera.frame_rate_hz=25.0"])
    return play(cfg, small_vision_model[0], SERVES)


class IndexParser(HTMLParser):
    """The images, links, captions and section headings of an index.html."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []
        self.captions = 0
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        found = dict(attrs)
        if tag == "img":
            self.images.append(found["src"] or "")
        elif tag == "a":
            self.links.append(found["href"] or "")
        elif tag == "figcaption":
            self.captions += 1

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def parse_index(path: Path) -> IndexParser:
    parser = IndexParser()
    parser.feed(path.read_text(encoding="utf-8"))
    return parser


def assert_real_figure(path: Path) -> None:
    """A PNG of some size whose pixels are not all one colour."""
    assert path.read_bytes()[:8] == PNG, path
    assert path.stat().st_size > 20_000, path
    pixels = matplotlib.image.imread(path)[..., :3]
    assert pixels.std() > 0.02, path


def test_a_real_match_gets_every_figure_and_an_index_of_them(match: Messages, tmp_path: Path):
    """Every figure is drawn from a two-serve match of the whole hierarchy, each a real
    image; the index shows and links every one with a caption; the summary numbers are
    those of a match the agent played (the gaze mostly on the ball, level 3 within
    centimetres of it)."""
    lines: list[str] = []
    result = report.build_report(match, tmp_path, progress=lines.append)
    assert set(result["figures"]) == ALL_FIGURES and result["skipped"] == {}
    for fig in result["figures"].values():
        assert_real_figure(tmp_path / fig["file"])
    index = parse_index(Path(result["index"]))
    files = {fig["file"] for fig in result["figures"].values()}
    assert files <= set(index.images) and files <= set(index.links)
    assert index.captions == len(files)
    numbers = result["summary"]
    print(f"\nreport summary: {json.dumps(numbers)}")
    assert numbers["serves"] == SERVES and numbers["duration_s"] > 5.0
    assert numbers["hits"] + numbers["misses"] > 0 and numbers["crossings"] > 0
    assert 0.5 < numbers["gaze_on_ball_rate"] <= 1.0
    assert numbers["ball_rmse_in_play_m"] < 0.1
    assert any(line.startswith("figure 8/8") for line in lines)


def test_a_missing_topic_skips_just_its_figure_and_the_index_says_why(
    match: Messages, tmp_path: Path
):
    """Without camera/frame the scan path is not drawn, without intero/belief the
    learning curve is not; every other figure is, the EFE figure noting level 4's
    absence, and the index names the figures left out and the topic each lacked."""
    kept = [m for m in match if m[0] not in ("camera/frame", "intero/belief")]
    result = report.build_report(kept, tmp_path)
    assert set(result["skipped"]) == {"scan_path", "learning_curve"}
    assert "camera/frame" in result["skipped"]["scan_path"]
    assert "intero/belief" in result["skipped"]["learning_curve"]
    assert set(result["figures"]) == ALL_FIGURES - {"scan_path", "learning_curve"}
    assert "intero/belief" in result["figures"]["efe"]["note"]
    assert not (tmp_path / "scan_path.png").exists()
    for fig in result["figures"].values():
        assert_real_figure(tmp_path / fig["file"])
    index = parse_index(Path(result["index"]))
    text = " ".join(index.text)
    assert "Not drawn" in text and "scan_path.png" in text and "camera/frame" in text
    assert "scan_path.png" not in index.images


def test_crossings_and_counts_on_made_up_messages(tmp_path: Path):
    """The ball crossing the paddle line x_l = -1.255 m between two states is found at
    the interpolated time and y, a return when the player hits it; events give hits,
    misses and the hit rate; an empty gather has no series; a report of events alone draws
    only the timeline."""
    cfg = load_config()
    empty = report.Gatherer().finish(cfg, {})
    assert all(series is None for series in empty.series.values())
    states = [make_state(0.00, (-1.20, 0.10, -1.0, 0.0)), make_state(0.10, (-1.30, 0.20))]
    events = [
        PhysicsEvent(
            t=0.1,
            kind="hit",
            side="player",
            serve=1,
            score_player=0,
            score_opponent=0,
            ball=np.zeros(4),
        ),
        PhysicsEvent(
            t=0.5,
            kind="point",
            side="opponent",
            serve=1,
            score_player=0,
            score_opponent=1,
            ball=np.zeros(4),
        ),
    ]
    gatherer = report.Gatherer()
    for msg in [*states, *events]:
        gatherer.add("physics/event" if isinstance(msg, PhysicsEvent) else "physics/state", msg)
    data = gatherer.finish(cfg, {})
    c = report.crossings(data)
    assert data.line_x() == pytest.approx(-1.255)
    assert c.t == pytest.approx([0.055]) and c.y == pytest.approx([0.155])
    assert c.returned.tolist() == [True]
    counts = report.game_counts(data)
    assert (counts["hits"], counts["misses"], counts["hit_rate"]) == (1, 1, 0.5)
    only_events = report.build_report([("physics/event", e.t, e) for e in events], tmp_path)
    assert set(only_events["figures"]) == {"events"}
    assert "no proprio/belief messages" in only_events["skipped"]["ball_belief"]


def test_the_recorded_config_gives_the_paddle_line_else_the_fallback():
    """sim --record stores its config as JSON: its physics and intero sections are used
    (here player_x = -1.0), and a recording without one, or a broken one, gets the
    fallback."""
    recorded = load_config(overrides=["physics.player_x=-1.0"])
    fallback = load_config()
    meta = {"config": json.dumps(recorded.to_dict())}
    assert report.recorded_config(meta, fallback).physics.player_x == -1.0
    assert report.recorded_config({}, fallback) is fallback
    assert report.recorded_config({"config": "{not json"}, fallback) is fallback


@pytest.mark.parametrize(
    ("make", "extra", "words"),
    [
        (lambda d: d / "none.mcap", [], "no such file"),
        (lambda d: d / "bad.mcap", [], "not an MCAP file"),
        (lambda d: d / "good.mcap", ["--out-is-a-file"], "is not a folder"),
        (lambda d: d / "good.mcap", ["--keys", "camera/fovea"], "matches none"),
    ],
)
def test_the_command_refuses_what_it_cannot_use(make, extra, words, tmp_path, capsys):
    """A missing or non-MCAP input, an --out that is a file, --keys that select no report
    topic: exit 2 with one line saying so, no traceback."""
    from aifpong.recording.files import Recorder

    (tmp_path / "bad.mcap").write_text("hello")
    with Recorder(tmp_path / "good.mcap", "aifpong"):
        pass
    out = tmp_path / "out"
    if "--out-is-a-file" in extra:
        out.write_text("x")
        extra = []
    code = cli.main(["report", str(make(tmp_path)), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err


def test_sim_record_then_report_end_to_end(tmp_path: Path):
    """`aifpong sim --record` (one serve of levels 3 and 4 on oracle evidence: no camera,
    fast) and then `aifpong report` on its file: exit 0, progress on stderr, a JSON
    summary on stdout, every figure but the two of level 2 written (the index saying
    their topic is not in the recording), the run's seed from the recording's metadata."""
    match = tmp_path / "match.mcap"
    sim = run_aifpong(
        "sim",
        "--agent",
        "aif",
        "--vision",
        "oracle",
        "--levels",
        "proprio,intero",
        "--serves",
        "1",
        "--seed",
        str(SEED),
        "--record",
        str(match),
        "--json",
        "--no-progress",
    )
    assert sim.returncode == 0, sim.stderr[-2000:]
    out = tmp_path / "report"
    done = run_aifpong("report", str(match), "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "figure 8/8" in done.stderr
    result = json.loads(done.stdout)
    level2 = {"scan_path", "q_ball"}
    assert set(result["figures"]) == ALL_FIGURES - level2, result["skipped"]
    assert set(result["skipped"]) == level2
    assert all("in the recording" in why for why in result["skipped"].values())
    assert result["recording"]["complete"] and result["summary"]["ball_rmse_m"] < 0.05
    for fig in result["figures"].values():
        assert_real_figure(out / fig["file"])
    index = (out / "index.html").read_text(encoding="utf-8")
    assert f"seed {SEED}" in index and "no sensory/belief messages" in index
