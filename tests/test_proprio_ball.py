"""Level 3's ball evidence embedding (services/proprio/ball.py): the flight, the rules of the
game, the Kalman update against a textbook reference, negative findings against brute-force
integration, late sightings, surprises, the paddles' two outcomes, bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.physics.core import SERVE_DRAWS, draw_serve
from services.proprio.ball import (
    CENTRE_VAR,
    LOST_KEEP,
    LOST_MARGIN_M,
    MIN_OUTCOME_P,
    RESTITUTION,
    BallEmbedding,
    Rules,
    box_moments,
    corner_probability,
    crossing,
    crossing_horizon,
    end_share,
    moment_match_miss,
    propagate,
    serve_moments,
)
from shared import world
from shared.config import Config

DT = 0.01


def embedding(cfg: Config, **kw) -> BallEmbedding:
    return BallEmbedding(cfg.physics, **kw)


def flying(cfg: Config, m, P=None, t: float = 0.0, **kw) -> BallEmbedding:
    """An embedding in flight with state m (and P) at sim time t."""
    e = embedding(cfg, **kw)
    e.launch(t, 1)
    e.m = np.asarray(m, dtype=float)
    e.P = np.diag([1e-6, 1e-6, 1e-4, 1e-4]) if P is None else np.asarray(P, dtype=float)
    return e


# --- the serve ---------------------------------------------------------------------------------


@pytest.mark.parametrize("toward", ["player", "random", "alternate"])
def test_serve_moments_match_the_physics_own_draws(cfg: Config, toward: str) -> None:
    """Against 100,000 serves drawn by the physics' own draw_serve: the launch velocity's
    mean within 1 cm/s and its covariance within 2 % of its largest entry."""
    p = dataclasses.replace(cfg.physics, serve_toward=toward)
    rng = np.random.default_rng(0)
    u = rng.random((100_000, SERVE_DRAWS))
    v = np.array([draw_serve(row, 7, p).velocity() for row in u])
    mean, cov = serve_moments(p, 7)
    assert np.abs(mean - v.mean(axis=0)).max() < 0.01
    assert np.abs(cov - np.cov(v.T)).max() < 0.02 * np.abs(cov).max()


def test_rest_ignores_sightings_and_the_launch_sets_the_serve_moments(cfg: Config) -> None:
    e = embedding(cfg)
    e.rest_at_centre(1.0)
    e.predict(1.2, 0.0)
    assert e.update(np.array([0.05, 0.05]), np.eye(2) * 1e-4, 1.2) is False
    assert np.array_equal(e.m, np.zeros(4)) and e.sightings == 0
    e.launch(1.3, 1)
    mean, cov = serve_moments(cfg.physics, 1)
    assert e.m[2:] == pytest.approx(mean) and e.P[2:, 2:] == pytest.approx(cov)
    assert e.P[0, 0] == pytest.approx(CENTRE_VAR)
    # A sighting from before the launch (a frame of the ball at rest) says nothing of the
    # flight: dropped and counted.
    e.predict(1.35, 0.0)
    before = e.m.copy()
    assert e.update(np.array([0.0, 0.0]), np.eye(2) * 1e-6, 1.29) is False
    assert e.stale == 1 and e.sightings == 0 and np.array_equal(before, e.m)


# --- flight and walls -------------------------------------------------------------------------


def monte_carlo(mean, cov, tau, n=200_000, seed=0):
    """Draw the ball state, move it ballistically, fold y between the walls."""
    rng = np.random.default_rng(seed)
    s = rng.multivariate_normal(mean, cov, n)
    x = s[:, 0] + tau * s[:, 2]
    y = world.fold(s[:, 1] + tau * s[:, 3])
    return np.array([x.mean(), y.mean()]), np.cov(np.stack([x, y]))


def monte_carlo_crossing(mean, cov, line, opponent_line=None, e=1.0, n=200_000, seed=0):
    """Draw the ball state and fly it to x = line (via the opponent's line x = opponent_line,
    vx turned to -e vx there, when it heads away), folding y between the walls: the
    crossing's y mean and variance."""
    rng = np.random.default_rng(seed)
    x, y, vx, vy = rng.multivariate_normal(mean, cov, n).T
    tau = np.zeros(n)
    if opponent_line is not None:
        tau = (opponent_line - x) / vx
        x, vx = np.full(n, opponent_line), -e * vx
    tau = tau + (line - x) / vx
    y_c = world.fold(y + tau * vy)
    return y_c.mean(), y_c.var()


