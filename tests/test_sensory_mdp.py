"""Level 2's saccade MDP: the structured EFE and update against dense brute force, the
choices it makes (sharp prior, flat prior, after a negative finding), and its priors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from services.sensory.mdp import (
    BACKGROUND,
    BALL,
    BESIDE_PADDLE_TOLD,
    BLOCK_CELLS,
    N_ACUITY,
    N_CLASSES,
    OPPONENT,
    OUTCOME_ROWS_KEPT,
    PLAYER,
    SaccadeModel,
    acuity_confusion,
    box_cell_prior,
    choose,
    confusion_rows,
    diffuse,
    entropy,
    gaussian_cell_prior,
    paddle_classes,
)
from shared import geometry as geo
from shared import world
from shared.config import load_config


def synthetic_confusion() -> np.ndarray:
    """Counts shaped like the measured ones (aifpong vision test-models): a fine sample
    judged against its level-3 cell often misses a ball elsewhere in the cell (h = 1, 2),
    h = 3 sees it well, coarse samples see it in their wide block a little less surely."""
    ball_recall = [0.70, 0.75, 0.98, 0.96, 0.95]
    counts = np.zeros((N_ACUITY, N_CLASSES, N_CLASSES))
    for h, recall in enumerate(ball_recall):
        counts[h] = np.diag([9900.0, 0.0, 9800.0, 9800.0])
        counts[h, 0, 1] = 5.0  # a rare false ball on background
        counts[h, 1] = [1000 * (1 - recall), 1000 * recall, 0.0, 0.0]
        counts[h, 2, 0] = counts[h, 3, 0] = 200.0
    return counts


def model(rows: int = 16, cols: int = 32, ball_nats: float = 3.0) -> SaccadeModel:
    return SaccadeModel.preferring_ball(
        confusion_rows(synthetic_confusion()), ball_nats, rows=rows, cols=cols
    )


def dense_what(m: SaccadeModel, background: np.ndarray) -> np.ndarray:
    """The dense A[what, B, L, h] the structured code must never build (small grids only)."""
    n = m.n_cells
    A = np.empty((N_CLASSES, n, n, N_ACUITY))
    for h in range(1, N_ACUITY + 1):
        for L in range(n):
            for B in range(n):
                c = background[h - 1, L]
                if not m.in_block(B, L, h):
                    A[:, B, L, h - 1] = m.R[h - 1, c]
                    continue
                # The ball beside a paddle is told apart in a share s of samples.
                s = BESIDE_PADDLE_TOLD[c, h - 1]
                A[:, B, L, h - 1] = s * m.R[h - 1, BALL] + (1 - s) * m.R[h - 1, c]
    return A


def random_problem(seed: int):
    rng = np.random.default_rng(seed)
    m = model(rows=4, cols=8)
    q = rng.dirichlet(np.full(m.n_cells, 0.3))
    draw = rng.random((N_ACUITY, m.n_cells))
    background = np.where(draw < 0.2, PLAYER, np.where(draw < 0.35, OPPONENT, 0))
    return m, q, background, dense_what(m, background)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expected_free_energy_by_blocks_equals_dense_brute_force(seed: int) -> None:
    """On a 4 x 8 grid, for every (L, h): G = KL[q(o) || C] + sum_B q(B) H[A[:, B, L, h]]
    from the dense A, against the block-mass evaluation, to 1e-12."""
    m, q, background, A = random_problem(seed)
    got = m.expected_free_energy(q, background)
    want = np.empty_like(got)
    for h in range(N_ACUITY):
        for L in range(m.n_cells):
            a = A[:, :, L, h]
            qo = a @ q
            risk = float(qo @ (np.log(qo) - m.ln_C))
            ambiguity = float(q @ entropy(a.T))
            want[h, L] = risk + ambiguity
    assert got.shape == (N_ACUITY, m.n_cells)
    assert np.abs(got - want).max() < 1e-12


def test_the_kept_outcome_rows_change_no_g() -> None:
    """G from a model that keeps each background's outcome rows equals a fresh model's,
    over more backgrounds than it keeps, met again after eviction and with None (no
    paddles); what it keeps cannot be written, and a replaced model keeps its own."""
    import dataclasses

    kept = model(rows=4, cols=8)
    problems = [random_problem(seed) for seed in range(OUTCOME_ROWS_KEPT + 2)]
    for _, q, background, _ in [*problems, *problems[:3]]:
        for bg in (background, None):
            fresh = model(rows=4, cols=8)
            got, want = kept.expected_free_energy(q, bg), fresh.expected_free_energy(q, bg)
            assert np.array_equal(got, want)
    assert len(kept._outcomes) == OUTCOME_ROWS_KEPT
    inside, *_ = next(iter(kept._outcomes.values()))
    with pytest.raises(ValueError):
        inside[0, 0, 0] = 0.5
    assert dataclasses.replace(kept, ln_C=kept.ln_C.copy())._outcomes == {}


@pytest.mark.parametrize("seed", [0, 1])
def test_landing_scales_the_information_and_keeps_the_preference(seed: int) -> None:
    """With p_land (5, n): G = -p_land I - E_q(o)[ln C], I = H[q(o)] - sum_B q(B)
    H[A[:, B, L, h]], from the dense A, to 1e-12; p_land = 1 everywhere is the plain G."""
    m, q, background, A = random_problem(seed)
    p_land = np.random.default_rng(seed + 10).random((N_ACUITY, m.n_cells))
    got = m.expected_free_energy(q, background, p_land)
    want = np.empty_like(got)
    for h in range(N_ACUITY):
        for L in range(m.n_cells):
            a = A[:, :, L, h]
            qo = a @ q
            information = float(entropy(qo) - q @ entropy(a.T))
            want[h, L] = -p_land[h, L] * information - float(qo @ m.ln_C)
    assert np.abs(got - want).max() < 1e-12
    plain = m.expected_free_energy(q, background)
    assert np.abs(m.expected_free_energy(q, background, np.ones_like(p_land)) - plain).max() < 1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_the_place_information_is_a_second_epistemic_term(seed: int) -> None:
    """With place (5,): G = the G without it - p_land m I_h, m the block's mass, to 1e-12;
    place = 0 is the plain G."""
    m, q, background, _ = random_problem(seed)
    rng = np.random.default_rng(seed + 20)
    p_land = rng.random((N_ACUITY, m.n_cells))
    place = rng.random(N_ACUITY) * 3.0
    masses = m.block_masses(q)
    for land in (None, p_land):
        plain = m.expected_free_energy(q, background, land)
        got = m.expected_free_energy(q, background, land, place)
        weight = masses if land is None else land * masses
        assert np.abs(got - (plain - weight * place[:, None])).max() < 1e-12
        zero = m.expected_free_energy(q, background, land, np.zeros(N_ACUITY))
        assert np.abs(zero - plain).max() < 1e-12


def test_a_flat_prior_is_searched_within_the_eye_s_reach() -> None:
    """A flat q(B), the eye near the table's lower right corner (0.9, -0.6): the plain G,
    the same for every block of an acuity, takes the grid's first block (the upper left
    corner), out of reach within a 40 ms fixation (p_land < 0.5); weighed by p_land from
    where the eye is, the look chosen is one it can reach (p_land > 0.5)."""
    from services.sensory.core import saccade_targets
    from services.sensory.oculomotor import landing_probability, landing_time

    m = model()
    q = np.full(m.n_cells, 1.0 / m.n_cells)
    eye = np.array([0.9, -0.6])
    targets, half = saccade_targets(m)
    p_land = landing_probability(landing_time(eye, targets, half, 20.0, 150.0), 0.04, 0.004)
    L, h = choose(m.expected_free_energy(q))
    assert p_land[h - 1, L] < 0.5
    L, h = choose(m.expected_free_energy(q, p_land=p_land))
    assert p_land[h - 1, L] > 0.5 and h == 5
    assert np.mean(p_land[4] > 0.5) < 0.5  # most of the table is out of reach


def test_block_centres_are_the_means_of_their_cells() -> None:
    m = model()
    cells = geo.grid_centres_norm(3)
    centres = m.block_centres(cells)
    for h, L in [(1, 0), (3, 37), (4, 5 * 32 + 9), (5, 511), (5, 7 * 32 + 21)]:
        inside = [B for B in range(m.n_cells) if m.in_block(B, L, h)]
        assert centres[h - 1, L] == pytest.approx(cells[inside].mean(axis=0))


@pytest.mark.parametrize("seed", [0, 1])
def test_update_is_exact_bayes_on_the_dense_likelihood(seed: int) -> None:
    """q(B) r . A against the dense A, with the paddle outcomes' rows set to 1 for every B
    (a paddle seen says nothing of the ball)."""
    m, q, background, A = random_problem(seed)
    A = A.copy()
    A[[PLAYER, OPPONENT]] = 1.0
    rng = np.random.default_rng(seed + 10)
    for L, h in [(5, 1), (12, 3), (9, 4), (30, 5)]:
        r = rng.dirichlet(np.ones(N_CLASSES))
        want = q * (r @ A[:, :, L, h - 1])
        want /= want.sum()
        assert np.abs(m.update(q, L, h, r, background) - want).max() < 1e-14


@pytest.mark.parametrize("seed", [0, 1])
def test_reweighing_by_the_outcome_ratio_is_the_update(seed: int) -> None:
    """q(B) (ratio in the block, 1 outside), normalised, is the exact update for the ratio
    of the soft outcome's likelihoods; a finding with no usable ratio keeps the prior."""
    m, q, background, _ = random_problem(seed)
    rng = np.random.default_rng(seed + 20)
    for L, h in [(5, 1), (12, 3), (9, 4), (30, 5)]:
        r = rng.dirichlet(np.ones(N_CLASSES))
        ratio = m.likelihood_ratio(L, h, r, background)
        want = m.update(q, L, h, r, background)
        assert np.abs(m.reweigh(q, L, h, ratio) - want).max() < 1e-14
        block = m.block_mask(L, h)
        cut = m.reweigh(q, L, h, 0.2)
        # The block's odds against the rest scaled by exactly the ratio.
        before = q[block].sum() / q[~block].sum()
        assert cut[block].sum() / cut[~block].sum() == pytest.approx(0.2 * before, rel=1e-12)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        assert np.array_equal(m.reweigh(q, 5, 1, bad), q)


