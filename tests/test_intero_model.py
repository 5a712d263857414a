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


def test_the_mirror_of_a_state_holds_the_mirrored_ball(cfg) -> None:
    """Bins.mirror_states maps the state of (x, y, vx, vy) to the state of (x, -y, vx, -vy),
    and is its own inverse."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    rng = np.random.default_rng(3)
    x = rng.uniform(bins.x_edges[0], bins.x_edges[-1], 500)
    y = rng.uniform(-0.99, 0.99, 500) * bins.y_edges[-1]
    vx, vy = rng.normal(0.0, 2.0, (2, 500))
    mirror = bins.mirror_states()
    assert np.array_equal(mirror[bins.state_of(x, y, vx, vy)], bins.state_of(x, -y, vx, -vy))
    assert np.array_equal(mirror[mirror], np.arange(bins.n_states))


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
    """Hits and misses only where a ball arrives (the first x-bin, heading to the player);
    a paddle bin on the crossing's bin covers it (hit over miss), a far one does not, and
    the mapping depends on the crossing and the paddle only through their offset."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    A = m.hit_likelihood(bins)
    assert A.shape == (3, 2, bins.n_offsets)
    assert np.allclose(A.sum(axis=0), 1.0)
    assert A[m.NOTHING, 0].min() > 1 - 3 * m.OUTCOME_FLOOR  # not arriving: nothing happens
    centre = bins.n_paddle - 1  # offset 0
    assert A[m.HIT, 1, centre] > 10 * A[m.MISS, 1, centre]
    assert A[m.MISS, 1, 0] > 10 * A[m.HIT, 1, 0] and A[m.MISS, 1, -1] > 10 * A[m.HIT, 1, -1]
    # Symmetric: a crossing a bin above the paddle is hit as often as one a bin below.
    assert np.allclose(A[:, 1], A[:, 1, ::-1])


