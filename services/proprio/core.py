"""Level 3 as a core: believe the game from its senses, move the paddle, predict the ball.

Each tick that finds a new ``physics/sense`` (the paddle felt, its touches, the scoreboard):

1. the scoreboard's rules first: a new rally puts the ball at rest at the centre, the serve
   launches it, and a hit of the player's is a touch the paddle felt, the ball at its face
   and leaving (:class:`.ball.BallEmbedding`, the ball's evidence embedding);
2. the embedding and the filter (:class:`GameBelief`) advance by whole steps of dt =
   1 / rate_hz of sim time up to the sense's t (a sample lost on the bus becomes a step
   without evidence, so the belief's clock never drifts from the world's);
3. the ball evidence, the oracle (:class:`OracleEvidence`: the true position of
   ``physics/state``, degraded by rate, noise and dropout to emulate vision; the one
   evidence that reads the world's true state) or level 2's finding (a sighting, or a
   negative finding: :class:`Miss`), updates the embedding, which the filter takes as the
   ball's generalised data, beside the paddle's y (proprioception);
4. the target y*: level 3's own prediction of where the ball will cross the paddle line,
   fused by precision with level 4's target (``intero/belief``: the Bayesian model average
   of its target bins and its variance, the cause's empirical prior) while that is fresh
   (``intero_timeout_s``), clipped to the paddle's travel (:meth:`ProprioCore.target`);
5. it publishes the action a = -dF/da as ``physics/cmd/paddle`` and the belief with ball
   predictions for level 2 (the embedding's, :meth:`BallEmbedding.ahead`) as
   ``proprio/belief`` (with the predicted crossing, level 4's evidence of where the ball
   will arrive), both stamped with the t of the sense used.

The opponent's paddle, which no level feels, is believed from level 2's sightings of it
(:class:`.opponent.OpponentTrack`); its published moments are the track's, as the ball's
are the embedding's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared import world
from shared.config import Config
from shared.messages import (
    InteroBelief,
    Message,
    PaddleCmd,
    PhysicsState,
    PlayerSense,
    ProprioBelief,
    SensoryBelief,
)
from shared.service import Output, Subscription

from .ball import BallEmbedding, Crossing
from .filter import BeliefState, GameBelief
from .model import BVX, BVY, BX, BY, OVY, OY, PVY, PY, GameModel
from .opponent import OpponentTrack

POSITIONS = (BX, BY, PY, OY)
VELOCITIES = (BVX, BVY, PVY, OVY)

SENSE_TOPIC = "physics/sense"
STATE_TOPIC = "physics/state"  # the true state: read by the oracle evidence only
CMD_TOPIC = "physics/cmd/paddle"
BELIEF_TOPIC = "proprio/belief"
SENSORY_TOPIC = "sensory/belief"
INTERO_TOPIC = "intero/belief"
# Level 2's what posterior must give the ball at least this to count as having seen it.
SEEN_BALL_P = 0.5
# A gap of more steps than this (a restart, a paused world) is not replayed step by step:
# the belief jumps its clock to the sense and takes it as one step.
MAX_CATCHUP_STEPS = 10
# Beyond these the belief has diverged (the table is 3 m long; serves are 2 m/s at most).
SANE_RANGE_M = 20.0
SANE_SPEED_M_S = 50.0
# The paddle counts as against its stop this close to the end of its travel (MuJoCo's joint
# limit is soft: the paddle presses a few mm past it).
STOP_MARGIN_M = 0.002
# A sense this fraction of a filter step early still gets its step (see _steps_to).
EARLY_FRACTION = 0.25
# Due times are k / rate; a sense stamped a hair before one still counts as on time.
TIME_EPS = 1e-9
# Floor of a target source's variance (m^2; 1 mm sd): a source known exactly would silence
# the other, and below a millimetre the paddle's servo cannot tell the difference.
MIN_TARGET_VAR = 1e-6
# The largest crossing variance published (m^2): beyond, a crossing says nothing.
MAX_CROSSING_VAR = 1e4

Array = np.ndarray


@dataclass(frozen=True)
class Miss:
    """A negative finding: level 2 looked at the box lo <= (bx, by) <= hi at sim time t and
    did not see the ball; ratio = p(finding | ball in box) / p(finding | elsewhere)."""

    lo: Array
    hi: Array
    ratio: float
    t: float


class OracleEvidence:
    """The true ball position as evidence, degraded to emulate vision (seeded, pure).

    A sample is due every 1 / rate_hz of sim time (rate 0: at every call); a due sample is
    lost with probability ``dropout``, else returned with N(0, noise^2) added per axis. Its
    precision is 1 / (noise^2 + floor^2): the noise the oracle adds plus the sensing floor
    the model always assumes.
    """

    def __init__(self, rate_hz: float, noise_m: float, dropout: float, floor_m: float, seed: int):
        self.rate_hz, self.noise_m, self.dropout = rate_hz, noise_m, dropout
        self.precision = 1.0 / (noise_m**2 + floor_m**2)
        self.rng = np.random.default_rng(seed)
        self.next_due = -math.inf
        self.samples = self.dropped = 0

    def __call__(self, t: float, ball_xy: Array) -> Array | None:
        """Evidence of the ball position at sim time t, or None (not due, or lost)."""
        if t + TIME_EPS < self.next_due:
            return None
        if self.rate_hz > 0:
            self.next_due = (math.floor(t * self.rate_hz + TIME_EPS) + 1) / self.rate_hz
        # Both draws every time, so the noise sequence does not depend on the dropout.
        lost = self.rng.random() < self.dropout
        noise = self.rng.normal(0.0, self.noise_m, 2) if self.noise_m > 0 else np.zeros(2)
        if lost:
            self.dropped += 1
            return None
        self.samples += 1
        return np.asarray(ball_xy, dtype=float) + noise


def stop_bounds(paddle_y: float) -> tuple[float, float]:
    """Where a paddle velocity can act: not outward against a stop (|y| at the travel's
    end, within STOP_MARGIN_M); everywhere otherwise (also when the paddle is not sensed)."""
    lo, hi = -math.inf, math.inf
    if paddle_y >= world.PADDLE_HALF_Y - STOP_MARGIN_M:
        hi = 0.0
    elif paddle_y <= -world.PADDLE_HALF_Y + STOP_MARGIN_M:
        lo = 0.0
    return lo, hi


def _within_travel(y: float) -> float:
    """y clipped to the paddle centre's travel, |y| <= PADDLE_HALF_Y."""
    return min(max(y, -world.PADDLE_HALF_Y), world.PADDLE_HALF_Y)