@pytest.mark.parametrize(
    ("mean", "away"),
    [
        ([0.3, 0.1, -1.6, 0.5], False),  # straight to the line
        ([0.0, -0.2, -1.4, -1.6], False),  # a bounce off the bottom wall on the way
        ([0.9, -0.1, 1.5, 0.3], True),  # away: the opponent returns it
    ],
)
def test_the_crossing_is_where_sampled_balls_cross_the_paddle_line(cfg: Config, mean, away) -> None:
    """crossing(): against 200,000 balls drawn from the belief and flown to the player's line
    (walls folded; via the opponent's return when heading away, e = RESTITUTION, no noise
    added; crossings away from a wall, where a fold would squeeze the spread a Gaussian
    mirrored at its mean keeps): its y within 1 cm, its variance within 10 %; the time to
    it is the mean flight's."""
    rules = Rules.of(cfg.physics)
    mean = np.array(mean)
    cov = np.diag([1e-4, 1e-4, 4e-4, 4e-4])
    c = crossing(mean, cov, 0.0, rules, 0.0, crossing_horizon(cfg.physics))
    want_y, want_var = monte_carlo_crossing(
        mean, cov, rules.player_line, rules.opponent_line if away else None, RESTITUTION
    )
    assert abs(c.y - want_y) < 0.01
    assert c.var == pytest.approx(want_var, rel=0.1)
    x, vx = mean[0], mean[2]
    flight = (rules.player_line - x) / vx
    if away:
        flight = (rules.opponent_line - x) / vx + (rules.opponent_line - rules.player_line) / (
            RESTITUTION * vx
        )
    assert c.dt == pytest.approx(flight, rel=1e-9)


def test_no_crossing_is_predicted_for_a_ball_at_rest_or_crawling(cfg: Config) -> None:
    """A resting ball, and one crawling along a face (vx = 0), meets no paddle line."""
    e = embedding(cfg)
    e.rest_at_centre(0.0)
    assert e.crossing() is None
    crawl = flying(cfg, [-1.2, 0.0, 0.0, 1.0])
    assert crawl.crossing() is None
    assert flying(cfg, [0.2, 0.0, -1.5, 0.0]).crossing().y == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("mean", "tau"),
    [
        ([0.2, 0.1, -1.5, 0.8], 0.12),  # stays inside: no wall
        ([0.2, 0.5, -1.5, 1.5], 0.3),  # one bounce off the top wall: y mirrored
        ([0.0, -0.3, 1.0, -1.7], 0.8),  # a bounce off the bottom wall, then 0.55 s on
    ],
)
def test_flight_with_walls_matches_monte_carlo(cfg: Config, mean, tau) -> None:
    """Against 200,000 draws moved and folded (paddles out of the way): means within 2 mm,
    covariances within 5 % of the largest entry, cov(x, y)'s sign mirrored per bounce."""
    rules = dataclasses.replace(Rules.of(cfg.physics), player_line=-50.0, opponent_line=50.0)
    mean = np.array(mean)
    A = np.array([[3, 1, 1, 2], [1, 2, -1, 1], [1, -1, 4, 0], [2, 1, 0, 5]]) * 1e-5
    cov = A @ A.T * 1e4 + np.diag([1e-5, 1e-5, 4e-4, 4e-4])
    m, P, turns, events = propagate(mean, cov, tau, 0.0, rules, 0.0, 0.0)
    assert turns == (0 if tau < 0.2 else 1)
    want_mean, want_cov = monte_carlo(mean, cov, tau)
    assert np.abs(m[:2] - want_mean).max() < 2e-3
    assert np.abs(P[:2, :2] - want_cov).max() < 0.05 * np.abs(want_cov).max()
    assert np.sign(P[0, 1]) == np.sign(want_cov[0, 1])
    assert events == []


def test_unseen_the_belief_widens_as_a_random_acceleration_says(cfg: Config) -> None:
    """No sightings for 1 s: the position variance grows every step, by exactly
    q tau^3 / 3 + tau^2 P_vv + ... (the closed form of F P F' + Q at tau = 1 s)."""
    q = 0.05
    e = flying(cfg, [0.0, 0.0, 0.3, 0.1], np.diag([1e-4, 1e-4, 1e-2, 1e-2]), q=q)
    var = []
    for k in range(1, 101):
        e.predict(k * DT, 0.0)
        var.append(e.P[0, 0])
    assert np.all(np.diff(var) > 0)
    assert var[-1] == pytest.approx(1e-4 + 1e-2 + q / 3)


# --- paddles, the goal, the other outcome --------------------------------------------------------


def test_the_player_paddle_returns_a_ball_it_covers_and_lets_one_it_misses(cfg: Config) -> None:
    """Toward the player at 1.5 m/s from 0.3 m before the paddle's face: with the paddle
    under the ball it turns at the face (bvx -> +e 1.5); 0.4 m away it passes, and in both
    cases the other outcome is followed beside."""
    line = Rules.of(cfg.physics).player_line
    for paddle_y, returned in ((0.1, True), (0.5, False)):
        e = flying(cfg, [line + 0.3, 0.1, -1.5, 0.0])
        for k in range(1, 31):
            e.predict(k * DT, paddle_y)
        assert bool(e.m[2] > 0) is returned
        if returned:
            assert e.m[2] == pytest.approx(RESTITUTION * 1.5)
            assert e.m[0] == pytest.approx(line + RESTITUTION * 1.5 * 0.1, abs=1e-9)
        assert e.alt is not None and bool(e.alt[0][2] > 0) is not returned


