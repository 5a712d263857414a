"""Level 4's core with the real world under the lockstep scheduler: outcomes from events,
the target it sends level 3, that it moves the paddle before the ball arrives, and its
learning on recorded play."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aifpong.lockstep import Lockstep
from services.baseline.core import BaselineCore, player_line_x
from services.intero import model as m
from services.intero.core import InteroCore, outcome_of
from services.physics.core import PhysicsCore
from services.proprio.core import ProprioCore
from shared import world
from shared.config import load_config
from shared.messages import InteroBelief, Message, PhysicsState, ProprioBelief, ScoreEvent


def event(kind: str, side: str) -> ScoreEvent:
    return ScoreEvent(t=0.0, kind=kind, side=side, serve=1, score_player=0, score_opponent=0)


def test_outcomes_from_the_scoreboard() -> None:
    assert outcome_of([]) == (m.NOTHING, False)
    assert outcome_of([event("hit", "player")]) == (m.HIT, False)
    assert outcome_of([event("point", "opponent")]) == (m.MISS, True)
    assert outcome_of([event("point", "player")]) == (m.NOTHING, True)
    assert outcome_of([event("hit", "player"), event("point", "opponent")]) == (m.MISS, True)
    assert outcome_of([event("serve", "player")]) == (m.NOTHING, True)


def approaches(serves: int = 12, seed: int = 3):
    """Play ``serves`` rallies with level 3 (oracle evidence) and level 4: every message,
    and for each level 4 belief while the ball heads to the player, (time to arrival,
    y*, where the ball will cross the player's line, the ball's y now)."""
    cfg = load_config(overrides=[f"physics.seed={seed}", "proprio.evidence='oracle'"])
    physics = PhysicsCore(cfg)
    said: list[Message] = []
    Lockstep([physics, ProprioCore(cfg), InteroCore(cfg)], taps=[lambda _, m: said.append(m)]).run(
        lambda: physics.rallies_done >= serves, 200.0
    )
    line = player_line_x(cfg.physics.player_x)
    state: PhysicsState | None = None
    rows = []
    for msg in said:
        if isinstance(msg, PhysicsState):
            state = msg
        elif isinstance(msg, InteroBelief) and state is not None and state.in_play:
            bx, by, vx, vy = state.ball
            if vx < -0.3:
                arrival = (line - bx) / vx
                rows.append((arrival, msg.y_star, float(world.fold(by + vy * arrival)), by))
    return np.array(rows), said


@pytest.fixture(scope="module")
def with_level_four():
    return approaches()


def test_level_four_speaks_at_its_rate_and_level_three_follows_it(with_level_four) -> None:
    _, said = with_level_four
    beliefs = [b for b in said if isinstance(b, InteroBelief)]
    level3 = [b for b in said if isinstance(b, ProprioBelief)]
    span = level3[-1].t - level3[0].t
    cfg = load_config()
    paddle_y = m.Bins.of(cfg.physics, cfg.intero).paddle_y
    bins = m.Bins.of(cfg.physics, cfg.intero)
    heard = {b.t: b for b in level3}  # what level 4 stepped on, by its time
    assert len(beliefs) == pytest.approx(span * cfg.intero.rate_hz, rel=0.05)
    refined = 0
    for b in beliefs[::20]:
        assert b.q_target.sum() == pytest.approx(1.0) and b.q_ball.sum() == pytest.approx(1, 1e-5)
        p = heard[b.t]
        r = m.crossing_within_bins(bins, p.crossing_known, p.crossing_y, p.crossing_var)
        y_bins = float(b.q_target @ paddle_y)
        assert b.y_star == pytest.approx(y_bins + float(b.q_crossing @ r))
        assert b.y_star_var >= float(b.q_target @ (paddle_y - y_bins) ** 2)
        refined += p.crossing_known and abs(b.y_star - y_bins) > 1e-3
    assert refined > 0
    followed = [b for b in level3 if b.target_source == "intero"]
    assert len(followed) > 0.95 * len(level3)


def test_with_hits_preferred_level_four_aims_where_the_ball_will_cross(with_level_four) -> None:
    """0.4-0.8 s before the ball arrives (time the paddle needs to cross half the field),
    level 4's target lies within 10 cm of where the ball will cross on average, and three
    times nearer than the ball's y (what tracking would steer by). It moves the paddle
    before the ball arrives, to where it will be."""
    rows, _ = with_level_four
    early = rows[(rows[:, 0] >= 0.4) & (rows[:, 0] <= 0.8)]
    assert len(early) >= 15
    travel = world.PADDLE_HALF_Y
    crossing = np.clip(early[:, 2], -travel, travel)
    planned = np.abs(early[:, 1] - crossing).mean()
    tracked = np.abs(np.clip(early[:, 3], -travel, travel) - crossing).mean()
    assert planned < 0.1 and planned < tracked / 3


def test_learning_from_flat_counts_converges_to_the_frequencies_of_recorded_play() -> None:
    """Play recorded at level 4's rate (the tracker baseline against the world, 40 serves)
    on a coarse grid: the true state's coarse state each step, one-hot. Flat (naive)
    counts that learn each transition end with B's columns within 0.05 (total variation)
    of the empirical frequencies wherever a state was left at least 30 times, and nearer
    with all the play than with its first half. The frequencies are tied with their
    mirrors y -> -y as the counts are (a flight from m(s) to m(s') counts as one from s to
    s'; model.mirrored_pairs)."""
    grid = ["intero.x_bins=4", "intero.y_bins=2", "intero.headings=4"]  # 32 states: often seen
    cfg = load_config(overrides=["physics.seed=5", "intero.naive=true", *grid])
    bins = m.Bins.of(cfg.physics, cfg.intero)
    physics = PhysicsCore(cfg)
    record: list[PhysicsState] = []
    period = 1.0 / cfg.intero.rate_hz

    def keep(topic: str, msg: Message) -> None:
        if not isinstance(msg, PhysicsState) or not msg.in_play:
            return
        last = record[-1] if record else None
        if last is None or msg.t - last.t >= period - 1e-9 or msg.serve != last.serve:
            record.append(msg)

    Lockstep([physics, BaselineCore(cfg, "tracker")], taps=[keep]).run(
        lambda: physics.rallies_done >= 40, 1000.0
    )
    states = [int(bins.state_of(*s.ball)) for s in record]
    pairs = [
        (a, b)
        for (a, b, sa, sb) in zip(states, states[1:], record, record[1:], strict=False)
        if sa.serve == sb.serve and math.isclose(sb.t - sa.t, period, rel_tol=1e-6)
    ]
    n = bins.n_states
    empirical = np.zeros((n, n))
    for a, b in pairs:
        empirical[b, a] += 1
    mirror = bins.mirror_states()
    empirical += empirical[np.ix_(mirror, mirror)]
    visits = empirical.sum(axis=0)
    often = np.flatnonzero(visits >= 30)
    assert len(often) >= 5

    def learned_gap(upto: int) -> float:
        counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
        eye = np.eye(n)
        for a, b in pairs[:upto]:
            one = np.eye(bins.n_paddle)[0]
            counts.learn(np.eye(3)[m.NOTHING], eye[a], one, one, eye[b], 1.0)
        B = counts.transitions().dense()
        freq = empirical[:, often] / visits[often]
        return float(0.5 * np.abs(B[:, often] - freq).sum(axis=0).max())

    assert learned_gap(len(pairs)) < 0.05
    assert learned_gap(len(pairs)) < learned_gap(len(pairs) // 2)


def test_a_naive_level_four_holds_the_centre_until_it_learns(with_level_four) -> None:
    """Flat counts give every target the same G: y* is the centre of the travel."""
    cfg = load_config(overrides=["intero.naive=true", "intero.novelty=false"])
    core = InteroCore(cfg)
    belief = next(b for b in with_level_four[1] if isinstance(b, ProprioBelief))
    core.handle("proprio/belief", belief)
    out = core.tick(belief.t)
    assert out and abs(out[0][1].y_star) < 1e-9


def test_counts_files_from_another_config_are_refused(tmp_path) -> None:
    cfg = load_config()
    core = InteroCore(cfg)
    path = tmp_path / "counts.npz"
    core.counts.save(str(path))
    other = dataclasses.replace(cfg.intero, y_bins=6)
    with pytest.raises(ValueError, match="counts for grid"):
        m.Counts.load(str(path), m.Bins.of(cfg.physics, other))


def test_the_habit_keeps_the_last_policies_where_g_is_flat() -> None:
    """With persistence k, q(pi) = softmax(ln E - gamma G), E = k q_last + (1 - k) / n: flat
    G leaves q(pi) = E; k = 0 makes it uniform."""
    cfg = load_config(overrides=["intero.persistence=0.8"])
    core = InteroCore(cfg)
    n = len(core.q_target)
    core.q_target = np.eye(n)[2]
    assert core._habit() == pytest.approx(0.8 * np.eye(n)[2] + 0.2 / n)
    flat = np.zeros(n)
    from shared.aif import discrete as dm

    assert dm.policy_posterior(flat, cfg.intero.gamma, core._habit()) == pytest.approx(
        core._habit()
    )


def test_a_stale_level_three_belief_makes_no_step(with_level_four) -> None:
    """Level 4 steps only on a belief newer than its last one: a level 3 that went quiet
    teaches no standing ball and sends no target built on old news."""
    core = InteroCore(load_config())
    belief = next(b for b in with_level_four[1] if isinstance(b, ProprioBelief))
    core.handle("proprio/belief", belief)
    assert len(core.tick(belief.t)) == 1
    b_before = core.counts.b.copy()
    assert core.tick(belief.t + 0.2) == []
    assert core.steps == 1 and (core.counts.b != b_before).nnz == 0