def _sane(result: BeliefState) -> bool:
    """A belief worth acting on: finite, positions within SANE_RANGE_M of the centre and
    speeds under SANE_SPEED_M_S (a diverging filter passes through huge finite values
    before it overflows)."""
    mean = result.mean
    return bool(
        np.isfinite(mean).all()
        and np.isfinite(result.cov).all()
        and math.isfinite(result.free_energy)
        and np.abs(mean[list(POSITIONS)]).max() < SANE_RANGE_M
        and np.abs(mean[list(VELOCITIES)]).max() < SANE_SPEED_M_S
    )


def embedding_from_config(cfg: Config) -> BallEmbedding:
    """The ball's evidence embedding with ``cfg.proprio``'s noise and surprise settings; the
    opponent's aim spread is the world's (opponent.noise_m: it aims at the ball with that
    error), the looks' rate level 2's (sensory.mdp_rate_hz)."""
    p = cfg.proprio
    return BallEmbedding(
        cfg.physics,
        q=p.ball_q,
        gate=p.surprise_gate,
        change_sd=p.surprise_speed_sd,
        hit_sd=p.hit_speed_sd,
        corner_sd=p.corner_speed_sd,
        opponent_aim_sd=cfg.opponent.noise_m,
        look_rate_hz=cfg.sensory.mdp_rate_hz,
    )


def opponent_from_config(cfg: Config) -> OpponentTrack:
    """The opponent's track: its travel (the world's), its policy (the rules': speed limit,
    gain, reaction time, aim noise) and the model's noise (``cfg.proprio``)."""
    o, p = cfg.opponent, cfg.proprio
    return OpponentTrack(
        world.PADDLE_HALF_Y, o.speed, o.gain, o.reaction_s, o.noise_m, p.opponent_q
    )


def belief_from_config(cfg: Config) -> GameBelief:
    """Level 3's filter with the precisions, orders and gains of ``cfg.proprio``."""
    p = cfg.proprio
    return GameBelief(
        speed_limit=cfg.physics.paddle_speed,
        dt=1.0 / p.rate_hz,
        model=GameModel(lam=p.paddle_relaxation, kappa=p.target_gain),
        n=p.embedding_order,
        d=p.cause_order,
        s=p.smoothness_s,
        p_paddle=1.0 / p.paddle_sd_m**2,
        p_ball=1.0 / p.ball_sd_m**2,
        pw=np.asarray(p.state_precision, dtype=float),
        pv=p.target_precision,
        pa=p.action_precision,
        action_dt=p.action_time_s,
    )