@pytest.mark.parametrize(("offset", "sd"), [(0.0, 0.02), (0.14, 0.03), (0.16, 0.01), (0.1, 0.2)])
def test_corner_probability_equals_sampling_the_ball_at_the_face(cfg: Config, offset, sd) -> None:
    """p(|d| > e | |d| <= r) for d = by - paddle_y ~ N(offset, sd^2), e the face's end,
    against 400,000 draws."""
    rules = Rules.of(cfg.physics)
    d = np.random.default_rng(0).normal(offset, sd, 400_000)
    covered = np.abs(d) <= rules.reach
    want = np.mean(np.abs(d[covered]) > rules.end_reach)
    m, P = np.array([rules.player_line, 0.3 + offset, -1.0, 0.0]), np.diag([0.0, sd**2, 0.0, 0.0])
    assert corner_probability(m, P, rules, 0.3) == pytest.approx(want, abs=3e-3)


@pytest.mark.parametrize(("offset", "sd"), [(0.0, 0.15), (0.14, 0.01), (0.16, 0.01), (0.1, 0.2)])
def test_end_share_equals_sampling_the_ball_at_the_face(cfg: Config, offset, sd) -> None:
    """p(|d| > e | |d| <= r), e the paddle's half length, for d ~ N(offset, sd^2), against
    400,000 draws."""
    rules = Rules.of(cfg.physics)
    d = np.random.default_rng(2).normal(offset, sd, 400_000)
    covered = np.abs(d) <= rules.reach
    want = np.mean(np.abs(d[covered]) > world.PADDLE_HALF_LENGTH)
    assert end_share(offset, sd, rules) == pytest.approx(want, abs=3e-3)


def test_a_hit_near_the_paddles_end_widens_the_velocity_a_central_one_does_not(cfg) -> None:
    """The world deflects a ball meeting the paddle's end (and reflects one at its centre
    specularly): with corner_sd the return's vy variance grows by p_corner corner_sd^2, the
    mean untouched; a central hit adds only hit_sd^2."""
    line = Rules.of(cfg.physics).player_line
    P0 = np.diag([1e-6, 1e-6, 1e-4, 1e-4])
    vy_var = {}
    for name, ball_y in (("centre", 0.0), ("end", 0.16)):
        e = flying(cfg, [line + 0.15, ball_y, -1.5, 0.0], P0, q=0.0, hit_sd=0.1, corner_sd=0.8)
        for k in range(1, 21):
            e.predict(k * DT, 0.0)
        assert e.m[2] > 0 and e.m[1] == pytest.approx(ball_y)
        vy_var[name] = e.P[3, 3]
    assert vy_var["centre"] == pytest.approx(1e-4 + 0.1**2, rel=0.01)
    assert vy_var["end"] > vy_var["centre"] + 0.9 * 0.8**2


@pytest.mark.parametrize("aim_sd", [0.0, 0.08, 0.15, 0.4])
def test_a_return_off_the_opponent_widens_by_the_share_of_its_hits_near_its_end(
    cfg: Config, aim_sd: float
) -> None:
    """The opponent is not sensed but steers at the ball, meeting it at d = by - oy ~
    N(0, aim_sd^2): its return's vy variance grows by p_corner corner_sd^2, p_corner the
    share of d beyond the face's end among those within reach (against 400,000 draws), the
    mean untouched; aim_sd 0 (always at its centre) adds only hit_sd^2."""
    rules = Rules.of(cfg.physics)
    d = np.random.default_rng(1).normal(0.0, max(aim_sd, 1e-9), 400_000)
    covered = np.abs(d) <= rules.reach
    share = np.mean(np.abs(d[covered]) > rules.end_reach)
    e = flying(
        cfg,
        [rules.opponent_line - 0.15, 0.2, 1.5, 0.0],
        q=0.0,
        hit_sd=0.1,
        corner_sd=0.8,
        opponent_aim_sd=aim_sd,
    )
    for k in range(1, 21):
        e.predict(k * DT, 0.0)
    # The return is the belief, or (aim_sd 0.4: a hit near the end the likelier) the outcome
    # followed beside it.
    m, P = (e.m, e.P) if e.m[2] < -0.5 else e.alt[:2]
    assert m[2] < 0 and m[1] == pytest.approx(0.2) and m[3] == pytest.approx(0.0)
    assert P[3, 3] == pytest.approx(1e-4 + 0.1**2 + share * 0.8**2, abs=3e-3)


def test_a_sighting_picks_the_outcome_that_happened(cfg: Config) -> None:
    """The opponent is assumed to return; sightings of the ball flying on past its line
    settle the other outcome (the miss) within three sightings, and the belief follows."""
    line = Rules.of(cfg.physics).opponent_line
    e = flying(cfg, [line - 0.1, 0.0, 1.5, 0.0])
    truth_x = line - 0.1
    for k in range(1, 16):
        e.predict(k * DT, 0.0)
        truth_x += 1.5 * DT
        if k >= 10 and k % 2 == 0:
            e.update(np.array([truth_x, 0.0]), np.eye(2) * 1e-5, k * DT)
    assert e.alternatives == 1 and e.alt is None
    assert e.m[2] > 0 and e.m[0] == pytest.approx(truth_x, abs=0.01)


