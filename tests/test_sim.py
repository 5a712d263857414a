"""The lockstep runner: scheduler semantics, determinism, real matches and the calibration."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import test_sweep
from conftest import ROOT, make_state  # tests/ is on sys.path (rootdir conftest)
from test_messages import assert_same_as_decoded, sample_messages
from test_sweep import _run_in_session, needs_ray

from aifpong import lockstep, match, sim
from aifpong.lockstep import Lockstep
from aifpong.match import simulate
from shared.config import load_config
from shared.messages import InteroBelief, Message, PaddleCmd, PhysicsState, ProprioBelief
from shared.service import Subscription

# --- scheduler semantics, on small fake cores (cores are a protocol) --------------------------


class Talker:
    """Publishes PaddleCmd(vy = k / 1000) on 'chat' at its k-th tick."""

    subscriptions: dict[str, Subscription] = {}

    def __init__(self, name: str = "talker", rate_hz: float = 100.0) -> None:
        self.name, self.rate_hz = name, rate_hz
        self.k = 0
        self.ticks: list[float] = []

    def handle(self, topic: str, msg: Message) -> None:  # pragma: no cover - no inputs
        raise AssertionError("the talker subscribes to nothing")

    def tick(self, t: float) -> list[tuple[str, Message]]:
        self.ticks.append(t)
        self.k += 1
        return [("chat", PaddleCmd(t=t, vy=self.k / 1000))]

    def extra_stats(self) -> dict[str, Any]:
        return {}


class Listener:
    """Records what it was handed before each tick: [(tick t, [(vy, seq, sender, t), ...])]."""

    def __init__(self, name: str, rate_hz: float, latest: bool, wake: bool = False) -> None:
        self.name, self.rate_hz = name, rate_hz
        self.subscriptions = {"chat": Subscription(PaddleCmd, latest=latest, wake=wake)}
        self.pending: list[tuple[float, int, str, float]] = []
        self.log: list[tuple[float, list]] = []

    def handle(self, topic: str, msg: Message) -> None:
        assert topic == "chat" and isinstance(msg, PaddleCmd)
        self.pending.append((msg.vy, msg.seq, msg.sender, msg.t))

    def tick(self, t: float) -> list[tuple[str, Message]]:
        self.log.append((t, self.pending))
        self.pending = []
        return []

    def extra_stats(self) -> dict[str, Any]:
        return {}


def test_latest_gets_the_newest_and_queue_gets_all_in_order():
    talker = Talker()
    newest = Listener("newest", 25.0, latest=True)
    every = Listener("every", 25.0, latest=False)
    sched = Lockstep([talker, newest, every])
    sched.run(lambda: False, t_max=0.2)
    assert len(talker.ticks) == 21  # t = 0, 0.01, ..., 0.2
    # At t = 0.04 the talker ticked 5 times (k = 1..5); the listeners last ticked at t = 0.
    t, got = newest.log[1]
    assert t == pytest.approx(0.04)
    assert got == [(0.005, 5, "talker", pytest.approx(0.04))]  # the newest, from this instant
    t, got = every.log[1]
    assert [m[0] for m in got] == [0.002, 0.003, 0.004, 0.005]  # every one since, in order
    assert [m[1] for m in got] == [2, 3, 4, 5]  # stamped sequence numbers
    assert sched.drops()["newest:chat"] == 21 - 6  # 6 ticks took one each; the rest superseded
    assert sched.drops()["every:chat"] == 0
    assert sched.counts["chat"].published == 21


class Forger(Talker):
    """Publishes, in turn, a valid command, one the encoder refuses (a NaN), and one only
    the decoder refuses (a big-endian state array, which validate lets through)."""

    subscriptions: dict[str, Subscription] = {}

    def tick(self, t: float) -> list[tuple[str, Message]]:
        self.k += 1
        kind = self.k % 3
        if kind == 1:
            return [("chat", PaddleCmd(t=t, vy=0.1))]
        if kind == 2:
            return [("chat", PaddleCmd(t=t, vy=math.nan))]
        state = sample_messages()[0]
        state.ball = state.ball.astype(">f8")
        return [("state", state)]


@pytest.mark.parametrize("wire", [False, True], ids=["in process", "wire"])
def test_refused_outputs_are_counted_alike_with_and_without_the_bytes(wire: bool) -> None:
    """What the encoder refuses is never published; what only the decoder refuses is
    published and counted bad by each subscriber (and once when nobody listens)."""
    listener = Listener("listener", 100.0, latest=False)
    reader = Listener("reader", 100.0, latest=False)
    reader.subscriptions = {"state": Subscription(PhysicsState, latest=False)}
    sched = Lockstep([Forger(), listener, reader], wire=wire)
    sched.run(lambda: False, t_max=0.08)  # 9 ticks, t = 0 ... 0.08: 3 of each kind
    chat, state = sched.counts["chat"], sched.counts["state"]
    assert (chat.published, chat.bad, chat.delivered) == (3, 3, 3)
    assert (state.published, state.bad, state.delivered) == (3, 3, 0)
    alone = Lockstep([Forger()], wire=wire)
    alone.run(lambda: False, t_max=0.08)
    assert (alone.counts["state"].published, alone.counts["state"].bad) == (3, 3)


def test_a_core_before_the_publisher_sees_the_previous_instant():
    early = Listener("early", 100.0, latest=True)
    talker = Talker()
    sched = Lockstep([early, talker])
    for _ in range(3):
        sched.step()
    assert [got for _, got in early.log] == [
        [],
        [(0.001, 1, "talker", 0.0)],
        [(0.002, 2, "talker", pytest.approx(0.01))],
    ]


def test_cores_tick_at_their_own_rates_and_wake_on_arrival():
    talker = Talker(rate_hz=10.0)
    slow = Listener("slow", 2.0, latest=True)
    woken = Listener("woken", 1.0, latest=True, wake=True)
    sched = Lockstep([talker, slow, woken])
    sched.run(lambda: sched.t >= 1.0 - 1e-12, t_max=10.0)
    assert [t for t, _ in slow.log] == pytest.approx([0.0, 0.5, 1.0])
    # woken ticks at t = 0 (due) and at each talker instant (a message arrived).
    assert len(woken.log) == 11 and all(len(got) == 1 for _, got in woken.log)
    assert sched.ticks[2] == 2  # its own schedule (t = 0, 1) was not moved by the wakes


def test_core_names_must_be_unique():
    with pytest.raises(ValueError):
        Lockstep([Talker(), Talker()])


@pytest.mark.parametrize("name", ["sensory", "proprio", "intero"])
def test_an_agent_level_that_reads_the_true_state_is_refused(name: str) -> None:
    """The lockstep runner refuses an agent level subscribed to physics/state or
    physics/event unless it takes the oracle's evidence by design; the world's services
    and the baselines may read them."""
    for topic in ("physics/state", "physics/event"):
        peeker = Listener(name, 10.0, latest=True)
        peeker.subscriptions = {topic: Subscription(PhysicsState, latest=True)}
        with pytest.raises(lockstep.TruthLeak, match=f"{name}.*{topic}"):
            Lockstep([Talker(), peeker])
        peeker.evidence = "oracle"
        Lockstep([Talker(), peeker])  # taking the oracle's evidence, it may
    for world_side in ("camera", "baseline"):
        reader = Listener(world_side, 10.0, latest=True)
        reader.subscriptions = {"physics/state": Subscription(PhysicsState, latest=True)}
        Lockstep([Talker(), reader])


def test_the_fovea_hierarchy_senses_only_through_its_senses(small_vision_model) -> None:
    """The whole hierarchy from vision: no agent level subscribes to the true state (the
    camera, the world's renderer, does)."""
    cores = match.agent_cores(load_config(), match.AIF_AGENT, match.LEVELS, small_vision_model[0])
    assert [c.name for c in cores] == ["camera", *match.LEVELS]
    for core in cores[1:]:
        assert not {"physics/state", "physics/event"} & set(core.subscriptions), core.name
    Lockstep(cores)


# --- real matches ----------------------------------------------------------------------------

KEYS = {
    "hits",
    "touches",
    "misses",
    "hit_rate",
    "score",
    "mean_hits_per_rally",
    "serves",
    "sim_seconds",
    "wall_seconds",
    "timeouts",
}


def without_wall(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "wall_seconds"}


def test_same_seed_same_result(cfg):
    a = simulate(cfg, "random", serves=6, seed=3)
    b = simulate(cfg, "random", serves=6, seed=3)
    assert without_wall(a) == without_wall(b)
    c = simulate(cfg, "random", serves=6, seed=4)
    assert without_wall(c) != without_wall(a)


@pytest.mark.parametrize("agent", ["random", "tracker", "intercept"])
def test_short_run_reports_sane_figures(cfg, agent):
    result = simulate(cfg, agent, serves=10, seed=0)
    assert set(result) >= KEYS
    assert result["serves"] == 10
    score = result["score"]
    assert score["player"] + score["opponent"] + result["timeouts"] == 10
    assert result["misses"] == score["opponent"]
    attempts = result["hits"] + result["misses"]
    assert attempts >= 1 and result["hit_rate"] == pytest.approx(result["hits"] / attempts)
    assert result["mean_hits_per_rally"] == pytest.approx(result["hits"] / 10)
    assert 10 * cfg.physics.serve_delay_s < result["sim_seconds"] < 10 * 20.0
    assert result["wall_seconds"] > 0


def test_calibration_on_200_serves(cfg):
    """The defaults' yardsticks on the same 200 serves (seed 0); about 50 s on one core."""
    rates = {agent: simulate(cfg, agent, 200, seed=0)["hit_rate"] for agent in sim_agents()}
    assert rates["random"] < 0.30, rates
    assert 0.75 <= rates["tracker"] <= 0.92, rates
    assert rates["intercept"] >= 0.97, rates


def sim_agents() -> tuple[str, ...]:
    from services.baseline.core import AGENTS

    return AGENTS


# --- the command line --------------------------------------------------------------------------


def test_cli_prints_one_json_object(capsys):
    code = sim.main(["--agent", "tracker", "--serves", "3", "--seed", "2", "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["agent"] == "tracker" and result["seed"] == 2 and result["serves"] == 3


def test_cli_table_and_overrides(capsys):
    code = sim.main(["--serves", "2", "--set", "baseline.agent=random", "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "random" in out and "hit rate" in out


@pytest.mark.parametrize(
    "argv",
    [["--set", "physics.paddle_speed=-1"], ["--set", "physics.nonsense=1"], ["--seed", "-5"]],
)
def test_cli_config_errors_exit_2(capsys, argv):
    assert sim.main(["--serves", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aifpong sim: ") and ("config key" in err or "seed" in err)


def test_level_four_learning_curve_and_its_figure(capsys, tmp_path):
    """--plot-learning writes a PNG of the per-rally hits that --json reports."""
    figure = tmp_path / "learning.png"
    argv = ["--agent", "aif", "--vision", "oracle", "--levels", "proprio,intero", "--naive"]
    code = sim.main([*argv, "--serves", "3", "--plot-learning", str(figure), "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["hits_per_rally"]) == 3 and sum(result["hits_per_rally"]) == result["hits"]
    assert result["hits_per_rally_first50"] == pytest.approx(np.mean(result["hits_per_rally"]))
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--levels", "proprio", "--naive"], "--naive is level 4's"),
        (["--plot-learning", "curve.jpg"], "a .png file"),
        (["--plot-learning", "/no/such/folder/curve.png"], "does not exist"),
        (["--levels", "proprio", "--save-counts", "c.npz"], "are level 4's"),
        (["--load-counts", "/no/such/counts.npz"], "no such counts file"),
        (["--naive", "--load-counts", "/no/such/counts.npz"], "no such counts file"),
    ],
)
def test_learning_options_refuse_what_cannot_work(capsys, argv, words):
    assert sim.main(["--agent", "aif", "--vision", "oracle", "--serves", "1", *argv]) == 2
    assert words in capsys.readouterr().err


def test_the_defaults_run_the_whole_hierarchy_from_vision() -> None:
    """`sim --agent aif` with nothing else: every level, fovea evidence (the config's)."""
    from aifpong.match import parse_levels

    cfg = load_config()
    assert cfg.proprio.evidence == "fovea" and cfg.proprio.fuse_prediction
    assert parse_levels(None, cfg.proprio.evidence) == match.LEVELS
    assert cfg.up.services == ["physics", "camera", "sensory", "proprio", "intero"]
    naive = match.naive_agent(cfg)
    assert naive.intero.naive and not naive.proprio.fuse_prediction


def test_learned_counts_are_saved_and_a_run_starts_from_them(capsys, tmp_path):
    """--save-counts writes what two rallies taught (more than the rules' prior held);
    --load-counts starts from it and, learning off, leaves it as it was; a file from
    another grid is refused, naming the file."""
    from services.intero import model as m

    saved, again = tmp_path / "counts.npz", tmp_path / "again.npz"
    argv = ["--agent", "aif", "--vision", "oracle", "--serves", "2", "--json"]
    assert sim.main([*argv, "--save-counts", str(saved)]) == 0
    cfg = load_config()
    bins = m.Bins.of(cfg.physics, cfg.intero)
    prior = m.Counts.initial(bins, cfg.physics, cfg.intero)
    learned = m.Counts.load(saved, bins)
    assert learned.a.sum() > prior.a.sum() and learned.b.sum() > prior.b.sum()
    frozen = ["--set", "intero.learn=false"]
    assert sim.main([*argv, *frozen, "--load-counts", str(saved), "--save-counts", str(again)]) == 0
    kept = m.Counts.load(again, bins)
    assert np.array_equal(kept.a, learned.a) and (kept.b != learned.b).nnz == 0
    capsys.readouterr()
    other = ["--set", "intero.x_bins=4", "--load-counts", str(saved)]
    assert sim.main([*argv, *other]) == 2
    err = capsys.readouterr().err
    assert "intero.load_counts" in err and str(saved) in err and "grid" in err


# The Ray tests' fixture: a short RAY_TMPDIR of their own, and no Ray process left after.
ray_env = test_sweep.ray_env
# The tiny vision model --compare's fovea variants share, trained by whichever run comes first.
TINY_VISION = ["vision.train_frames=200", "vision.segment_frames=100", "vision.test_frames=20"]
# What --compare reports that the runs measure of the machine, not of the match.
TIMINGS = ("wall_seconds", "render_ms")
# The variants played again in this process: a baseline, levels 3+4, and the naive vision
# loop (short: it misses its first serve).
REPLAYED = ("tracker", "aif-oracle", "aif-fovea-naive")


def without_timings(result: dict[str, Any]) -> dict[str, Any]:
    """The result, nested dicts too, without the fields named in TIMINGS."""
    return {
        k: without_timings(v) if isinstance(v, dict) else v
        for k, v in result.items()
        if k not in TIMINGS
    }


@pytest.fixture(scope="module")
def tiny_vision(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """The --set settings of the tiny vision model, saved in a folder of the module's own."""
    model = tmp_path_factory.mktemp("compare") / "vision.npz"
    return [f"vision.model_path='{model}'", *TINY_VISION]


def compare_argv(settings: list[str]) -> list[str]:
    """`aifpong sim --compare` of one serve, two at a time, JSON, under these --set."""
    sets = [x for item in settings for x in ("--set", item)]
    return ["sim", "--compare", "--serves", "1", "--jobs", "2", "--json", *sets]


def assert_results_are_run_variants(results: dict[str, Any], settings: list[str]) -> None:
    """Every variant once, in VARIANTS order, each with sim --json's fields and one serve;
    the REPLAYED ones the very result run_variant (tracker: simulate) gives here."""
    assert list(results) == list(match.VARIANTS)
    cfg = load_config(None, settings)
    single = set(simulate(cfg, "tracker", serves=1, seed=0))
    for name, result in results.items():
        assert set(result) >= single and result["serves"] == 1, name
    assert results["aif-fovea"]["levels"] == ["sensory", "proprio", "intero"]
    assert results["aif-oracle-no-intero"]["levels"] == ["proprio"]
    assert without_timings(results["tracker"]) == without_timings(simulate(cfg, "tracker", 1, 0))
    for name in REPLAYED:
        replayed = without_timings(match.run_variant(cfg, name, 1, 0))
        assert without_timings(results[name]) == replayed, name


@needs_ray
def test_compare_is_a_sweep_on_a_local_ray(ray_env: dict[str, str], tiny_vision: list[str]):
    """--compare on a real local Ray of --jobs CPUs: the variants' results are run_variant's."""
    result = _run_in_session([*compare_argv(tiny_vision), "--no-progress"], ray_env)
    assert result.returncode == 0, result.stderr
    assert "8 runs on a local Ray of 2 CPUs" in result.stderr
    assert_results_are_run_variants(json.loads(result.stdout), tiny_vision)


def test_compare_without_ray_runs_in_local_processes(tiny_vision: list[str]):
    """`import ray` made to fail as when the extra is missing (None in sys.modules), then
    the real command line: the local worker processes play the same, said once."""
    code = (
        "import sys; sys.modules['ray'] = None; from aifpong import cli; "
        f"sys.exit(cli.main({[*compare_argv(tiny_vision), '--progress']!r}))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("pip install -e '.[sweep]'") == 1, result.stderr
    assert "aifpong sim --compare: 8/8 #" in result.stderr  # the sweep's progress lines
    assert "Traceback" not in result.stderr
    assert_results_are_run_variants(json.loads(result.stdout), tiny_vision)


def test_compare_refuses_the_options_it_sets_itself(capsys):
    assert sim.main(["--compare", "--agent", "tracker", "--serves", "1"]) == 2
    assert "--compare runs its own variants: drop --agent" in capsys.readouterr().err


def test_add_arguments_leaves_the_callers_config_options_alone():
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", dest="sub_config")
    parser.add_argument("--set", dest="sub_set", action="append")
    sim.add_arguments(parser)  # must not clash with options the CLI already has
    args = parser.parse_args(["--agent", "intercept", "--set", "a.b=1", "--progress"])
    assert args.agent == "intercept" and args.sub_set == ["a.b=1"] and args.progress
    assert args.serves == 200 and args.seed == 0 and not args.json


def test_levels_follow_the_vision_and_refuse_what_cannot_run() -> None:
    from aifpong.match import parse_levels
    from shared.config import ConfigError

    assert parse_levels(None, "oracle") == ("proprio", "intero")
    assert parse_levels(None, "fovea") == ("sensory", "proprio", "intero")
    assert parse_levels("proprio, sensory", "oracle") == ("sensory", "proprio")
    assert parse_levels("intero,proprio", "oracle") == ("proprio", "intero")
    for text, evidence, words in [
        ("proprio", "fovea", "needs the sensory level"),
        ("sensory", "oracle", "must include proprio"),
        ("nonsense,proprio", "oracle", "unknown"),
    ]:
        with pytest.raises(ConfigError, match=words):
            parse_levels(text, evidence)


def test_the_full_vision_loop_follows_the_ball_in_lockstep(small_vision_model) -> None:
    """Three serves with camera, sensory and proprio (fovea evidence, a small model): the
    summary carries the fixations (25 per sim second); the gaze follows the ball (its
    block holds it on over 70 % of fixations: measured 88 %) and level 3 knows where it is
    (RMSE in play under 0.1 m: measured 3.8 cm)."""
    import dataclasses

    from shared.config import load_config

    cfg = load_config()
    cfg = dataclasses.replace(cfg, proprio=dataclasses.replace(cfg.proprio, evidence="fovea"))
    result = simulate(
        cfg, "aif", 3, seed=0, levels=("sensory", "proprio"), vision_model=small_vision_model[0]
    )
    gaze, rmse = result["gaze_on_ball_rate"], result["ball_rmse_in_play_m"]
    print(f"\ngaze on ball {gaze:.3f}, ball RMSE in play {rmse:.3f} m, hits {result['hits']}")
    assert result["levels"] == ["sensory", "proprio"] and result["evidence"] == "fovea"
    assert result["fixations"] == pytest.approx(result["sim_seconds"] * 25, abs=2)
    assert result["agent_stats"]["sensory"]["landings"] > 0.8 * result["fixations"]
    assert gaze > 0.7
    assert rmse < 0.1


def test_the_gaze_tap_counts_a_ball_in_its_block_edges_included() -> None:
    """Away from edges the tap agrees with in_block of the centre's level-3 cell (2000
    random points, every acuity); a ball resting on the table's centre, the corner of four
    cells (and of four blocks at every acuity), lies in each of them."""
    from aifpong.match import GazeTap
    from services.sensory.mdp import in_block
    from shared import geometry as geo

    tap = GazeTap()
    rng = np.random.default_rng(0)
    for x, y in rng.uniform([-1.49, -0.74], [1.49, 0.74], (2000, 2)):
        row, col = geo.world_to_cell(x, y, 3)
        B = int(row) * 32 + int(col)
        L, h = int(rng.integers(512)), int(rng.integers(1, 6))
        assert tap.holds(L, h, np.array([x, y])) == in_block(B, L, h, 32)
    centre = np.zeros(2)
    for h in range(1, 6):
        for L in (7 * 32 + 15, 7 * 32 + 16, 8 * 32 + 15, 8 * 32 + 16):
            assert tap.holds(L, h, centre)


def test_the_target_tap_judges_targets_against_the_crossing_and_the_reachable_crossing():
    """Two crossings of the line x = -1 (at y = 0.2 and at y = 0.75, beyond the centre's
    travel 0.6), level 3's target 0.6 throughout and level 4's 0.0: errors 0.4 and 0.15
    against y_c; 0.4 and 0.0 against the reachable crossing; level 4's 0.2 / 0.75 and
    0.2 / 0.6."""
    samples = {type(msg): msg for msg in sample_messages()}
    level3, level4 = samples[ProprioBelief], samples[InteroBelief]
    tap = match.TargetTap(line=-1.0, travel=0.6)
    for t0, y in ((0.0, 0.2), (10.0, 0.75)):
        for k in range(200):  # the ball from x = 0 toward the player at 1 m/s
            t = t0 + 0.01 * k
            tap("physics/state", make_state(t, (-0.01 * k, y, -1.0, 0.0)))
            tap("proprio/belief", dataclasses.replace(level3, t=t, y_star=0.6))
            tap("intero/belief", dataclasses.replace(level4, t=t, y_star=0.0))
    out = tap.summary()
    assert out["crossings"] == 2 and out["crossings_beyond_travel"] == 1
    assert out["target_error_m_p50"] == pytest.approx(np.percentile([0.4, 0.15], 50))
    assert out["target_reach_error_m_p90"] == pytest.approx(np.percentile([0.4, 0.0], 90))
    assert out["l4_target_error_m_p90"] == pytest.approx(np.percentile([0.2, 0.75], 90))
    assert out["l4_target_reach_error_m_p50"] == pytest.approx(0.4)


def test_the_lockstep_hands_over_what_the_bus_would_carry(small_vision_model) -> None:
    """The whole hierarchy from vision, one serve: handed over in process (the default) or
    as bytes encoded and decoded for every subscriber (``wire``), the run is the same to
    the last digit (level 4's counts digest included); and every message handed over
    equals its decoded payload."""
    from services.physics.core import PhysicsCore
    from shared import messages

    cfg = load_config()
    model = small_vision_model[0]
    fast = simulate(cfg, "aif", 1, seed=5, vision_model=model)
    wired = simulate(cfg, "aif", 1, seed=5, vision_model=model, wire=True)
    for result in (fast, wired):
        result.pop("wall_seconds")
        result["agent_stats"]["camera"].pop("render_ms")  # a wall-clock health figure
    assert fast == wired
    assert fast["hits"] + fast["misses"] > 0

    cores = [PhysicsCore(cfg), *match.agent_cores(cfg, match.AIF_AGENT, match.LEVELS, model)]
    seen: list[messages.Message] = []
    Lockstep(cores, taps=[lambda _, msg: seen.append(msg)]).run(lambda: False, 1.0)
    assert {msg.SCHEMA for msg in seen} >= {"camera.fovea", "sensory.belief", "intero.belief"}
    for msg in seen:
        assert_same_as_decoded(messages.received(msg), messages.decode(messages.encode(msg)))


# A short run's figures, pinned so that a faster lockstep (#23) is seen to compute the same
# match (re-pinned only with a change of what the agent does, said in its commit). Counts
# (ints) must match exactly; real figures to PINNED_REL, which leaves room for reordered
# sums (round-off) and none for a single changed decision (one saccade or paddle step
# moves them by far more).
PINNED_REL = 1e-6
PINNED_FIELDS = (
    "hits",
    "misses",
    "touches",
    "score",
    "steps",
    "messages",
    "fixations",
    "ball_rmse_m",
    "ball_rmse_in_play_m",
    "gaze_on_ball_rate",
    "crossings",
    "target_error_m_p50",
    "l4_target_error_m_p50",
)
PINNED: dict[str, dict[str, Any]] = {
    "vision": {
        "hits": 1,
        "misses": 0,
        "touches": 1,
        "score": {"player": 1, "opponent": 0},
        "steps": 1965,
        "messages": 3690,
        "fixations": 98,
        "ball_rmse_m": 0.031293247930287704,
        "ball_rmse_in_play_m": 0.03260208980332191,
        "gaze_on_ball_rate": 0.9183673469387755,
        "crossings": 1,
        "target_error_m_p50": 0.003991767079819519,
        "l4_target_error_m_p50": 0.02327912881936714,
    },
    "oracle": {
        "hits": 3,
        "misses": 0,
        "touches": 3,
        "score": {"player": 3, "opponent": 0},
        "steps": 5035,
        "messages": 4107,
        "fixations": 0,
        "ball_rmse_m": 0.0018563018594489342,
        "ball_rmse_in_play_m": 0.001946230157985554,
        "gaze_on_ball_rate": None,
        "crossings": 3,
        "target_error_m_p50": 0.05396167931893481,
        "l4_target_error_m_p50": 0.01814783337604342,
    },
}


def _pinned_view(result: dict[str, Any]) -> dict[str, Any]:
    return {key: result[key] for key in PINNED_FIELDS}


@pytest.mark.parametrize("evidence", ["vision", "oracle"])
def test_a_short_run_computes_the_pinned_match(evidence: str, small_vision_model) -> None:
    """The whole hierarchy (from vision with the small weak models, one serve; on the true
    ball, levels 3+4, three serves) gives the figures pinned in PINNED: the lockstep's
    speed-ups change how the match is computed, never what."""
    overrides = [] if evidence == "vision" else ["proprio.evidence='oracle'"]
    cfg = load_config(overrides=overrides)
    serves = 1 if evidence == "vision" else 3
    result = simulate(cfg, "aif", serves, seed=7, vision_model=small_vision_model[0])
    got = _pinned_view(result)
    want = PINNED[evidence]
    assert got.keys() == want.keys()
    for key, value in want.items():
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, rel=PINNED_REL), key
        else:
            assert got[key] == value, key