class ProprioCore:
    """Level 3: the game believed in continuous time, the paddle moved by active inference."""

    name = "proprio"

    def __init__(self, cfg: Config) -> None:
        p = cfg.proprio
        self.cfg, self._full_cfg = p, cfg
        self.rate_hz = p.rate_hz
        self.dt = 1.0 / p.rate_hz
        self.evidence = p.evidence  # "oracle": the one level that may read the true state
        # wake: answer each sense as it arrives (as the lockstep run does), not up to a
        # period later.
        self.subscriptions = {
            SENSE_TOPIC: Subscription(PlayerSense, latest=True, wake=True),
            INTERO_TOPIC: Subscription(InteroBelief, latest=True),
        }
        if p.evidence == "fovea":
            self.subscriptions[SENSORY_TOPIC] = Subscription(SensoryBelief, latest=True)
        else:
            self.subscriptions[STATE_TOPIC] = Subscription(PhysicsState, latest=True)
        self.sensory: SensoryBelief | None = None
        self.intero: InteroBelief | None = None
        self.target_source = "tracking"  # where the newest y* came from
        self.crossing: Crossing | None = None  # the newest predicted crossing (target's)
        self.sensory_used_t = -math.inf
        self.belief = belief_from_config(cfg)
        self.ball = embedding_from_config(cfg)
        self.opponent = opponent_from_config(cfg)
        self.opponent_used_t = -math.inf  # the newest level-2 belief whose sighting was used
        self.rally: tuple[int, bool, int] | None = None  # (serve, in play, rally_touches) last seen
        self.oracle = OracleEvidence(
            p.oracle_rate_hz, p.oracle_noise_m, p.oracle_dropout, p.ball_sd_m, p.oracle_seed
        )
        self.horizons = np.asarray(p.prediction_horizons_s, dtype=float)
        self.sense: PlayerSense | None = None
        self.truth: PhysicsState | None = None  # the oracle's source (evidence = oracle)
        self.belief_t: float | None = None  # sim time the belief stands at
        self.last_evidence_t: float | None = None
        self.steps = self.blind_steps = self.clock_jumps = self.resets = 0

    def handle(self, topic: str, msg: Message) -> None:
        if topic == SENSE_TOPIC and isinstance(msg, PlayerSense):
            self.sense = msg
        elif topic == STATE_TOPIC and isinstance(msg, PhysicsState):
            self.truth = msg
        elif topic == SENSORY_TOPIC and isinstance(msg, SensoryBelief):
            self.sensory = msg
        elif topic == INTERO_TOPIC and isinstance(msg, InteroBelief):
            self.intero = msg

    def finding(self) -> tuple[Array, Array, float] | Miss | None:
        """This step's ball finding: a sighting (z, R, t_obs), a negative finding
        (:class:`Miss`), or None.

        oracle: the true position (the newest ``physics/state``), degraded
        (:class:`OracleEvidence`), R = I / precision, at that state's time. fovea: level
        2's newest belief, once: when its fixation saw the ball, the sighting
        (``ball_mean``, ``ball_cov``: where level 2 located the ball in its sample, the
        finding's own evidence, free of the prior level 3 gave it) at the time of the frame
        it was seen in; when it looked and did not, the block it looked at and the
        finding's likelihood ratio (a ball confidently believed there must be elsewhere),
        when ``negative_findings`` is on (the default).
        """
        if self.cfg.evidence == "oracle":
            truth = self.truth
            z = None if truth is None else self.oracle(truth.t, truth.ball[:2])
            if z is None:
                return None
            return z, np.eye(2) / self.oracle.precision, truth.t
        s = self.sensory
        if s is None or s.t <= self.sensory_used_t:
            return None
        self.sensory_used_t = s.t
        if s.what[1] >= SEEN_BALL_P:
            return s.ball_mean.copy(), s.ball_cov.copy(), float(s.sample_t)
        if self.cfg.negative_findings and s.block_ratio < 1.0:
            return Miss(s.block_lo.copy(), s.block_hi.copy(), float(s.block_ratio), s.sample_t)
        return None

    def _follow_rally(self, sense: PlayerSense) -> None:
        """The game's rules the scoreboard tells: a new rally puts the ball at rest at the
        centre; the serve (the rally coming into play) launches it. And what the paddle
        feels: a contact (rally_touches up by one: a hit, or a meeting with its end edge
        that did not turn the ball) is a touch (see :meth:`.ball.BallEmbedding.felt_touch`).
        A ball met by the paddle's end edge may leave without turning and with no hit on
        the scoreboard; only the touch tells it was met."""
        now = (sense.serve, sense.in_play, sense.rally_touches)
        before = self.rally
        if before is None or now[0] != before[0] or (not now[1] and before[1]):
            self.ball.rest_at_centre(sense.t)
        if now[1] and (before is None or not before[1]):
            self.ball.launch(sense.t, sense.serve)
        elif before is not None and now[:2] == before[:2] and now[1] and now[2] > before[2]:
            self.ball.felt_touch(sense.t, float(sense.paddle[1]))
        self.rally = now

    def tick(self, t: float) -> list[Output]:
        """Step the belief up to the newest sense; nothing new (or not yet dt on): nothing."""
        sense = self.sense
        if sense is None:
            return []
        steps = self._steps_to(sense.t)
        if steps == 0:
            return []
        paddle_y = float(sense.paddle[1])
        for _ in range(steps - 1):  # samples lost on the way: steps without any evidence
            self._step(math.nan, paddle_y, None, self.belief_t + self.dt)
        self._follow_rally(sense)
        self._sense_opponent()
        try:
            result = self._step(paddle_y, paddle_y, self.finding(), sense.t)
        except np.linalg.LinAlgError:  # a singular curvature: treated as a diverged belief
            result = None
        if result is None or not _sane(result):
            # A diverged belief must not reach the wire or the paddle: start afresh, hold still.
            self.resets += 1
            self.belief = belief_from_config(self._full_cfg)
            self.ball = embedding_from_config(self._full_cfg)
            self.rally = None
            return [(CMD_TOPIC, PaddleCmd(t=sense.t, vy=0.0))]
        return [
            (CMD_TOPIC, PaddleCmd(t=sense.t, vy=result.action)),
            (BELIEF_TOPIC, self._belief_message(sense.t, result)),
        ]

    def _steps_to(self, t: float) -> int:
        """Whole filter steps from the belief's time to t (0: not yet one dt on).

        A sense up to EARLY_FRACTION of a step early counts as on time: over the bus the
        physics publishes on its wall-clock schedule in whole 2 ms steps, so senses come
        8 or 12 ms apart now and then, and a strict floor would skip every early one.
        """
        if self.belief_t is None:
            return 1
        steps = math.floor((t - self.belief_t) / self.dt + EARLY_FRACTION)
        if steps > MAX_CATCHUP_STEPS:
            self.clock_jumps += 1
            return 1
        return max(steps, 0)

    def _step(
        self,
        paddle_y: float,
        paddle_seen_y: float,
        finding: tuple[Array, Array, float] | Miss | None,
        t: float,
    ) -> BeliefState:
        """One filter step at sim time t: the ball's embedding advanced to t (and updated
        by the finding, if any), then the filter given it and the paddle sense (NaN: not
        sensed; paddle_seen_y: the newest paddle y for the embedding's reflections)."""
        self.ball.opponent = (self.opponent.y, self.opponent.var)  # where it meets the ball
        self.ball.predict(t, paddle_seen_y)
        self.opponent.predict(t, float(self.ball.m[1]), float(self.ball.m[2]))
        seen = finding is not None and not isinstance(finding, Miss)
        if isinstance(finding, Miss):
            self.ball.miss(finding.lo, finding.hi, finding.ratio, finding.t)
        elif seen:
            self.last_evidence_t = finding[2]
            self.ball.update(*finding)
        if not seen:
            self.blind_steps += 1
        result = self.belief.step(
            paddle_y,
            self.ball.m,
            self.ball.P,
            self.target(t),
            t=t,
            action_bounds=stop_bounds(paddle_seen_y),
            ball_seen=seen,
        )
        self.belief_t = t
        self.steps += 1
        return result

    def _sense_opponent(self) -> None:
        """Fuse level 2's newest sighting of the opponent's paddle, once."""
        s = self.sensory
        if s is None or not s.opponent_seen or s.t <= self.opponent_used_t:
            return
        self.opponent_used_t = s.t
        self.opponent.update(s.opponent_y, s.opponent_var, float(s.sample_t))

    def target(self, t: float) -> float:
        """y*, within the paddle's travel: level 3's own prediction of where the ball will
        cross the paddle line, N(y_c, var_c) (:meth:`.ball.BallEmbedding.crossing`: walls
        folded, a return by the opponent on the way, its uncertainty carried), fused by
        precision with level 4's empirical prior N(y4, var4) while that is at most
        intero_timeout_s old:

            y* = (y_c / var_c + y4 / var4) / (1 / var_c + 1 / var4).

        A ball close to the line is known to centimetres and steers within level 4's bin; a
        far or returning one is known to decimetres, and level 4's choice of where to wait
        leads. Without a prediction (the ball at rest, crawling along a face, or past the
        line) level 4 steers alone; without either, the paddle tracks the believed ball
        (:meth:`tracking_target`), the last resort of a lost belief. With fuse_prediction off
        (a naive agent: no reflex built in), a fresh level 4 steers alone: y* = y4."""
        self.crossing = self.ball.crossing()
        i = self.intero
        fresh = i is not None and 0.0 <= t - i.t <= self.cfg.intero_timeout_s
        if fresh and not self.cfg.fuse_prediction:
            self.target_source = "intero"
            return _within_travel(i.y_star)
        parts = []  # (mean, variance) of each source of y*
        if self.crossing is not None:
            self.target_source = "prediction"
            parts.append((self.crossing.y, max(self.crossing.var, MIN_TARGET_VAR)))
        if fresh:
            self.target_source = "intero"
            parts.append((i.y_star, max(i.y_star_var, MIN_TARGET_VAR)))
        if not parts:
            self.target_source = "tracking"
            return self.tracking_target()
        precision = sum(1.0 / var for _, var in parts)
        return _within_travel(sum(y / var for y, var in parts) / precision)

    def tracking_target(self) -> float:
        """y_track = the ball y believed for the coming step, by + dt bvy, within the
        paddle's travel (the belief stands one step behind the sample it is about to
        take)."""
        x = self.belief.gf.x[0]
        return _within_travel(float(x[BY] + self.dt * x[BVY]))

    def _belief_message(self, t: float, result: BeliefState) -> ProprioBelief:
        pred_mean, pred_cov = self.ball.ahead(self.horizons, float(self.sense.paddle[1]))
        age = 0.0 if self.last_evidence_t is None else max(t - self.last_evidence_t, 0.0)
        mean, cov = result.mean.copy(), result.cov.copy()
        opponent = [OY, OVY]
        mean[opponent] = self.opponent.y, self.opponent.velocity()
        cov[opponent, :] = cov[:, opponent] = 0.0
        cov[OY, OY], cov[OVY, OVY] = self.opponent.var, self.opponent.velocity_var()
        return ProprioBelief(
            t=t,
            mean=mean,
            cov=cov,
            y_star=result.y_star,
            target_source=self.target_source,
            free_energy=result.free_energy,
            action=result.action,
            ball_seen=result.ball_seen,
            evidence_age_s=age,
            pred_t=t + self.horizons,
            pred_mean=pred_mean,
            pred_cov=pred_cov,
            **self._crossing_fields(),
        )

    def _crossing_fields(self) -> dict[str, Any]:
        """The newest predicted crossing as proprio/belief's crossing_* fields."""
        c = self.crossing
        if c is None:
            return {"crossing_known": False}
        return {
            "crossing_known": True,
            "crossing_y": c.y,
            "crossing_var": min(c.var, MAX_CROSSING_VAR),
            "crossing_dt": c.dt,
        }

    def extra_stats(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "blind_steps": self.blind_steps,
            "clock_jumps": self.clock_jumps,
            "resets": self.resets,
            "evidence": self.cfg.evidence,
            "oracle_samples": self.oracle.samples,
            "oracle_dropped": self.oracle.dropped,
            "believed_bounces": self.belief.bounces,
            "sightings": self.ball.sightings,
            "surprises": self.ball.surprises,
            "misses": self.ball.misses,
            "lost_looks": self.ball.lost_looks,
            "searches": self.ball.searches,
            "reflections": self.ball.reflections,
            "touches": self.ball.touches,
            "touch_placements": self.ball.touch_placements,
            "opponent_sightings": self.opponent.sightings,
        }