@pytest.mark.parametrize("deflected", [True, False])
def test_at_the_opponent_a_deflection_off_its_end_is_followed_beside_the_return(
    cfg: Config, deflected: bool
) -> None:
    """With the opponent's aim known (it steers at the ball, d ~ N(0, 0.15^2)), the other
    outcome followed at its line is the ball deflected off its end along its face (vx ~ 0,
    vy widened), at the prior odds of a hit at its end edge, p / (1 - p). Sightings of a ball
    crawling along the face settle it within seven sightings and the belief follows;
    sightings of a plain return drop it."""
    rules = Rules.of(cfg.physics)
    p = end_share(0.0, 0.15, rules)
    e = flying(cfg, [rules.opponent_line - 0.1, 0.0, 1.5, 0.0], opponent_aim_sd=0.15)
    e.predict(0.1, 0.0)  # the contact at 1/15 s
    assert e.alt is not None and e.alt[2].opponent_deflects
    assert e.alt[4] == pytest.approx(math.log(p / (1 - p)))
    assert e.alt[0][2] == 0.0 and e.alt[1][3, 3] > e.P[3, 3]
    contact_t = 0.1 / 1.5
    for k in range(11, 25):
        t = k * DT
        e.predict(t, 0.0)
        if k % 2 == 0:
            if deflected:  # along the face at 1.5 m/s
                z = np.array([rules.opponent_line, 1.5 * (t - contact_t)])
            else:  # returned at e 1.5 m/s
                z = np.array([rules.opponent_line - RESTITUTION * 1.5 * (t - contact_t), 0.0])
            e.update(z, np.eye(2) * 1e-4, t)
    assert e.alt is None and e.alternatives == int(deflected)
    if deflected:
        assert abs(e.m[2]) < 0.3 and e.m[3] > 1.0
    else:
        assert e.m[2] == pytest.approx(-RESTITUTION * 1.5, abs=0.1)


@pytest.mark.parametrize("offset", [0.0, 0.1, 0.165, -0.165])
def test_where_the_opponent_is_known_sets_the_odds_of_a_deflection(
    cfg: Config, offset: float
) -> None:
    """The opponent's place known (level 3's track: oy, sd 1 cm) with the ball meeting it
    at d = by - oy: at its centre (d = 0) or a corner of its face (0.1 m: beyond the flat
    reach, within the face, a return with vy changed) the deflection is unlikely and the
    return stays the belief; at its end edge (|d| = 0.165 m, the ball's centre beyond the
    face) the deflection is the likelier, becomes the belief (which level 2's predictions
    follow), and the return is followed beside it, at the odds p / (1 - p) of end_share(d, s)."""
    rules = Rules.of(cfg.physics)
    e = flying(cfg, [rules.opponent_line - 0.1, 0.2, 1.5, 0.0], opponent_aim_sd=0.15)
    e.opponent = (0.2 - offset, 0.01**2)
    e.predict(0.1, 0.0)  # the contact at 1/15 s
    assert e.alt is not None
    returned = e.P if abs(offset) < 0.15 else e.alt[1]
    p = end_share(offset, math.sqrt(returned[1, 1] + 0.01**2), rules)
    if abs(offset) < 0.15:
        assert p < 0.05 and e.m[2] < -1.0 and e.alt[2].opponent_deflects
        assert e.alt[4] == pytest.approx(math.log(p / (1 - p)), abs=1e-6)
    else:
        assert p > 0.5 and abs(e.m[2]) < 0.5 and not e.alt[2].opponent_deflects
        assert e.alt[0][2] < -1.0 and e.alt[4] == pytest.approx(-math.log(p / (1 - p)), rel=1e-3)


def test_a_belief_past_the_goal_line_while_the_rally_goes_on_is_turned_back(cfg: Config) -> None:
    rules = Rules.of(cfg.physics)
    e = flying(cfg, [-rules.goal_x - LOST_MARGIN_M + 0.01, 0.4, -1.0, 0.0])
    e.predict(0.02, 0.0)  # the paddle far away at y = 0: no return foreseen
    assert e.losses == 1 and e.m[2] > 0 and e.m[0] > rules.player_line
    assert e.P[0, 0] > 0.01 and e.P[2, 2] >= e.change_var


# --- the Kalman update ----------------------------------------------------------------------------


def textbook_kalman(m, P, zs, R, q, dt):
    """The discrete Kalman filter with constant-velocity F and white-acceleration Q, written
    out on its own: predict m = F m, P = F P F' + Q; update with H = [I 0]."""
    F = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    Q = q * np.block(
        [[dt**3 / 3 * np.eye(2), dt**2 / 2 * np.eye(2)], [dt**2 / 2 * np.eye(2), dt * np.eye(2)]]
    )
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    for z in zs:
        m, P = F @ m, F @ P @ F.T + Q
        if z is not None:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            m = m + K @ (z - H @ m)
            P = (np.eye(4) - K @ H) @ P
    return m, P


def test_the_update_is_the_kalman_filter_on_a_straight_flight(cfg: Config) -> None:
    """30 steps in mid-table, a sighting every 4th (2 cm noise): the same mean and
    covariance as the textbook filter, to 1e-10."""
    rng = np.random.default_rng(1)
    m0, P0 = np.array([0.0, 0.0, 0.5, -0.3]), np.diag([1e-3, 1e-3, 0.1, 0.1])
    R = np.eye(2) * 0.02**2
    zs = [
        (np.array([0.5, -0.3]) * (k + 1) * DT + rng.normal(0, 0.02, 2)) if k % 4 == 3 else None
        for k in range(30)
    ]
    e = flying(cfg, m0, P0, q=0.5, gate=1e9)
    for k, z in enumerate(zs):
        e.predict((k + 1) * DT, 0.0)
        if z is not None:
            e.update(z, R, (k + 1) * DT)
    m, P = textbook_kalman(m0, P0, zs, R, 0.5, DT)
    assert e.m == pytest.approx(m, abs=1e-10)
    assert pytest.approx(P, abs=1e-10) == e.P


