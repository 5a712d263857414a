"""Level 4's generative model (services/intero/model.py): the BMR discretisation against
brute-force integration, the rules' transitions and hit mapping, the planner, the counts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.intero import model as m
from shared import world
from shared.aif import discrete as dm
from shared.config import load_config


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def small_bins(cfg, **grid):
    intero = dataclasses.replace(cfg.intero, **grid)
    return m.Bins.of(cfg.physics, intero)


def brute_force_log_evidence(mean, cov, rE, rC, pC, points: int = 26) -> np.ndarray:
    """ln int q(theta) r_s(theta) / p(theta) dtheta for each reduced prior r_s, by the
    trapezoid rule on a 4-D grid over q's +-6 sd (spectrally accurate on Gaussians)."""
    sd = np.sqrt(np.diag(cov))
    axes = [np.linspace(mu - 6 * s, mu + 6 * s, points) for mu, s in zip(mean, sd, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 4)
    volume = np.prod([a[1] - a[0] for a in axes])

    def log_normal(x, mu, C):
        d = x - mu
        P = np.linalg.inv(C)
        return -0.5 * np.einsum("ni,ij,nj->n", d, P, d) - 0.5 * math.log(
            np.linalg.det(2 * math.pi * C)
        )

    base = log_normal(grid, mean, cov) - log_normal(grid, np.zeros(4), pC)
    out = []
    for mu in rE:
        v = base + log_normal(grid, mu, rC)
        top = v.max()
        out.append(top + math.log(np.exp(v - top).sum() * volume))
    return np.array(out)


def test_bmr_discretisation_equals_brute_force_integration(cfg) -> None:
    """q(s) = softmax(dF_s) by the BMR formula against softmax of the integral of
    q(theta) r_s(theta) / p(theta) done on a grid, for a correlated belief near a bin
    corner (so several states share it)."""
    bins = small_bins(cfg, x_bins=3, y_bins=3, headings=4)
    rE, rC = bins.reduced_priors()
    mean = np.array([-0.4, 0.2, -1.2, 0.9])
    A = np.array([[0.12, 0.0, 0, 0], [0.03, 0.1, 0, 0], [0.05, 0, 0.4, 0], [0, 0.02, 0.1, 0.35]])
    cov = A @ A.T
    got = m.discretise(bins, mean, cov)
    want = brute_force_log_evidence(mean, cov, rE, rC, np.diag(m.FULL_PRIOR_SD**2))
    want = np.exp(want - want.max())
    want /= want.sum()
    assert got.shape == (bins.n_states,)
    assert np.abs(got - want).max() < 1e-6
    assert got.max() < 0.9  # the belief is shared between states: the check is not trivial


def test_a_sharp_belief_falls_in_its_own_state(cfg) -> None:
    """The state holding a sharp belief is the likeliest (the reduced priors are Gaussian,
    so a belief near a bin's edge leaves some weight to the neighbour)."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    for x, y, vx, vy in [(-1.0, 0.3, -1.5, 0.5), (0.8, -0.6, 1.2, -1.0), (0.1, 0.05, -1.7, -0.1)]:
        q = m.discretise(bins, np.array([x, y, vx, vy]), np.eye(4) * 1e-6)
        assert int(np.argmax(q)) == int(bins.state_of(x, y, vx, vy)) and q.max() > 0.6


def test_state_indices_round_trip(cfg) -> None:
    bins = m.Bins.of(cfg.physics, cfg.intero)
    s = np.arange(bins.n_states)
    assert np.array_equal(bins.index(*bins.unravel(s)), s)


def test_rules_transitions_are_stochastic_and_move_the_ball_its_way(cfg) -> None:
    """Columns sum to 1; a ball heading to the player, a little downward, in a middle
    x-bin stays or moves up to two x-bins toward the player (0.28-0.4 m a step), never
    away, and keeps its heading."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    B = m.rules_transitions(bins, cfg.physics, samples=64, seed=0)
    assert np.allclose(B.sum(axis=0), 1.0)
    angle = math.radians(185.0)
    s = int(bins.state_of(0.15, 0.09, math.cos(angle), math.sin(angle)))
    ix0, iy0, ih0 = bins.unravel(s)
    ix, iy, ih = bins.unravel(np.flatnonzero(B[:, s] > 0))
    assert set(ix.tolist()) <= {ix0 - 2, ix0 - 1, ix0} and set(ih.tolist()) == {ih0}
    assert set(iy.tolist()) <= {iy0 - 1, iy0}  # vy < 0: down, by less than a bin


def test_the_first_bin_reflects_at_the_player_line(cfg) -> None:
    """A ball in the player's x-bin heading at it comes back out (the rules return it)."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    B = m.rules_transitions(bins, cfg.physics, samples=256, seed=1)
    angle = math.radians(160.0)
    s = int(bins.state_of(bins.x_edges[0] + 0.05, 0.1, math.cos(angle), math.sin(angle)))
    _, _, ih = bins.unravel(np.arange(bins.n_states))
    returned = B[:, s][np.cos(bins.heading_angles()[ih]) > 0].sum()
    assert returned > 0.5


def test_paddle_transitions_move_by_the_speed_limit_and_never_past_the_target(cfg) -> None:
    bins = m.Bins.of(cfg.physics, cfg.intero)
    B = m.paddle_transitions(bins, cfg.physics.paddle_speed)
    n = bins.n_paddle
    assert np.allclose(B.sum(axis=0), 1.0)
    idx = np.arange(n)
    rate = cfg.physics.paddle_speed * bins.dt / bins.paddle_width
    for u in range(n):
        assert B[u, u, u] == pytest.approx(1.0)  # there already: stays
        far = 0 if u >= n // 2 else n - 1
        mean_move = float(B[:, far, u] @ idx) - far
        assert abs(mean_move) == pytest.approx(min(rate, abs(u - far)))
        between = (idx >= min(u, far)) & (idx <= max(u, far))
        assert B[~between, far, u].sum() == 0.0


def test_hit_mapping_from_the_rules(cfg) -> None:
    """Hits and misses only where a ball in the first x-bin heads to the player; a paddle
    bin centred on the ball's y-bin covers it (hit over miss), a far one does not."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    A = m.hit_likelihood(bins)
    assert np.allclose(A.sum(axis=0), 1.0)
    ix, iy, ih = bins.unravel(np.arange(bins.n_states))
    toward = np.cos(bins.heading_angles()[ih]) < 0
    elsewhere = ~((ix == 0) & toward)
    assert A[m.NOTHING, elsewhere].min() > 1 - 3 * m.OUTCOME_FLOOR
    s = int(bins.state_of(bins.x_edges[0] + 0.05, 0.1, -1.6, 0.3))
    _, iy, _ = bins.unravel(s)
    yc = 0.5 * (bins.y_edges[iy] + bins.y_edges[iy + 1])
    near = int(np.argmin(np.abs(bins.paddle_y - yc)))
    far = int(np.argmax(np.abs(bins.paddle_y - yc)))
    assert A[m.HIT, s, near] > A[m.MISS, s, near] and A[m.MISS, s, far] > 10 * A[m.HIT, s, far]


def test_the_hit_mapping_is_tied_across_the_sectors_of_a_cell(cfg) -> None:
    """States that differ only in their heading's sector (same x- and y-bin, same sign of
    vx) share one Dirichlet: they see the same A, the rules' mean over them; a contact
    learned from one state teaches its whole cell and nothing else."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    A, rules = counts.hit_mapping(), m.hit_likelihood(bins)
    cells = bins.hit_cell(np.arange(bins.n_states))
    assert cells.max() + 1 == bins.n_hit_cells == 2 * bins.nx * bins.ny
    s = int(bins.state_of(bins.x_edges[0] + 0.05, 0.1, -1.6, 0.3))
    mates = np.flatnonzero(cells == cells[s])
    assert len(mates) == bins.headings // 2
    assert np.allclose(A[:, mates], A[:, [s]])
    assert np.allclose(A[:, s], rules[:, mates].mean(axis=1))
    before = counts.a.copy()
    counts.learn(np.eye(3)[m.MISS], np.eye(bins.n_states)[s], np.eye(bins.n_paddle)[2], None, 1)
    changed = np.argwhere(counts.a != before)
    assert changed.tolist() == [[m.MISS, cells[s], 2]]


def plan_for(cfg, ball: np.ndarray) -> tuple[m.Bins, np.ndarray]:
    """q(target) for a sharp ball belief, the paddle at the centre, the rules' counts."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    q_ball = m.discretise(bins, ball, np.eye(4) * 1e-4)
    q_paddle = m.discretise_paddle(bins, 0.0, 1e-6)
    B = [[counts.transitions()], m.paddle_transitions(bins, cfg.physics.paddle_speed)]
    G = dm.expected_free_energy(
        [counts.hit_mapping()],
        B,
        [m.preferences(cfg.intero.hit_nats, cfg.intero.miss_nats)],
        [q_ball, q_paddle],
        m.hold_policies(bins.n_paddle, cfg.intero.horizon),
        A_factor_list=[[0, 1]],
    )
    return bins, dm.policy_posterior(G, cfg.intero.gamma)


@pytest.mark.parametrize(
    ("angle_deg", "x0"),
    [(-50.0, 0.2), (-20.0, 0.2), (10.0, 0.2), (35.0, 0.2), (-58.0, -0.6)],
)
def test_with_known_transitions_the_planner_picks_where_the_ball_will_cross(
    cfg, angle_deg: float, x0: float
) -> None:
    """A ball at (x0, 0) heading to the player at speed 1.7: the target bin of most weight
    is the one nearest the crossing y (walls folded), or its neighbour when the crossing
    lies near the edge of two bins. (Steep balls are asked from nearer: a coarse chain
    forgets where in its bin the ball was at every step, and two wall bounces from afar
    blur its crossing over most of the line.)"""
    v = 1.7 * np.array([-math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    bins, q_target = plan_for(cfg, np.array([x0, 0.0, *v]))
    line = bins.x_edges[0]
    crossing = world.fold(v[1] * (line - x0) / v[0])
    best = int(np.argmax(q_target))
    nearest = int(np.argmin(np.abs(bins.paddle_y - np.clip(crossing, -0.6, 0.6))))
    assert abs(best - nearest) <= 1
    y_star = float(q_target @ bins.paddle_y)
    assert abs(y_star - crossing) < abs(crossing) or abs(crossing) < 0.15


def test_counts_save_and_load_and_refuse_a_foreign_grid(cfg, tmp_path) -> None:
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    uniform = np.full(bins.n_states, 1 / bins.n_states)
    counts.learn(np.eye(3)[m.HIT], uniform, np.eye(8)[2], None, 1)
    path = tmp_path / "counts.npz"
    counts.save(str(path))
    back = m.Counts.load(str(path), bins)
    assert np.array_equal(back.a, counts.a) and back.flat == counts.flat
    assert np.array_equal(back.b.toarray(), counts.b.toarray())
    other = small_bins(cfg, x_bins=4)
    with pytest.raises(ValueError, match="counts for grid"):
        m.Counts.load(str(path), other)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a level 4 counts file"):
        m.Counts.load(str(cut), bins)


def test_naive_counts_are_flat(cfg) -> None:
    naive = dataclasses.replace(cfg.intero, naive=True)
    bins = m.Bins.of(cfg.physics, naive)
    counts = m.Counts.initial(bins, cfg.physics, naive)
    assert np.allclose(counts.transitions().dense(), 1.0 / bins.n_states)
    assert np.allclose(counts.hit_mapping(), 1.0 / 3)
