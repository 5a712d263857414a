"""Level 3's core: the oracle's statistics, the tick contract, the game's rules followed from
the scoreboard, and the core closing the loop with the real physics under the lockstep
scheduler (the ball's embedding itself: tests/test_proprio_ball.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import make_state  # tests/ is on sys.path (rootdir conftest)

from aifpong.lockstep import Lockstep
from aifpong.match import simulate
from services.physics.core import PhysicsCore, sense_of
from services.proprio.core import (
    BELIEF_TOPIC,
    CMD_TOPIC,
    MAX_CATCHUP_STEPS,
    SANE_RANGE_M,
    SENSE_TOPIC,
    STATE_TOPIC,
    OracleEvidence,
    ProprioCore,
)
from services.proprio.model import OY, PY
from shared import world
from shared.bus import true_state_read
from shared.config import Config, load_config
from shared.messages import (
    Message,
    PaddleCmd,
    PhysicsState,
    PlayerSense,
    ProprioBelief,
    SensoryBelief,
    decode,
    encode,
)


@pytest.fixture
def cfg() -> Config:
    """Level 3 on the true ball (oracle evidence) unless a test asks for level 2's."""
    return load_config(overrides=["proprio.evidence='oracle'"])


def with_proprio(cfg: Config, **changes) -> Config:
    return dataclasses.replace(cfg, proprio=dataclasses.replace(cfg.proprio, **changes))


# --- the oracle ----------------------------------------------------------------------------


def test_oracle_rate_dropout_and_noise_have_the_asked_statistics() -> None:
    """Called at 100 Hz for 200 s with rate 25 Hz, dropout 0.2, noise 5 cm: a sample every
    4th call, 20 % of them lost (+-2 %), the noise's standard deviation 5 cm (+-5 %), zero
    mean; its precision 1 / (noise^2 + floor^2); the same seed gives the same samples."""

    def run(seed: int) -> tuple[OracleEvidence, list]:
        oracle = OracleEvidence(25.0, 0.05, 0.2, 0.002, seed)
        return oracle, [oracle(k / 100.0, np.array([0.3, -0.2])) for k in range(20000)]

    oracle, out = run(7)
    due = out[::4]
    assert all(o is None for i, o in enumerate(out) if i % 4)  # never between due times
    got = np.array([o for o in due if o is not None])
    assert len(got) == oracle.samples and oracle.samples + oracle.dropped == len(due)
    assert oracle.dropped / len(due) == pytest.approx(0.2, abs=0.02)
    err = got - np.array([0.3, -0.2])
    assert np.std(err, axis=0) == pytest.approx([0.05, 0.05], rel=0.05)
    assert np.abs(err.mean(axis=0)).max() < 0.003
    assert oracle.precision == pytest.approx(1.0 / (0.05**2 + 0.002**2))
    _, again = run(7)
    assert all(
        (a is None and b is None) or np.array_equal(a, b) for a, b in zip(out, again, strict=True)
    )


def test_oracle_at_rate_zero_answers_every_call_exactly() -> None:
    oracle = OracleEvidence(0.0, 0.0, 0.0, 0.002, 0)
    ball = np.array([0.1, 0.2])
    assert all(np.array_equal(oracle(0.01 * k, ball), ball) for k in range(50))


# --- the tick contract -----------------------------------------------------------------------


def outputs_of(core: ProprioCore, state: PhysicsState) -> dict[str, Message]:
    """Hand the core a world state as the bus would (the sense of it, and the true state
    itself when its evidence is the oracle's) and tick it at the state's time."""
    core.handle(SENSE_TOPIC, decode(encode(sense_of(state)), PlayerSense))
    if STATE_TOPIC in core.subscriptions:
        core.handle(STATE_TOPIC, decode(encode(state), PhysicsState))
    return {topic: decode(encode(msg)) for topic, msg in core.tick(state.t)}