def test_a_late_sighting_is_replayed_where_it_belongs_even_across_a_bounce(cfg: Config) -> None:
    """A sighting taken 30 ms ago, before a wall bounce, fused late gives the state that
    fusing it on time and flying on would have given (to 1e-9)."""
    start = [0.0, world.BALL_HALF_Y - 0.03, 0.5, 1.0]  # reaches the wall in 30 ms
    on_time, late = flying(cfg, start), flying(cfg, start)
    z, R = np.array([0.0, world.BALL_HALF_Y - 0.02]), np.eye(2) * 1e-4
    for k in range(1, 7):
        on_time.predict(k * DT, 0.0)
        if k == 1:
            on_time.update(z, R, DT)
        late.predict(k * DT, 0.0)
    late.update(z, R, DT)
    assert late.t == on_time.t and on_time.reflections == late.reflections == 1
    assert late.m == pytest.approx(on_time.m, abs=1e-9)
    assert pytest.approx(on_time.P, abs=1e-9) == late.P


def test_one_surprise_is_dropped_and_two_in_a_row_restart_the_velocity(cfg: Config) -> None:
    e = flying(cfg, [0.0, 0.0, 1.0, 0.0])
    e.predict(DT, 0.0)
    far = np.array([0.3, 0.2])
    before = e.m.copy()
    assert e.update(far, np.eye(2) * 1e-6, DT) is True
    assert np.array_equal(e.m, before) and e.surprises == 1 and e.sightings == 0
    e.predict(2 * DT, 0.0)
    assert e.update(far, np.eye(2) * 1e-6, 2 * DT) is True
    assert e.surprises == 2 and e.sightings == 1
    assert e.m[:2] == pytest.approx(far, abs=1e-3)  # the change point took the sighting
    assert e.P[2, 2] > 0.5 * e.change_var  # and its velocity starts over, wide


@pytest.mark.parametrize(
    "z",
    [np.array([np.nan, 0.1]), np.array([0.1, np.inf]), np.array([0.1, 0.2, 0.3]), np.array([])],
)
def test_bad_sightings_are_refused_and_change_nothing(cfg: Config, z) -> None:
    e = flying(cfg, [0.0, 0.0, 1.0, 0.0])
    e.predict(DT, 0.0)
    m, P = e.m.copy(), e.P.copy()
    assert e.update(z, np.eye(2) * 1e-4, DT) is False
    assert e.update(np.array([0.01, 0.0]), np.full((2, 2), np.nan), DT) is False
    assert np.array_equal(e.m, m) and np.array_equal(e.P, P) and e.sightings == 0


# --- negative findings -------------------------------------------------------------------------

BOX_CASES = [
    # (mean, covariance, box lo, box hi): a box over the mean, one cutting a correlated
    # Gaussian's flank, a narrow Gaussian inside a wide box, a box in a wide Gaussian.
    ([0.3, 0.1], [[4e-3, 1e-3], [1e-3, 2e-3]], [0.25, 0.05], [0.35, 0.15]),
    ([0.0, 0.0], [[1e-2, -6e-3], [-6e-3, 5e-3]], [0.05, -0.2], [0.3, 0.02]),
    ([0.1, -0.1], [[1e-5, 4e-6], [4e-6, 3e-6]], [0.0, -0.2], [0.19, 0.0]),
    ([0.0, 0.0], [[1.0, 0.3], [0.3, 0.5]], [0.2, 0.1], [0.29, 0.19]),
]


def brute_box(mu, S, lo, hi, n: int = 1201):
    """Mass, mean and covariance of N(mu, S) over the box by the midpoint rule on n x n."""
    xs = lo[0] + (np.arange(n) + 0.5) * (hi[0] - lo[0]) / n
    ys = lo[1] + (np.arange(n) + 0.5) * (hi[1] - lo[1]) / n
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    d = np.stack([X - mu[0], Y - mu[1]], axis=-1)
    Si = np.linalg.inv(S)
    dens = np.exp(-0.5 * np.einsum("...i,ij,...j", d, Si, d)) / (
        2 * np.pi * np.sqrt(np.linalg.det(S))
    )
    cell = (hi[0] - lo[0]) * (hi[1] - lo[1]) / n**2
    w = dens.sum() * cell
    mean = np.array([(dens * X).sum(), (dens * Y).sum()]) * cell / w
    dx, dy = X - mean[0], Y - mean[1]
    cov = np.array(
        [[(dens * dx * dx).sum(), (dens * dx * dy).sum()], [0.0, (dens * dy * dy).sum()]]
    )
    cov[1, 0] = cov[0, 1]
    return w, mean, cov * cell / w