def test_a_paddle_seen_says_nothing_of_the_ball_and_an_empty_look_that_it_is_not_there() -> None:
    m = model(rows=4, cols=8)
    for h in range(1, N_ACUITY + 1):
        assert m.likelihood_ratio(9, h, np.array([0.0, 0.0, 0.0, 1.0])) == pytest.approx(1.0)
        # Background seen: 1 - recall (0.70 at h = 1 here, 0.98 at h = 3) of a ball there.
        assert m.likelihood_ratio(9, h, np.array([1.0, 0.0, 0.0, 0.0])) < 0.31
        assert m.likelihood_ratio(9, h, np.array([0.0, 1.0, 0.0, 0.0])) > 5.0


def test_blocks_are_the_aligned_cells_under_the_eye() -> None:
    m = model()
    L = 3 * 32 + 5  # row 3, col 5
    assert m.in_block(L, L, 1) and not m.in_block(L + 1, L, 3)
    assert m.in_block(2 * 32 + 4, L, 4)  # rows 2-3, cols 4-5: the level-4 cell
    assert not m.in_block(3 * 32 + 6, L, 4)
    assert m.in_block(4, L, 5) and m.in_block(3 * 32 + 7, L, 5) and not m.in_block(8, L, 5)
    masses = m.block_masses(np.full(m.n_cells, 1.0 / m.n_cells))
    for h, size in enumerate(BLOCK_CELLS):
        assert masses[h] == pytest.approx(np.full(m.n_cells, size**2 / m.n_cells))