def test_the_hit_mapping_is_tied_by_the_offset_of_crossing_and_paddle(cfg) -> None:
    """Every (s, c, p) with the same arrival and offset c - p shares one Dirichlet, tied with
    the mirrored offset p - c: a contact learned at one crossing and paddle bin teaches
    every pair at that offset and its mirror (the paddle's face hits alike wherever along
    the line it stands, and alike above and below its centre), and nothing else."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    cells = bins.hit_cells()
    assert cells.max() + 1 == bins.n_hit_cells == 2 * (2 * bins.n_paddle - 1)
    s = int(bins.state_of(bins.x_edges[0] + 0.05, 0.1, -1.6, 0.3))
    assert bins.arrives(s)
    assert cells[s, 5, 3] == cells[s, 4, 2] == cells[s, 2, 0] != cells[s, 3, 3]
    before = counts.a.copy()
    one = np.eye(bins.n_paddle)
    counts.learn(np.eye(3)[m.MISS], np.eye(bins.n_states)[s], one[5], one[3], None, 1)
    changed = np.argwhere(counts.a != before)
    assert changed.tolist() == sorted([[m.MISS, cells[s, 5, 3]], [m.MISS, cells[s, 3, 5]]])
    step = (counts.a - before).reshape(3, 2, -1)
    assert np.allclose(step, step[:, :, ::-1])
    centre = cells[s, 4, 4]  # offset 0 is its own mirror: learned once
    before = counts.a.copy()
    counts.learn(np.eye(3)[m.HIT], np.eye(bins.n_states)[s], one[4], one[4], None, 1)
    assert np.argwhere(counts.a != before).tolist() == [[m.HIT, centre]]
    assert counts.a[m.HIT, centre] - before[m.HIT, centre] == pytest.approx(1.0)
    A = counts.hit_mapping(2)  # over the arrival clock: (3, 2 (H + 1), nc, np)
    assert A.shape == (3, 6, bins.n_crossing, bins.n_paddle)
    assert np.allclose(A[:, 1, 4, 2], A[:, 1, 7, 5]) and np.allclose(A[:, 3], A[:, 1])


def test_the_arrival_clock_has_the_ball_states_marginals(cfg) -> None:
    """The arrival clock's chain (model.arrival_clock) reaches step tau + 1 carrying the
    probability that the ball arrives during the step that began at tau, the coarse ball
    chain's B_s^tau q(s); and planning over it gives the G of a direct sum over the steps
    of a hit scored against the ball and crossing at a step's start and the paddle at its
    end, each policy's risk KL[q(o) || C] plus ambiguity E[H(A)] per step."""
    bins = small_bins(cfg, x_bins=4, y_bins=3, headings=8, paddle_bins=4, horizon=3)
    counts = m.Counts.initial(bins, cfg.physics, dataclasses.replace(cfg.intero, horizon=3))
    B_s = counts.transitions()
    q = m.discretise(bins, np.array([-0.3, 0.2, -1.5, 0.4]), np.eye(4) * 0.01)
    H = 3
    Bz, z = m.arrival_clock(bins, q, B_s, H), m.arrival_start(bins, q, H)
    arrive = bins.arrives(np.arange(bins.n_states))
    qs, q_arrive = q.copy(), []
    for tau in range(H):
        q_arrive.append(float(qs[arrive].sum()))
        z, qs = Bz[:, :, 0] @ z, B_s @ qs
        assert z.reshape(H + 1, 2).sum(axis=1) @ np.arange(H + 1) == pytest.approx(tau + 1)
        assert z[2 * (tau + 1) + 1] == pytest.approx(q_arrive[tau])
    q_c = m.discretise_crossing(bins, True, 0.1, 0.01)
    q_p = m.discretise_paddle(bins, 0.0, 1e-4)
    C = [m.preferences(cfg.intero.hit_nats, cfg.intero.miss_nats)]
    policies = m.hold_policies(bins.n_paddle, H)
    B_c, B_p = m.crossing_transitions(bins), m.paddle_transitions(bins, cfg.physics.paddle_speed)
    A = counts.hit_mapping(H)
    G_clock = dm.expected_free_energy(
        [A],
        [Bz, B_c, B_p],
        C,
        [m.arrival_start(bins, q, H), q_c, q_p],
        policies,
        A_factor_list=[[0, 1, 2]],
    )
    mean = counts.a / counts.a.sum(axis=0)  # (3, cells): p(o | tied cell)
    n_off = bins.n_offsets
    offsets = bins.offsets()
    G_direct = np.zeros(bins.n_paddle)
    for u in range(bins.n_paddle):
        c, p = q_c.copy(), q_p.copy()
        for tau in range(H):
            c, p = B_c[:, :, 0] @ c, B_p[:, :, u] @ p  # after the step's action
            joint = np.einsum("a,c,p->acp", [1 - q_arrive[tau], q_arrive[tau]], c, p)
            cells = np.arange(2)[:, None, None] * n_off + offsets[None]
            lik = mean[:, cells]  # (3, 2, nc, np)
            qo = np.einsum("oacp,acp->o", lik, joint)
            risk = float(qo @ (np.log(qo) - C[0]))
            ambiguity = float(-np.einsum("oacp,acp->", lik * np.log(lik), joint))
            G_direct[u] += risk + ambiguity
    assert np.allclose(G_clock, G_direct, rtol=1e-10, atol=1e-10)
    # The first action decides a ball about to arrive: targets differ already at one step.
    assert np.ptp(G_direct) > 0


def test_the_crossing_is_read_from_level_threes_prediction_by_bmr(cfg) -> None:
    """o_crossing: level 3's N(y_c, var) reduced against each crossing bin equals the
    brute-force integral of N(y; y_c, var) r_c(y) / p(y) over y, bin by bin; unknown: flat."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    y_c, var = 0.33, 0.05**2
    q = m.discretise_crossing(bins, True, y_c, var)
    edges = bins.crossing_edges
    centres, widths = 0.5 * (edges[:-1] + edges[1:]), np.diff(edges)
    y = np.linspace(-3.0, 3.0, 600_001)

    def normal(x, mu, v):
        return np.exp(-0.5 * (x - mu) ** 2 / v) / math.sqrt(2 * math.pi * v)

    ratio = normal(y, y_c, var) / normal(y, 0.0, m.PADDLE_PRIOR_SD**2)
    evidence = np.array(
        [
            np.trapezoid(ratio * normal(y, c, w**2 / 12), y)
            for c, w in zip(centres, widths, strict=True)
        ]
    )
    assert np.allclose(q, evidence / evidence.sum(), atol=1e-9)
    assert int(np.argmax(q)) == int(np.searchsorted(edges, y_c) - 1)
    assert np.allclose(m.discretise_crossing(bins, False, 0.0, 0.0), 1.0 / bins.n_crossing)


def test_the_crossing_holds_through_a_flight(cfg) -> None:
    """B_c keeps the crossing bin but for the chance eps = v dt / L of meeting a paddle
    line within the step."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    B = m.crossing_transitions(bins)[:, :, 0]
    eps = bins.speed * bins.dt / bins.line_gap
    assert np.allclose(B.sum(axis=0), 1.0)
    assert B[3, 3] == pytest.approx(1 - eps + eps / bins.n_crossing)