@pytest.mark.parametrize("case", BOX_CASES)
def test_box_moments_match_brute_force_integration(case) -> None:
    """A Gaussian's mass in a box and its moments there: against the midpoint rule on a
    1201 x 1201 grid, to 1e-5 relative in mass and 1e-4 of the box-scale in the moments."""
    mu, S, lo, hi = (np.asarray(v, dtype=float) for v in case)
    w, mean, cov = box_moments(mu, S, lo, hi)
    w_ref, mean_ref, cov_ref = brute_box(mu, S, lo, hi)
    assert w == pytest.approx(w_ref, rel=1e-5)
    scale = float(np.max(hi - lo))
    assert mean == pytest.approx(mean_ref, abs=1e-4 * scale)
    assert pytest.approx(cov_ref, abs=1e-4 * scale**2) == cov


def test_a_box_far_from_the_gaussian_holds_nothing() -> None:
    w, mean, _ = box_moments(np.zeros(2), np.eye(2) * 1e-4, np.array([1.0, 1.0]), np.ones(2) * 2)
    assert w == 0.0 and np.array_equal(mean, np.zeros(2))


@pytest.mark.parametrize("ratio", [0.0, 0.05, 0.5])
def test_a_negative_finding_is_the_moment_matched_posterior(ratio: float) -> None:
    """The state's posterior mean and covariance under l(b) = 1 - (1 - ratio) 1_box(b), the
    velocity through the prior's correlations, and ln Z: against a million weighted draws
    from the 4-D prior (to 1.5 % of each standard deviation)."""
    rng = np.random.default_rng(4)
    m = np.array([0.3, 0.1, 1.2, -0.4])
    A = rng.normal(size=(4, 4)) * np.array([0.04, 0.04, 0.3, 0.3])[:, None]
    P = A @ A.T + np.diag([1e-4, 1e-4, 1e-2, 1e-2])
    lo, hi = m[:2] - np.array([0.03, 0.05]), m[:2] + np.array([0.06, 0.02])
    m_new, P_new, ln_z = moment_match_miss(m, P, lo, hi, ratio)
    x = rng.multivariate_normal(m, P, 1_000_000)
    inside = np.all((x[:, :2] >= lo) & (x[:, :2] <= hi), axis=1)
    weight = np.where(inside, ratio, 1.0)
    mean_ref = weight @ x / weight.sum()
    d = x - mean_ref
    cov_ref = (d * weight[:, None]).T @ d / weight.sum()
    sd = np.sqrt(np.diag(cov_ref))
    assert np.all(np.abs(m_new - mean_ref) < 0.015 * sd)
    assert np.all(np.abs(np.sqrt(np.diag(P_new)) - sd) < 0.015 * sd)
    assert ln_z == pytest.approx(np.log(weight.mean()), abs=0.01)


def test_a_look_at_the_believed_ball_that_misses_it_moves_and_widens_the_belief(
    cfg: Config,
) -> None:
    """A fixation on the cell the ball is believed in, no ball there: the belief leaves the
    cell and grows, the finding's ln Z says it was unexpected; a ratio of 1 (no sample) or
    a bad box changes nothing; while the ball rests, nothing is learnt."""
    e = flying(cfg, [0.2, 0.1, 1.0, 0.3], np.diag([4e-4, 4e-4, 1e-2, 1e-2]))
    e.predict(DT, 0.0)
    m, P = e.m.copy(), e.P.copy()
    lo, hi = m[:2] - 0.04, m[:2] + 0.04  # two sd either way
    for bad in [
        (lo, hi, 1.0),
        (hi, lo, 0.01),
        (np.array([np.nan, 0.0]), hi, 0.01),
        (lo[:1], hi, 0.01),
        (lo, hi, -0.5),
    ]:
        assert e.miss(*bad, DT) == 0.0
        assert np.array_equal(e.m, m) and np.array_equal(e.P, P)
    ln_z = e.miss(lo, hi, 0.01, DT)
    assert ln_z < np.log(0.2) and e.misses == 1
    assert np.trace(e.P[:2, :2]) > np.trace(P[:2, :2])
    # The mass left is outside the box: the mean is pushed off its centre to one side only
    # by the box's asymmetry, so its spread, not its mean, carries the finding.
    w_after, _, _ = box_moments(e.m[:2], e.P[:2, :2], lo, hi)
    w_before, _, _ = box_moments(m[:2], P[:2, :2], lo, hi)
    assert w_after < w_before
    resting = embedding(cfg)
    resting.rest_at_centre(0.0)
    assert resting.miss(np.array([-0.1, -0.1]), np.array([0.1, 0.1]), 0.01, 0.0) == 0.0


def test_a_late_miss_is_replayed_where_it_belongs(cfg: Config) -> None:
    """A negative finding 30 ms late gives what fusing it on time and flying on gives."""
    start = [0.0, 0.0, 1.0, 0.5]
    on_time, late = (flying(cfg, start, np.diag([1e-3, 1e-3, 0.05, 0.05])) for _ in range(2))
    lo, hi = np.array([-0.01, -0.02]), np.array([0.04, 0.03])
    for k in range(1, 5):
        on_time.predict(k * DT, 0.0)
        if k == 1:
            on_time.miss(lo, hi, 0.02, DT)
        late.predict(k * DT, 0.0)
    late.miss(lo, hi, 0.02, DT)
    assert late.m == pytest.approx(on_time.m, abs=1e-9)
    assert pytest.approx(on_time.P, abs=1e-9) == late.P


