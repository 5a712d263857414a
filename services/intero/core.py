"""Level 4 as a core: the game as a discrete decision, the paddle target sent down.

Every 1 / rate_hz of sim time (one step of the model in :mod:`.model`):

1. the step's outcomes: level 3's newest belief as soft outcomes over the coarse ball
   states, the crossing bins (its predicted crossing of the paddle line) and the paddle
   bins (Bayesian model reduction), and the interoceptive outcome from the scoreboard's
   events since the last step (``physics/score``: a player's hit: hit; a point to the
   opponent: miss; else nothing);
2. state inference (exact: A = I for each), the prior being last step's posterior
   carried by B (flat for the ball and its crossing at a new rally: the serve puts it back
   at the centre, which no transition foresees);
3. learning: the Dirichlet counts take the step just past (the hit mapping always: its
   outcome is what happened during the step, learned against the ball and crossing at
   the step's start and the paddle at its end, where the step's action took it; the
   ball's transition when the step continued a rally);
4. planning: G of each hold-target policy over the horizon (risk + ambiguity of the
   interoceptive outcome, minus the hit mapping's novelty when on), q(pi) = softmax(ln E -
   gamma G) with the habit E leaning to the last step's q(pi) (uniform by default), and
   y* = sum_u q(u) y_u + sum_c q(c) r_c, the Bayesian model average of the target bins
   refined by where within its bin level 3 predicts the crossing, with its variance;
5. publishes ``intero/belief``: level 3 fuses y* with its own prediction of the crossing
   by precision while it is fresh (the empirical prior of a continuous cause set by a
   discrete decision), so a level 4 sure of its bin steers and an undecided one leaves it
   to level 3's prediction.

The counts start from intero.load_counts when set and are written to intero.save_counts
when the run ends (:meth:`InteroCore.close`). The node also checkpoints them every
intero.checkpoint_s of play (:meth:`InteroCore.checkpoint_due`, the core's pure decision;
the writing is the node's) and resumes from the newest checkpoint.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from shared.aif import discrete as dm
from shared.config import Config, repo_path
from shared.messages import InteroBelief, Message, ProprioBelief, ScoreEvent
from shared.service import Output, Subscription

from . import model as m

PROPRIO_TOPIC = "proprio/belief"
SCORE_TOPIC = "physics/score"
BELIEF_TOPIC = "intero/belief"

Array = np.ndarray


def outcome_of(events: list[ScoreEvent]) -> tuple[int, bool]:
    """(o_intero, whether a rally ended or began) from the events of one step: a hit by
    the player is a hit, a point to the opponent a miss (a miss outranks a hit in the
    same step: the rally ended)."""
    o = m.NOTHING
    boundary = False
    for e in events:
        if e.kind == "hit" and e.side == "player" and o == m.NOTHING:
            o = m.HIT
        elif e.kind == "point":
            boundary = True
            if e.side == "opponent":
                o = m.MISS
        elif e.kind in ("serve", "timeout"):
            boundary = True
    return o, boundary


class InteroCore:
    """Level 4 (see the module docstring)."""

    name = "intero"

    def __init__(self, cfg: Config, counts: m.Counts | None = None) -> None:
        i = cfg.intero
        self.cfg = i
        self.rate_hz = i.rate_hz
        self.bins = m.Bins.of(cfg.physics, i)
        self.subscriptions = {
            PROPRIO_TOPIC: Subscription(ProprioBelief, latest=True),
            SCORE_TOPIC: Subscription(ScoreEvent, latest=False),
        }
        self.counts = counts if counts is not None else initial_counts(cfg, self.bins)
        self.B_paddle = m.paddle_transitions(self.bins, cfg.physics.paddle_speed)
        self.B_crossing = m.crossing_transitions(self.bins)
        self.C = m.preferences(i.hit_nats, i.miss_nats)
        self.policies = dm.Policies(m.hold_policies(self.bins.n_paddle, i.horizon))
        npad = self.bins.n_paddle
        self.q_ball: Array | None = None  # last step's posterior (None: no step yet)
        self.q_paddle = np.full(npad, 1.0 / npad)
        self.q_crossing = np.full(self.bins.n_crossing, 1.0 / self.bins.n_crossing)
        self.q_target = np.full(npad, 1.0 / npad)
        self.proprio: ProprioBelief | None = None
        self.belief_t = -math.inf  # sim time of the level 3 belief the last step used
        self.events: list[ScoreEvent] = []
        self.steps = self.hits = self.misses = 0
        self.checkpoint_t = -math.inf  # sim time of the last checkpoint taken
        self.resumed: dict[str, Any] = {}  # where the counts came from, when resumed

    def handle(self, topic: str, msg: Message) -> None:
        if topic == PROPRIO_TOPIC and isinstance(msg, ProprioBelief):
            self.proprio = msg
        elif topic == SCORE_TOPIC and isinstance(msg, ScoreEvent):
            self.events.append(msg)

    def tick(self, t: float) -> list[Output]:
        p = self.proprio
        if p is None or p.t <= self.belief_t:
            # Nothing new from level 3 (not yet, or it stopped): no step, nothing learned
            # from a stale belief (it would teach that the ball stands still).
            return []
        self.belief_t = p.t
        o, boundary = outcome_of(self.events)
        self.events = []
        self.hits += o == m.HIT
        self.misses += o == m.MISS
        B_ball = self.counts.transitions()
        q_ball, q_crossing, q_paddle, F = self._infer(p, boundary, B_ball)
        if self.cfg.learn and self.q_ball is not None:
            self.counts.learn(
                np.eye(3)[o],
                self.q_ball,
                self.q_crossing,
                q_paddle,  # the paddle where the step's action took it
                q_ball_after=None if boundary else q_ball,
                lr=self.cfg.learning_rate,
            )
            B_ball = self.counts.transitions()
        G, q_pi = self._plan(q_ball, q_crossing, q_paddle, B_ball)
        self.q_ball, self.q_crossing, self.q_paddle = q_ball, q_crossing, q_paddle
        self.q_target = q_pi
        self.steps += 1
        y_star, y_star_var = self._target(q_pi, q_crossing, p)
        belief = InteroBelief(
            t=p.t,
            grid=np.array([self.bins.nx, self.bins.ny, self.bins.headings], dtype="<i4"),
            q_ball=q_ball.astype(np.float32),
            q_crossing=q_crossing,
            q_paddle=q_paddle,
            q_target=q_pi,
            y_star=y_star,
            y_star_var=y_star_var,
            G=G,
            q_pi=q_pi,
            outcome=m.OUTCOMES[o],
            free_energy=F if math.isfinite(F) else 0.0,
        )
        return [(BELIEF_TOPIC, belief)]

    def _target(self, q_pi: Array, q_crossing: Array, p: ProprioBelief) -> tuple[float, float]:
        """(y*, var*): the Bayesian model average of the target bins refined within the
        crossing's bin,

            y* = sum_u q(u) y_u + sum_c q(c) r_c,

        r_c where within bin c level 3 predicts the crossing (:func:`.model.
        crossing_within_bins`): the hit mapping depends on the crossing's offset from the
        paddle alone, so the target that realises a chosen offset exactly is the bin's centre
        moved by the crossing's place in its own bin (zero without a prediction). var* =
        sum_u q(u) (y_u - ybar)^2 + w^2 / 12: the spread of the choice plus a bin's width,
        the precision of a choice of bin (the refinement moves the mean, not the choice)."""
        y = self.bins.paddle_y
        y_bins = float(q_pi @ y)
        residual = m.crossing_within_bins(self.bins, p.crossing_known, p.crossing_y, p.crossing_var)
        y_star = y_bins + float(q_crossing @ residual)
        return y_star, float(q_pi @ (y - y_bins) ** 2) + self.bins.paddle_width**2 / 12

    def _infer(
        self, p: ProprioBelief, boundary: bool, B_ball: m.Transitions
    ) -> tuple[Array, Array, Array, float]:
        """(q(s), q(c), q(p), F) from the step's exact outcomes under the prior B
        q(previous).

        q(f) ∝ D_f O_f per factor f (a soft outcome O under A = I is its own likelihood,
        SPM's ln(O . A)); F = -ln of the normalisers (the evidence). The interoceptive
        outcome of this tick is not among them: it tells of the step just past (the ball met
        the paddle line during it), so it is learned against the previous step's ball and
        crossing and this step's paddle (:meth:`.model.Counts.learn`), as the hit mapping
        predicts it in planning (:func:`.model.arrival_clock`).
        """
        bins = self.bins
        o_ball = m.discretise(bins, p.mean[:4], p.cov[:4, :4])
        o_crossing = m.discretise_crossing(bins, p.crossing_known, p.crossing_y, p.crossing_var)
        py = ProprioBelief.PADDLE_Y
        o_paddle = m.discretise_paddle(bins, float(p.mean[py]), float(p.cov[py, py]))
        n, nc = bins.n_states, bins.n_crossing
        if self.q_ball is None or boundary:
            prior_ball, prior_crossing = np.full(n, 1.0 / n), np.full(nc, 1.0 / nc)
        else:
            prior_ball = B_ball @ self.q_ball
            prior_crossing = self.B_crossing[:, :, 0] @ self.q_crossing
        # The paddle went toward the targets as weighted last step.
        prior_paddle = np.einsum("ijk,j,k->i", self.B_paddle, self.q_paddle, self.q_target)
        F = 0.0
        posteriors = []
        for prior, outcome in (
            (prior_ball, o_ball),
            (prior_crossing, o_crossing),
            (prior_paddle, o_paddle),
        ):
            joint = prior * outcome
            total = float(joint.sum())
            if not total > 0 or not math.isfinite(total):
                # An outcome the model calls impossible: keep the prior.
                posteriors.append(prior / prior.sum())
                F = math.inf
                continue
            posteriors.append(joint / total)
            F -= math.log(total)
        return posteriors[0], posteriors[1], posteriors[2], F

    def _plan(
        self, q_ball: Array, q_crossing: Array, q_paddle: Array, B_ball: m.Transitions
    ) -> tuple[Array, Array]:
        """G per hold-target policy and q(pi) = softmax(ln E - gamma G), over the ball's
        arrival clock (:func:`.model.arrival_clock`: the same G as over its coarse states),
        the crossing bin and the paddle bin."""
        H = self.cfg.horizon
        B = [m.arrival_clock(self.bins, q_ball, B_ball, H), self.B_crossing, self.B_paddle]
        G = dm.expected_free_energy(
            [self.counts.hit_mapping(H)],
            B,
            [self.C],
            [m.arrival_start(self.bins, q_ball, H), q_crossing, q_paddle],
            self.policies,
            A_factor_list=[[0, 1, 2]],
            a=[self.counts.state_counts(H)] if self.cfg.novelty else None,
        )
        return G, dm.policy_posterior(G, self.cfg.gamma, self._habit())

    def _habit(self) -> Array:
        """E, the prior over policies: the last step's q(pi) kept with weight persistence,
        the rest uniform. Where G does not tell policies apart (the ball meeting the paddle
        within this step: every policy's future holds the same return) the paddle keeps
        its target instead of falling back to the travel's centre."""
        k = self.cfg.persistence
        return k * self.q_target + (1.0 - k) / len(self.q_target)

    def checkpoint_due(self) -> bool:
        """Whether intero.checkpoint_s of play (sim time of the beliefs stepped on) has
        passed since the last checkpoint taken (the first is due after one interval of
        play; 0: never, only at a stop)."""
        every = self.cfg.checkpoint_s
        if every <= 0 or not math.isfinite(self.belief_t):
            return False
        if not math.isfinite(self.checkpoint_t):
            self.checkpoint_t = self.belief_t  # play starts here
            return False
        return self.belief_t - self.checkpoint_t >= every

    def checkpointed(self) -> None:
        """A checkpoint of the counts as they stand was written."""
        self.checkpoint_t = self.belief_t

    def extra_stats(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "hits": self.hits,
            "misses": self.misses,
            "counts_digest": self.counts.digest(),
            "checkpoint_t": self.checkpoint_t if math.isfinite(self.checkpoint_t) else None,
            **self.resumed,
        }

    def close(self) -> Path | None:
        """The run is over: write the counts to intero.save_counts (if set); its path."""
        if not self.cfg.save_counts:
            return None
        path = repo_path(self.cfg.save_counts)
        self.counts.save(path)
        return path


def initial_counts(cfg: Config, bins: m.Bins) -> m.Counts:
    """The counts to start from: intero.load_counts when set (ValueError naming the file
    when it is missing, unreadable or from another grid), else the rules' prior (flat when
    naive)."""
    if cfg.intero.load_counts:
        return m.Counts.load(repo_path(cfg.intero.load_counts), bins)
    return m.Counts.initial(bins, cfg.physics, cfg.intero)