def test_it_reads_the_true_state_only_for_the_oracle_evidence(cfg: Config) -> None:
    fovea, oracle = with_proprio(cfg, evidence="fovea"), with_proprio(cfg, evidence="oracle")
    assert true_state_read("proprio", ProprioCore(fovea).subscriptions) == []
    assert true_state_read("proprio", ProprioCore(oracle).subscriptions) == [STATE_TOPIC]


def test_one_command_and_belief_per_new_state_stamped_with_its_time(cfg: Config) -> None:
    core = ProprioCore(cfg)
    assert core.tick(0.0) == []  # nothing known yet: nothing said
    out = outputs_of(core, make_state(0.01, (0.5, 0.2, -1.0, 0.5)))
    assert set(out) == {CMD_TOPIC, BELIEF_TOPIC}
    cmd, belief = out[CMD_TOPIC], out[BELIEF_TOPIC]
    assert isinstance(cmd, PaddleCmd) and isinstance(belief, ProprioBelief)
    assert cmd.t == belief.t == 0.01 and cmd.vy == belief.action
    assert abs(cmd.vy) <= cfg.physics.paddle_speed
    assert belief.pred_t == pytest.approx(0.01 + np.array(cfg.proprio.prediction_horizons_s))
    assert core.tick(0.01) == []  # the same state again: nothing new to say


def test_a_lost_state_becomes_a_blind_step_and_a_long_gap_a_clock_jump(cfg: Config) -> None:
    core = ProprioCore(cfg)
    for k in range(1, 6):
        outputs_of(core, make_state(0.01 * k, (0.5 - 0.01 * k, 0.0, -1.0, 0.0)))
    assert core.steps == 5 and core.blind_steps == 0
    outputs_of(core, make_state(0.08, (0.42, 0.0, -1.0, 0.0)))  # 0.06, 0.07 never came
    assert core.steps == 8 and core.blind_steps == 2 and core.belief_t == pytest.approx(0.08)
    outputs_of(core, make_state(0.08 + 0.01 * (MAX_CATCHUP_STEPS + 5), (0.0, 0.0, 0.0, 0.0)))
    assert core.clock_jumps == 1 and core.steps == 9


def test_a_state_a_little_early_still_gets_its_step(cfg: Config) -> None:
    """Over the bus states come 8 or 12 ms apart at times (whole 2 ms physics steps on a
    wall-clock schedule): each one is answered, and the belief's clock follows them."""
    core = ProprioCore(cfg)
    times = np.cumsum([0.01, 0.008, 0.012, 0.01, 0.008, 0.012])
    said = [bool(outputs_of(core, make_state(t, (0.0, 0.0, 0.0, 0.0)))) for t in times]
    assert all(said) and core.steps == 6 and core.belief_t == pytest.approx(times[-1])


def test_a_slower_filter_rate_skips_states_between_its_steps(cfg: Config) -> None:
    core = ProprioCore(with_proprio(cfg, rate_hz=50.0))
    said = [
        bool(outputs_of(core, make_state(0.01 * k, (0.0, 0.0, 0.0, 0.0)))) for k in range(1, 11)
    ]
    assert said == [True, False] * 5 and core.steps == 5


def test_the_scoreboard_tells_the_rules_rest_then_serve_then_a_new_rally(cfg: Config) -> None:
    """Rally 1 waiting to be served: the ball held at rest at the centre whatever is seen;
    in play: launched with the serve's velocity moments; serve number 2: at rest again."""
    from services.proprio.ball import serve_moments

    core = ProprioCore(with_proprio(cfg, evidence="fovea"))
    waiting = dataclasses.replace(make_state(0.01), in_play=False)
    outputs_of(core, waiting)
    assert core.ball.resting and np.array_equal(core.ball.m, np.zeros(4))
    outputs_of(core, make_state(0.02))
    mean, _ = serve_moments(cfg.physics, 1)
    assert not core.ball.resting and core.ball.m[2:] == pytest.approx(mean)
    outputs_of(core, dataclasses.replace(make_state(0.03), serve=2, in_play=False))
    assert core.ball.resting and core.ball.rallies == 2