def test_a_miss_the_belief_cannot_explain_widens_it_before_the_cut(cfg: Config) -> None:
    """A belief sure the ball is in the cell looked at (2 mm spread in a 9.4 cm cell), no
    ball seen: the exact posterior of so sure a Gaussian would hardly move (its mass lies
    inside the box), so the belief is taken as wrong: widened by the box and the surprise
    velocity, then cut; most of what remains lies outside the box."""
    e = flying(cfg, [0.2, 0.1, 1.0, 0.3], np.diag([4e-6, 4e-6, 1e-4, 1e-4]))
    e.predict(DT, 0.0)
    lo, hi = e.m[:2] - 0.047, e.m[:2] + 0.047
    ln_z = e.miss(lo, hi, 0.02, DT)
    assert ln_z < np.log(0.1) and e.lost_looks == 1
    # Its velocity: the old one or something new, half and half (LOST_KEEP).
    assert np.diag(e.P)[2:].min() >= (1 - LOST_KEEP) * e.change_var
    assert e.m[2:] == pytest.approx(LOST_KEEP * np.array([1.0, 0.3]), abs=0.05)
    w, _, _ = box_moments(e.m[:2], e.P[:2, :2], lo, hi)
    assert w < 0.5 and np.sqrt(np.diag(e.P)[:2]).min() > 0.047


def test_a_lost_look_long_after_the_last_sighting_searches_the_whole_table(cfg) -> None:
    """Unseen for 0.5 s in play, a look where the belief is sure the ball is finds nothing:
    the belief starts over from the play area's moments (centre, uniform variances, any
    velocity), cut where the look was (which hardly moves so wide a belief). A sighting in
    between keeps it to the widening of a lost look."""
    e = flying(cfg, [0.2, 0.1, 1.0, 0.3], np.diag([4e-6, 4e-6, 1e-4, 1e-4]), q=0.0)
    for k in range(1, 51):
        e.predict(k * DT, 0.0)
    lo, hi = e.m[:2] - 0.047, e.m[:2] + 0.047
    e.miss(lo, hi, 0.02, 50 * DT)
    assert e.searches == 1 and e.alt is None
    # The play area: between the goal lines and the walls' contact lines.
    width = np.array([2 * cfg.physics.goal_x, 2 * world.BALL_HALF_Y])
    assert np.sqrt(np.diag(e.P)[:2]) == pytest.approx(width / np.sqrt(12), rel=0.05)
    assert np.abs(e.m[:2]).max() < 0.05 and np.abs(e.m[2:]).max() < 0.05
    seen = flying(cfg, [0.2, 0.1, 1.0, 0.3], np.diag([4e-6, 4e-6, 1e-4, 1e-4]), q=0.0)
    for k in range(1, 51):
        seen.predict(k * DT, 0.0)
        if k == 45:
            seen.update(seen.m[:2].copy(), np.eye(2) * 1e-6, k * DT)
    seen.miss(seen.m[:2] - 0.047, seen.m[:2] + 0.047, 0.02, 50 * DT)
    assert seen.lost_looks == 1 and seen.searches == 0


# --- a touch the paddle feels ------------------------------------------------------------------


def test_a_felt_touch_places_a_belief_that_was_elsewhere_at_the_paddle_leaving(cfg) -> None:
    """The belief lost mid-table, still coming in at 1.2 m/s, when the paddle (at y 0.4)
    feels the ball: it is placed at the face within the paddle's reach, leaving at the
    restituted speed with the surprise spread; what came before is not replayed into it."""
    e = flying(cfg, [-0.3, 0.5, -1.2, 0.1], change_sd=1.0)
    assert e.felt_touch(0.005, 0.4) is True
    line, reach = Rules.of(cfg.physics).player_line, Rules.of(cfg.physics).reach
    assert e.m == pytest.approx([line, 0.4, RESTITUTION * 1.2, 0.1])
    assert e.P[1, 1] == pytest.approx(reach**2 / 3) and e.P[2, 2] == pytest.approx(1.0)
    assert e.t == 0.005 and e.alt is None and e.touch_placements == e.touches == 1


def test_a_felt_touch_only_refines_a_belief_that_agrees(cfg) -> None:
    """A belief already leaving the face (it foresaw the return) keeps its velocity; its y
    moves toward the paddle's centre by the touch's weight, never past it."""
    line = Rules.of(cfg.physics).player_line
    e = flying(cfg, [line + 0.02, 0.3, 1.5, -0.2], P=np.diag([1e-4, 0.01, 0.04, 0.04]))
    assert e.felt_touch(0.0, 0.4) is False
    assert 0.3 < e.m[1] < 0.4 and e.m[2:] == pytest.approx([1.5, -0.2], abs=1e-9)
    assert e.touches == 1 and e.touch_placements == 0