# --- what it chooses ---------------------------------------------------------------------------


def test_a_sharp_prior_is_looked_at_with_a_fine_acuity() -> None:
    """q(B) nearly certain of one cell: the saccade goes to that cell at acuity <= 3."""
    m = model()
    ball = 7 * 32 + 20
    q = np.full(m.n_cells, 1e-4 / m.n_cells)
    q[ball] += 1 - 1e-4
    L, h = choose(m.expected_free_energy(q))
    assert ball == L and h <= 3


def test_a_flat_prior_is_looked_at_with_the_coarsest_acuity_first() -> None:
    m = model()
    q = np.full(m.n_cells, 1.0 / m.n_cells)
    _, h = choose(m.expected_free_energy(q))
    assert h == 5


def test_after_a_negative_finding_the_same_block_is_not_looked_at_again_soon() -> None:
    """Ball spread over an 8 x 8 region (four level-5 blocks); three fixations that all
    see background: none returns to a block already searched at the same acuity, and each
    one at least halves its block's mass."""
    m = model()
    q = np.full(m.n_cells, 1e-6)
    rows, cols = np.divmod(np.arange(m.n_cells), 32)
    region = (rows >= 4) & (rows < 12) & (cols >= 8) & (cols < 16)
    q[region] = 1.0
    q /= q.sum()
    seen_background = np.array([1.0, 0.0, 0.0, 0.0])
    searched: list[tuple[int, int]] = []
    for _ in range(3):
        L, h = choose(m.expected_free_energy(q))
        for L0, h0 in searched:
            assert not (m.in_block(L, L0, h0) and h0 == h), (L, h, searched)
        before = m.block_masses(q)[h - 1, L]
        q = m.update(q, L, h, seen_background)
        assert m.block_masses(q)[h - 1, L] < 0.5 * before
        searched.append((L, h))