def plan_for(cfg, ball: np.ndarray, crossing: float) -> tuple[m.Bins, np.ndarray]:
    """q(target) for a sharp ball belief and its crossing known to 2 cm, the paddle at the
    centre, the rules' counts."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    H = cfg.intero.horizon
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    q_ball = m.discretise(bins, ball, np.eye(4) * 1e-4)
    q_c = m.discretise_crossing(bins, True, crossing, 0.02**2)
    q_paddle = m.discretise_paddle(bins, 0.0, 1e-6)
    B = [
        m.arrival_clock(bins, q_ball, counts.transitions(), H),
        m.crossing_transitions(bins),
        m.paddle_transitions(bins, cfg.physics.paddle_speed),
    ]
    G = dm.expected_free_energy(
        [counts.hit_mapping(H)],
        B,
        [m.preferences(cfg.intero.hit_nats, cfg.intero.miss_nats)],
        [m.arrival_start(bins, q_ball, H), q_c, q_paddle],
        m.hold_policies(bins.n_paddle, H),
        A_factor_list=[[0, 1, 2]],
    )
    return bins, dm.policy_posterior(G, cfg.intero.gamma)


@pytest.mark.parametrize(
    ("angle_deg", "x0"),
    [(-50.0, 0.2), (-20.0, 0.2), (10.0, 0.2), (35.0, 0.2), (-58.0, -0.6)],
)
def test_the_planner_commits_to_the_bin_of_the_crossing(cfg, angle_deg: float, x0: float) -> None:
    """A ball at (x0, 0) heading to the player at speed 1.7, its crossing known: the target
    bin of most weight covers the crossing (walls folded), and y* = sum_u q(u) y_u lies
    within a bin's spacing of it (clipped to the travel)."""
    v = 1.7 * np.array([-math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    bins = m.Bins.of(cfg.physics, cfg.intero)
    line = bins.x_edges[0]
    crossing = float(world.fold(v[1] * (line - x0) / v[0]))
    bins, q_target = plan_for(cfg, np.array([x0, 0.0, *v]), crossing)
    reach = world.PADDLE_HALF_LENGTH + world.BALL_RADIUS
    best = int(np.argmax(q_target))
    assert abs(bins.paddle_y[best] - crossing) < reach
    y_star = float(q_target @ bins.paddle_y)
    travel = np.clip(crossing, -world.PADDLE_HALF_Y, world.PADDLE_HALF_Y)
    assert abs(y_star - travel) < bins.paddle_width


def test_counts_save_and_load_and_refuse_a_foreign_grid(cfg, tmp_path) -> None:
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    uniform = np.full(bins.n_states, 1 / bins.n_states)
    counts.learn(np.eye(3)[m.HIT], uniform, np.eye(8)[4], np.eye(8)[2], None, 1)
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
    assert np.allclose(counts.hit_mapping(cfg.intero.horizon), 1.0 / 3)


def test_a_step_learns_the_transition_its_beliefs_are_sure_of_and_at_most_a_bounded_share(
    cfg,
) -> None:
    """A sharp pair of beliefs adds its count where the ball went; a lost ball's flat belief
    adds nothing; whatever the beliefs, a step writes at most 1 / LEARN_CUTOFF entries (a
    soft belief's outer product would fill all n^2 counts, and every step after would pay
    for them)."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    n = bins.n_states
    counts = m.Counts.initial(bins, cfg.physics, dataclasses.replace(cfg.intero, naive=True))
    sharp_from, sharp_to = np.eye(n)[10], 0.9 * np.eye(n)[11] + 0.1 * np.eye(n)[12]
    counts.learn(np.eye(3)[m.NOTHING], sharp_from, np.eye(8)[0], np.eye(8)[0], sharp_to, 1.0)
    assert counts.b[11, 10] == pytest.approx(0.9) and counts.b[12, 10] == pytest.approx(0.1)
    mirror = bins.mirror_states()  # and the mirrored flight, y -> -y, as often
    assert counts.b[mirror[11], mirror[10]] == pytest.approx(0.9)
    assert counts.b[mirror[12], mirror[10]] == pytest.approx(0.1)
    assert counts.b.nnz == 4
    flat = np.full(n, 1.0 / n)
    counts.learn(np.eye(3)[m.NOTHING], flat, np.eye(8)[0], np.eye(8)[0], flat, 1.0)
    assert counts.b.nnz == 4  # a lost ball teaches no transition
    rng = np.random.default_rng(0)
    for _ in range(20):  # soft beliefs of every breadth
        q1, q2 = (rng.dirichlet(np.full(n, rng.choice([0.01, 0.1, 1.0]))) for _ in range(2))
        before = counts.b.nnz
        counts.learn(np.eye(3)[m.NOTHING], q1, np.eye(8)[0], np.eye(8)[0], q2, 1.0)
        assert counts.b.nnz - before <= 2 / m.LEARN_CUTOFF


def test_the_first_action_decides_a_ball_about_to_meet_the_paddle(cfg) -> None:
    """A ball arriving within the coming step is met by the paddle where the step's action
    takes it: over one step, the target at the crossing scores a lower G than the travel's
    far end, and any target the paddle reaches the crossing under scores alike."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    H = 1
    s = int(bins.state_of(bins.x_edges[0] + 0.01, 0.0, -1.5, 0.0))
    assert bins.arrives(np.array([s]))[0]
    q_ball = np.eye(bins.n_states)[s]
    crossing, paddle = 4, 3  # the paddle one bin from the crossing: one step reaches it
    G = dm.expected_free_energy(
        [counts.hit_mapping(H)],
        [
            m.arrival_clock(bins, q_ball, counts.transitions(), H),
            m.crossing_transitions(bins),
            m.paddle_transitions(bins, cfg.physics.paddle_speed),
        ],
        [m.preferences(cfg.intero.hit_nats, cfg.intero.miss_nats)],
        [m.arrival_start(bins, q_ball, H), np.eye(bins.n_crossing)[crossing], np.eye(8)[paddle]],
        m.hold_policies(bins.n_paddle, H),
        A_factor_list=[[0, 1, 2]],
    )
    assert G[crossing] < G[0] - 0.5
    assert int(np.argmin(G)) in (crossing, crossing + 1)


def test_the_target_is_refined_within_the_crossing_bin(cfg) -> None:
    """crossing_within_bins: a sharp prediction's own bin puts the target on the crossing
    (its bin centre plus the residual is y_c), a broad one's residual is shrunk toward the
    bin's centre, none known gives zeros; every residual is the reduced posterior mean
    found by quadrature of N(y_c, var) r_c / p over y."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    y_c = 0.05 + bins.paddle_y[4]
    c = int(np.argmax(m.discretise_crossing(bins, True, y_c, 1e-6)))
    assert c == 4
    sharp = m.crossing_within_bins(bins, True, y_c, 1e-6)
    assert bins.paddle_y[c] + sharp[c] == pytest.approx(y_c, abs=1e-3)
    broad = m.crossing_within_bins(bins, True, y_c, 0.1**2)
    assert 0.0 < broad[c] < sharp[c]
    assert not m.crossing_within_bins(bins, False, y_c, 1e-6).any()
    edges = bins.crossing_edges
    centres, widths = 0.5 * (edges[:-1] + edges[1:]), np.diff(edges)
    y = np.linspace(-3.0, 3.0, 200_001)
    for k in (0, 3, 7):
        log_w = (
            -0.5 * (y - y_c) ** 2 / 0.1**2
            - 0.5 * (y - centres[k]) ** 2 / (widths[k] ** 2 / 12)
            + 0.5 * y**2 / m.PADDLE_PRIOR_SD**2
        )
        w = np.exp(log_w - log_w.max())
        assert bins.paddle_y[k] + broad[k] == pytest.approx((w @ y) / w.sum(), abs=1e-6)