def level_two_finding(t: float, what, lo, hi, ratio: float, seen_at=(0.0, 0.0)) -> SensoryBelief:
    """A sensory/belief as level 2 sends it after a fixation on the box lo..hi."""
    return SensoryBelief(
        t=t,
        q_ball=np.full((16, 32), 1 / 512, np.float32),
        fixation=0,
        acuity=3,
        target=np.zeros(2),
        eye=np.zeros(2),
        what=np.asarray(what, dtype=float),
        where_cell=0,
        where_p=1.0,
        g_best=np.zeros(1),
        fixation_t=t - 0.04,
        ball_mean=np.asarray(seen_at, dtype=float),
        ball_cov=np.eye(2) * 1e-6,
        sample_t=t,
        block_lo=np.asarray(lo, dtype=float),
        block_hi=np.asarray(hi, dtype=float),
        block_ratio=ratio,
    )


def served_with_fovea(cfg: Config, negative_findings: bool) -> tuple[ProprioCore, tuple]:
    """A fovea-evidence core one state into a rally (the ball just served) and the 10 cm
    box around where it believes the ball."""
    core = ProprioCore(with_proprio(cfg, evidence="fovea", negative_findings=negative_findings))
    outputs_of(core, make_state(0.01))  # served: the ball leaves the centre
    believed = core.ball.m[:2].copy()
    return core, (believed - 0.05, believed + 0.05)


def test_level_two_findings_reach_the_embedding_once_each(cfg: Config) -> None:
    """fovea evidence: a belief that saw the ball is a sighting; one that looked at the
    ball's believed block and saw nothing is a negative finding, which moves the belief
    out of the block; one without a sample (ratio 1) is nothing; each is used once
    (proprio.negative_findings on)."""
    core, box = served_with_fovea(cfg, negative_findings=True)
    core.handle("sensory/belief", level_two_finding(0.01, [1, 0, 0, 0], *box, 0.01))
    outputs_of(core, make_state(0.02))
    assert core.ball.misses == 1 and core.ball.sightings == 0
    outputs_of(core, make_state(0.03))  # the same belief again: not fused twice
    assert core.ball.misses == 1
    core.handle("sensory/belief", level_two_finding(0.03, [1, 0, 0, 0], *box, 1.0))
    outputs_of(core, make_state(0.04))
    assert core.ball.misses == 1
    seen = core.ball.m[:2] + 0.001
    core.handle("sensory/belief", level_two_finding(0.04, [0, 1, 0, 0], *box, 50.0, seen))
    outputs_of(core, make_state(0.05))
    assert core.ball.sightings == 1 and core.ball.misses == 1


def test_the_published_layout_is_the_model_s() -> None:
    """The paddles' indices other levels read off proprio/belief are the model's own."""
    assert (ProprioBelief.PADDLE_Y, ProprioBelief.OPPONENT_Y) == (PY, OY)


def test_level_two_sightings_of_the_opponent_set_its_published_place(cfg: Config) -> None:
    """Before any sighting the opponent's y is published as loosely as its travel (sd over
    0.1 m); a level-2 belief that saw its paddle at y -0.4 (sd 5 mm) is fused once, and the
    published oy is there within 1 cm, its sd under 2 cm; a belief without a sighting
    changes nothing."""
    core, box = served_with_fovea(cfg, negative_findings=True)
    belief = outputs_of(core, make_state(0.02))[BELIEF_TOPIC]
    assert math.sqrt(belief.cov[OY, OY]) > 0.1
    sighting = dataclasses.replace(
        level_two_finding(0.02, [1, 0, 0, 0], *box, 1.0),
        opponent_seen=True,
        opponent_y=-0.4,
        opponent_var=0.005**2,
    )
    core.handle("sensory/belief", sighting)
    belief = outputs_of(core, make_state(0.03))[BELIEF_TOPIC]
    assert core.opponent.sightings == 1
    assert belief.mean[OY] == pytest.approx(-0.4, abs=0.01) and belief.cov[OY, OY] < 0.02**2
    outputs_of(core, make_state(0.04))  # the same belief again: not fused twice
    core.handle("sensory/belief", level_two_finding(0.04, [1, 0, 0, 0], *box, 1.0))
    outputs_of(core, make_state(0.05))
    assert core.opponent.sightings == 1