def test_sampled_choice_follows_the_policy_posterior() -> None:
    G = np.array([[0.0, 1.0], [2.0, 3.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0]])
    rng = np.random.default_rng(0)
    picks = [choose(G, alpha=1.0, rng=rng) for _ in range(4000)]
    share = np.mean([p == (0, 1) for p in picks])
    p = np.exp(-G.ravel())
    assert share == pytest.approx(p[0] / p.sum(), abs=0.03)


# --- priors ---------------------------------------------------------------------------------------


def test_gaussian_cell_prior_integrates_the_gaussian_over_each_cell() -> None:
    """Diagonal covariance: each cell's mass equals the product of 1-D normal CDF
    differences (exact here); a correlated one matches a fine midpoint rule to 2e-3."""
    x_edges, y_edges = np.linspace(-1.5, 1.5, 33), np.linspace(-0.75, 0.75, 17)
    mean, sd = np.array([0.31, -0.12]), np.array([0.08, 0.05])
    got = gaussian_cell_prior(mean, np.diag(sd**2), x_edges, y_edges, floor=0.0)
    px = np.diff(norm.cdf(x_edges, mean[0], sd[0]))
    py = np.diff(norm.cdf(y_edges, mean[1], sd[1]))
    want = np.outer(py, px).ravel()
    want /= want.sum()
    assert got.sum() == pytest.approx(1.0)
    assert np.abs(got - want).max() < 1e-12
    cov = np.array([[0.08**2, 0.7 * 0.08 * 0.05], [0.7 * 0.08 * 0.05, 0.05**2]])
    fine = midpoint_cells(mean, cov, x_edges, y_edges, sub=40)
    assert np.abs(gaussian_cell_prior(mean, cov, x_edges, y_edges, floor=0.0) - fine).max() < 2e-3


def midpoint_cells(mean, cov, x_edges, y_edges, sub):
    """The reference: the density at sub x sub points per cell, summed and normalised."""
    xs = (x_edges[:-1, None] + np.diff(x_edges)[:, None] * (np.arange(sub) + 0.5) / sub).ravel()
    ys = (y_edges[:-1, None] + np.diff(y_edges)[:, None] * (np.arange(sub) + 0.5) / sub).ravel()
    X, Y = np.meshgrid(xs, ys)
    d = np.stack([X - mean[0], Y - mean[1]], axis=-1)
    dens = np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d))
    cells = dens.reshape(len(y_edges) - 1, sub, len(x_edges) - 1, sub).sum(axis=(1, 3)).ravel()
    return cells / cells.sum()


def test_a_prediction_off_the_table_leaves_the_floor() -> None:
    """A Gaussian 10 m off the table has no mass on the grid: the prior is the uniform
    floor, not the Gaussian's tail piled up on the nearest column."""
    x_edges, y_edges = geo.grid_edges_world(3)
    p = gaussian_cell_prior(np.array([10.0, 0.0]), np.eye(2) * 1e-3, x_edges, y_edges, 1e-4)
    assert p == pytest.approx(np.full(512, 1 / 512))


def test_box_cell_prior_is_the_uniform_over_the_play_area_integrated_over_the_cells() -> None:
    """Each cell's mass is its area inside the box over the box's area (the brute force: a
    fine grid of points), a cell partly outside holds its share, the floor mixes in, and
    the grid's image-order rows (y decreasing) are honoured."""
    x_edges, y_edges = geo.grid_edges_world(3)
    lo, hi = world.play_area(load_config().physics)
    p = box_cell_prior(lo, hi, x_edges, y_edges, floor=0.0)
    xs = np.linspace(-1.5, 1.5, 3201)[:-1] + 1.5 / 3200
    ys = np.linspace(0.75, -0.75, 1601)[:-1] - 0.75 / 1600
    points = np.stack(np.meshgrid(xs, ys), axis=-1)
    inside = np.all((points >= lo) & (points <= hi), axis=-1)
    want = inside.reshape(16, 100, 32, 100).sum(axis=(1, 3)).ravel()
    assert p.sum() == pytest.approx(1.0)
    assert np.abs(p - want / want.sum()).max() < 2e-5
    # The first column (x from -1.5 to -1.406 m) lies partly behind the goal line.
    grid = p.reshape(16, 32)
    share = (x_edges[1] + load_config().physics.goal_x) / (x_edges[1] - x_edges[0])
    assert grid[:, 0] / grid[:, 5] == pytest.approx(np.full(16, share))
    floored = box_cell_prior(lo, hi, x_edges, y_edges, floor=1e-4)
    assert floored == pytest.approx((1 - 1e-4) * p + 1e-4 / 512, rel=1e-12, abs=1e-15)