def test_a_felt_touch_settles_the_miss_followed_beside_the_return(cfg) -> None:
    """The ball crosses the player's line at the paddle: the return is the belief and the
    miss is followed beside. The touch rules the miss out: it is dropped, and neither a
    look that misses the returned ball by a hair nor a late sighting replayed from before
    the touch brings it back."""
    rules = Rules.of(cfg.physics)
    e = flying(cfg, [rules.player_line + 0.03, 0.3, -1.5, 0.0])
    for k in range(1, 4):
        e.predict(k * DT, 0.3)
    assert e.alt is not None and e.alt[2].player_returns is False
    e.felt_touch(3 * DT, 0.3)
    assert e.alt is None
    late = rules.player_line + 0.015 - 0.03 * 1.5 + 0.015  # where it was 0.02 s ago
    e.update(np.array([late, 0.3]), np.eye(2) * 1e-4, DT)
    for k in range(4, 8):
        e.predict(k * DT, 0.3)
        e.miss(np.array([e.m[0] + 0.03, 0.2]), np.array([e.m[0] + 0.4, 0.4]), 1e-3, k * DT)
    assert e.alt is None and e.m[2] > 1.0


@pytest.mark.parametrize("offset", [0.0, 0.13, 0.165])
def test_a_touch_at_the_paddle_s_end_edge_follows_its_deflection_beside(cfg, offset) -> None:
    """The paddle (at y 0.3) feels a ball it foresaw returning, at offset d = by - paddle_y
    (its y known to 1 cm). At its centre (d = 0) the deflection along its face is ruled out
    (p = end_share under 1e-6) and nothing is followed beside. At a corner of its face (d
    = 0.13 m: beyond the flat reach, within the face; traced, such a ball returned at 1.2
    m/s) the return stays the belief, the deflection beside at odds p / (1 - p) < 1/20. At
    its end edge (d = 0.165 m, the ball's centre beyond the face) the deflection is the
    likelier, so it is the belief (vx 0) and the return is followed beside at odds (1 - p)
    / p (p at most 1 - MIN_OUTCOME_P). A late sighting from before the touch, replayed
    across it, leaves the same two outcomes."""
    rules = Rules.of(cfg.physics)
    P = np.diag([1e-6, 1e-4, 1e-4, 1e-4])
    m = [rules.player_line + 0.03, 0.3 + offset, -1.5, 0.0]
    e = flying(cfg, m, P=P, opponent_aim_sd=0.15)
    for k in range(1, 4):
        e.predict(k * DT, 0.3)
    met_y, met_sd = e.m[1], math.sqrt(e.P[1, 1])  # where the belief met the paddle
    e.felt_touch(3 * DT, 0.3)
    p = min(end_share(met_y - 0.3, met_sd, rules), 1 - MIN_OUTCOME_P)
    if not offset:
        assert e.alt is None and e.m[2] > 1.0
        return
    assert e.alt is not None and e.alt[2] == e.rules
    if offset < rules.end_reach:
        rm, dm = e.m, e.alt[0]
        assert rm[2] > 1.0 and dm[2] == 0.0
        assert p < 0.05 and e.alt[4] == pytest.approx(math.log(p / (1 - p)))
        return
    dm, rm = e.m, e.alt[0]
    assert dm[2] == 0.0 and rm[2] > 1.0
    assert p > 0.5 and e.alt[4] == pytest.approx(math.log((1 - p) / p))
    e.update(np.array([rules.player_line + 0.01, 0.3 + offset]), np.eye(2) * 1e-4, 2 * DT)
    assert e.alt is not None and e.m[2] == pytest.approx(0.0, abs=0.5) and e.alt[0][2] > 1.0


@pytest.mark.parametrize("offset", [0.0, 0.165])
def test_a_touch_felt_before_the_belief_reached_the_face_turns_it_there(cfg, offset) -> None:
    """The contact is felt from its first millisecond, when the belief may still be 2 cm
    short of the face, coming in: it agrees (no placement), it is turned (vx = e 1.5), its
    place kept (known to a millimetre and a centimetre) beside the touch's. Met at the
    paddle's end edge (the ball's centre 0.165 m from the paddle's, beyond the face: traced,
    such a ball left at vx -0.14 and crawled behind the face, no hit counted), the crawl
    along the face is the belief and the return is followed beside."""
    rules = Rules.of(cfg.physics)
    P = np.diag([1e-6, 1e-4, 1e-4, 1e-4])
    e = flying(cfg, [rules.player_line + 0.02, 0.3 + offset, -1.5, 0.4], P=P, opponent_aim_sd=0.15)
    assert e.felt_touch(0.0, 0.3) is False and e.touch_placements == 0
    turned = e.alt[0] if offset else e.m
    assert turned[2] == pytest.approx(RESTITUTION * 1.5)
    assert turned[0] == pytest.approx(rules.player_line + 0.02, abs=0.002)
    assert turned[1] == pytest.approx(0.3 + offset, abs=0.01)
    if offset:
        assert e.m[2] == 0.0 and e.alt[4] < 0.0  # the crawl, the likelier
    else:
        assert e.alt is None


def test_a_ball_at_rest_feels_no_touch(cfg) -> None:
    e = embedding(cfg)
    e.rest_at_centre(0.0)
    assert e.felt_touch(0.1, 0.0) is False and e.touches == 0
    assert np.allclose(e.m, 0.0)