def test_negative_findings_off_leaves_only_sightings(cfg: Config) -> None:
    """proprio.negative_findings = false (sightings only, as DESIGN.md first planned): a
    look that saw nothing is not fused; a sighting still is."""
    core, box = served_with_fovea(cfg, negative_findings=False)
    core.handle("sensory/belief", level_two_finding(0.01, [1, 0, 0, 0], *box, 0.01))
    outputs_of(core, make_state(0.02))
    assert core.ball.misses == 0
    seen = core.ball.m[:2] + 0.001
    core.handle("sensory/belief", level_two_finding(0.02, [0, 1, 0, 0], *box, 50.0, seen))
    outputs_of(core, make_state(0.03))
    assert core.ball.sightings == 1


# --- the closed loop with the real world ---------------------------------------------------------


def play(cfg: Config, seconds: float, evidence=None) -> tuple[list, list]:
    """Physics + proprio in lockstep; (states, beliefs) as published."""
    cfg = dataclasses.replace(cfg, physics=dataclasses.replace(cfg.physics, seed=3))
    physics, proprio = PhysicsCore(cfg), ProprioCore(cfg)
    if evidence is not None:
        proprio.oracle = evidence
    states, beliefs = [], []

    def tap(topic: str, msg: Message) -> None:
        if isinstance(msg, PhysicsState):
            states.append(msg)
        elif isinstance(msg, ProprioBelief):
            beliefs.append(msg)

    sched = Lockstep([physics, proprio], taps=[tap])
    sched.run(lambda: False, seconds)
    return states, beliefs


class GapOracle:
    """The oracle, silent between t0 and t1: evidence absent for seconds."""

    def __init__(self, t0: float, t1: float) -> None:
        self.t0, self.t1 = t0, t1
        self.precision = 1.0 / 0.002**2
        self.samples = self.dropped = 0

    def __call__(self, t: float, ball_xy):
        if self.t0 <= t < self.t1:
            self.dropped += 1
            return None
        self.samples += 1
        return np.asarray(ball_xy, dtype=float)


def test_absent_evidence_for_seconds_widens_the_belief_and_never_drives_the_paddle_wild(
    cfg: Config,
) -> None:
    """Blind from 2 s to 5 s of play: the ball's believed variance grows all through the gap
    (by over 1e3 times in 3 s), the command stays within the speed limit, the paddle stays
    within its travel and goes where the belief predicts (after 0.3 s, within the lag of a
    proportional follower of y*); 0.3 s after the evidence returns the belief is back
    within 1 cm of the ball."""
    states, beliefs = play(cfg, 6.0, GapOracle(2.0, 5.0))
    by_t = {round(s.t, 6): s for s in states}
    blind = [b for b in beliefs if 2.0 <= b.t < 5.0]
    var = np.array([b.cov[1, 1] for b in blind])
    assert not any(b.ball_seen for b in blind)
    # It grows but for the instants a rule resets it (a point: the ball put at the centre).
    assert np.mean(np.diff(var) >= 0) > 0.95 and var.max() > 1e3 * var[0]
    assert max(abs(b.action) for b in beliefs) <= cfg.physics.paddle_speed
    paddle = np.array([by_t[round(b.t, 6)].player[1] for b in blind])
    assert np.abs(paddle).max() <= world.PADDLE_HALF_Y + 1e-3
    steady = [b for b in blind if b.t >= 2.3]
    lag = [abs(by_t[round(b.t, 6)].player[1] - b.y_star) for b in steady]
    # A proportional follower lags a target moving at speed u by u / kappa.
    speed = np.abs(np.diff([b.y_star for b in steady])).max() * cfg.proprio.rate_hz
    assert max(lag) < speed / cfg.proprio.target_gain + 0.01
    after = [b for b in beliefs if b.t >= 5.3]
    err = [np.hypot(*(b.mean[:2] - by_t[round(b.t, 6)].ball[:2])) for b in after]
    assert max(err) < 0.01