def test_diffusion_keeps_the_mass_and_spreads_it() -> None:
    q = np.zeros(16 * 32)
    q[5 * 32 + 10] = 1.0
    out = diffuse(q, 16, 32, stay=0.6, floor=0.0)
    assert out.sum() == pytest.approx(1.0)
    assert out[5 * 32 + 10] == pytest.approx(0.6)
    # Every one of the 8 neighbours, diagonals too (a ball crosses diagonally as often).
    for dr, dc in [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]:
        assert out[(5 + dr) * 32 + 10 + dc] == pytest.approx(0.05)
    assert out[7 * 32 + 10] == 0.0


def test_acuity_confusion_takes_the_level_three_cell_for_fine_samples() -> None:
    c = np.zeros((5, 5, 4, 4))
    for h in range(5):
        for j in range(5):
            c[h, j] = 10 * h + j
    got = acuity_confusion(c)
    assert [got[h, 0, 0] for h in range(5)] == [2.0, 12.0, 22.0, 33.0, 44.0]
    with pytest.raises(ValueError, match="expected"):
        acuity_confusion(np.zeros((5, 4, 4)))


def test_paddle_classes_mark_the_blocks_a_paddle_overlaps() -> None:
    """The player paddle at x = -1.3 spans columns 1-2 of the level-3 grid (x in
    [-1.32, -1.28]): rows around its y at acuity 1, their level-5 block at acuity 5."""
    m = model()
    x_edges, y_edges = geo.grid_edges_world(3)
    paddle = (PLAYER, -1.3, 0.0, world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH)
    opponent = (OPPONENT, 1.3, 0.5, world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH)
    classes = paddle_classes(m, x_edges, y_edges, [paddle, opponent])
    fine = classes[0].reshape(16, 32)
    assert set(np.flatnonzero(fine[:, 1] == PLAYER)) == set(range(6, 10))  # y in [-0.15, 0.15]
    assert (fine[:, 1:3] == PLAYER).sum() == 8 and (fine[:, 0] == BACKGROUND).all()
    assert (fine[:, 3:29] == BACKGROUND).all()
    coarse = classes[4].reshape(16, 32)
    assert (coarse[4:12, 0:4] == PLAYER).all() and (coarse[:, 4:28] == BACKGROUND).all()
    assert (fine[:, 29:31] == OPPONENT).sum() > 0


def moments(q, x_edges, y_edges):
    """q(B) moment-matched: mean and cov over the cell centres plus the uniform spread of
    a position within a cell (w^2 / 12 per axis)."""
    cx, cy = (x_edges[:-1] + x_edges[1:]) / 2, (y_edges[:-1] + y_edges[1:]) / 2
    grid = q.reshape(len(cy), len(cx))
    X, Y = np.meshgrid(cx, cy)
    mean = np.array([np.sum(grid * X), np.sum(grid * Y)])
    d = np.stack([(X - mean[0]).ravel(), (Y - mean[1]).ravel()])
    w = np.array([np.diff(x_edges)[0] ** 2, np.diff(y_edges)[0] ** 2]) / 12
    return mean, (d * grid.ravel()) @ d.T + np.diag(w)


def test_moments_of_a_cell_prior_recover_the_gaussian() -> None:
    """A Gaussian well inside the field, integrated over the cells and moment-matched back:
    the mean within 1 mm; the covariance is the Gaussian's plus w^2 / 6 per axis (w the cell
    side: grouping into cells adds w^2 / 12, Sheppard's correction, and the uniform
    position within a cell adds another w^2 / 12), to 2 %."""
    x_edges, y_edges = geo.grid_edges_world(3)
    mean = np.array([0.4, -0.2])
    cov = np.array([[0.02, 0.006], [0.006, 0.01]])
    q = gaussian_cell_prior(mean, cov, x_edges, y_edges, floor=0.0)
    got_mean, got_cov = moments(q, x_edges, y_edges)
    assert np.abs(got_mean - mean).max() < 1e-3
    w = np.diff(x_edges)[0]
    want = cov + np.eye(2) * w**2 / 6
    assert np.abs(got_cov - want).max() < 0.02 * np.abs(want).max()