def test_emulated_vision_never_diverges_and_the_belief_stays_near_the_ball(cfg: Config) -> None:
    """Evidence at 25 Hz with 4.7 cm noise (half a level-3 cell) and 20 % dropout, 30 s of
    play: every belief finite and inside a few metres of the table, the ball RMSE in play
    under 6 cm (the evidence's own is 6.6 cm; the embedding's flight and rules smooth it:
    about 4 cm on 20 serves)."""
    emulated = with_proprio(cfg, oracle_rate_hz=25.0, oracle_noise_m=0.047, oracle_dropout=0.2)
    states, beliefs = play(emulated, 30.0)
    by_t = {round(s.t, 6): s for s in states}
    assert all(np.isfinite(b.mean).all() and np.abs(b.mean[:2]).max() < 5.0 for b in beliefs)
    err = [
        np.sum((b.mean[:2] - by_t[round(b.t, 6)].ball[:2]) ** 2)
        for b in beliefs
        if by_t[round(b.t, 6)].in_play
    ]
    rmse = float(np.sqrt(np.mean(err)))
    print(f"\nemulated vision: ball RMSE in play {rmse * 100:.1f} cm")
    assert len(err) > 1000 and rmse < 0.06


class RunawayOracle:
    """The oracle until t0, then evidence kilometres off the table (a broken sense)."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.precision = 1.0 / 0.002**2
        self.samples = self.dropped = 0

    def __call__(self, t: float, ball_xy):
        self.samples += 1
        return np.asarray(ball_xy, dtype=float) + (1e3 if t >= self.t0 else 0.0)


def test_a_diverging_belief_is_reset_and_never_reaches_the_wire(cfg: Config) -> None:
    """Evidence 1 km off the table from 2 s on: the belief would follow it (two surprises
    in a row are a change point). Nothing insane is published: every belief within the
    sanity bounds, every command within the speed limit; the resets are counted."""
    physics, proprio = PhysicsCore(cfg), ProprioCore(cfg)
    proprio.oracle = RunawayOracle(2.0)
    said: list = []
    sched = Lockstep([physics, proprio], taps=[lambda topic, msg: said.append(msg)])
    sched.run(lambda: False, 4.0)
    beliefs = [m for m in said if isinstance(m, ProprioBelief)]
    commands = [m for m in said if isinstance(m, PaddleCmd)]
    assert proprio.resets > 0 and beliefs
    assert max(np.abs(b.mean[:2]).max() for b in beliefs) < SANE_RANGE_M
    assert max(abs(c.vy) for c in commands) <= cfg.physics.paddle_speed


def test_aif_agent_plays_reproducibly_in_the_lockstep_runner(cfg: Config) -> None:
    """10 serves: most balls returned (over 60 %, the tracker's regime), level 3's ball
    belief within 5 mm in play, every contact felt as a touch (a return is one), and the
    same seed giving the same game."""
    a = simulate(cfg, "aif", serves=10, seed=5, levels=("proprio",))
    b = simulate(cfg, "aif", serves=10, seed=5, levels=("proprio",))
    assert a["hit_rate"] > 0.6
    assert a["ball_rmse_in_play_m"] < 0.005
    assert a["agent_stats"]["proprio"]["resets"] == 0
    assert a["agent_stats"]["proprio"]["touches"] == a["touches"] >= a["hits"]
    for key in ("hits", "misses", "score", "steps", "ball_rmse_m"):
        assert a[key] == b[key], key


# --- active inference control of the real paddle, shipped precisions ----------------------------


class TargetPlayer:
    """A core that moves the real paddle to y*(t) by level 3's action alone (nothing else
    commands it): the shipped filter of cfg.proprio, fed the sensed paddle y."""

    name = "target_player"

    def __init__(self, cfg: Config, y_star) -> None:
        from services.proprio.core import belief_from_config

        self.rate_hz = cfg.proprio.rate_hz
        self.subscriptions = ProprioCore(cfg).subscriptions
        self.belief, self.y_star = belief_from_config(cfg), y_star
        self.sense: PlayerSense | None = None
        self.trace: list[tuple[float, float, float]] = []  # t, y*, paddle y

    def handle(self, topic: str, msg: Message) -> None:
        if isinstance(msg, PlayerSense):
            self.sense = msg

    def tick(self, t: float) -> list:
        if self.sense is None or (self.trace and self.sense.t <= self.trace[-1][0]):
            return []
        target, y = float(self.y_star(self.sense.t)), float(self.sense.paddle[1])
        a = self.belief.step(y, np.zeros(4), np.eye(4), target, t=self.sense.t).action
        self.trace.append((self.sense.t, target, y))
        return [(CMD_TOPIC, PaddleCmd(t=self.sense.t, vy=a))]

    def extra_stats(self) -> dict:
        return {}


def drive_real_paddle(cfg: Config, y_star, seconds: float) -> np.ndarray:
    player = TargetPlayer(cfg, y_star)
    Lockstep([PhysicsCore(cfg), player]).run(lambda: False, seconds)
    return np.array(player.trace)


def test_action_alone_brings_the_real_paddle_to_a_fixed_target_and_holds_it(cfg: Config) -> None:
    """y* = 0.3 from rest at 0 (0.375 s at the 0.8 m/s limit): within 5 mm by 0.7 s, and
    every sample after that within 5 mm for the remaining 2.3 s."""
    trace = drive_real_paddle(cfg, lambda t: 0.3, 3.0)
    t, y = trace[:, 0], trace[:, 2]
    off = np.abs(y - 0.3)
    assert off[t > 0.7].max() < 0.005


def test_action_alone_follows_a_moving_target_with_bounded_lag(cfg: Config) -> None:
    """y* = 0.3 sin(2 pi 0.25 t) (peak 0.47 m/s): after 1 s the best-aligning delay is
    within 1.5 / kappa (a proportional follower of gain kappa lags by 1 / kappa: 0.1 s) and
    the error within 1.2 times the follower's peak v / kappa."""
    trace = drive_real_paddle(cfg, lambda t: 0.3 * np.sin(2 * np.pi * 0.25 * t), 6.0)
    t, target, y = trace.T
    steady = t > 1.0
    lags = np.arange(0, 30)
    mismatch = [np.mean((y[steady][k:] - target[steady][: steady.sum() - k]) ** 2) for k in lags]
    dt = 1.0 / cfg.proprio.rate_hz
    kappa, peak_speed = cfg.proprio.target_gain, 0.3 * 2 * np.pi * 0.25
    assert lags[int(np.argmin(mismatch))] * dt <= 1.5 / kappa
    assert np.abs(y - target)[steady].max() < 1.2 * peak_speed / kappa


def test_level_three_s_cached_exponentials_drive_the_paddle_as_the_recomputed_ones(
    cfg: Config,
) -> None:
    """The shipped level-3 filter moving the real paddle by action (a closed loop through
    MuJoCo): the paddle path with the cached linearisation equals the one recomputed every
    step to 1e-9 m, from one phi-matrix for the whole run (the model is linear, its
    precisions fixed; the 1-action reflex has a closed form)."""

    def run(cache: bool) -> tuple[np.ndarray, TargetPlayer]:
        player = TargetPlayer(cfg, lambda t: 0.3 * np.sin(2 * np.pi * 0.5 * t))
        player.belief.gf.cache = cache
        Lockstep([PhysicsCore(cfg), player]).run(lambda: False, 1.5)
        return np.array(player.trace), player

    cached, player = run(True)
    plain, _ = run(False)
    phi = player.belief.gf.phi_cache
    assert phi.computed == 1 and phi.misses == 2 and phi.hits == len(cached) - 2 > 100
    assert np.ptp(cached[:, 2]) > 0.3  # the paddle did move
    np.testing.assert_allclose(cached, plain, rtol=0, atol=1e-9)
