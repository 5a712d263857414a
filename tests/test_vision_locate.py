"""shared.vision.locate against pywt and real EGL renders: where the ball lies under a sample.

The kernels and the disk coverage are checked against their definitions (pywt's own
transform, the disk's area); the locator itself against frames rendered by
shared.vision.render, with the eye where the oculomotor loop would put it (the centre of the
ball's level-max(h, 3) cell) and the flat prior over that cell's pixel block. Figures are
printed (run with -s to see them).
"""

from __future__ import annotations

from collections.abc import Iterator

import mujoco
import numpy as np
import pytest
import pywt

from shared import geometry as geo
from shared import world
from shared.config import load_config
from shared.vision import wavelets
from shared.vision.locate import (
    BALL_RADIUS_PX,
    PADDLE_STEP_PX,
    BallLocator,
    PaddleLine,
    correlate_full,
    coverage,
    detail_kernels,
)
from shared.vision.render import FrameRenderer
from shared.vision.wavelets import MODE, WAVELET

CFG = load_config()


@pytest.mark.parametrize(("size", "patch"), [(2, 9), (8, 9), (32, 9), (4, 3), (1, 1)])
def test_correlate_full_is_scipys(size: int, patch: int) -> None:
    """The locator's tables' correlation against scipy.signal.correlate2d's 'full' one."""
    from scipy.signal import correlate2d

    rng = np.random.default_rng(size * patch)
    K, a = rng.normal(size=(size, size)), rng.random((patch, patch + 1))
    want = correlate2d(K, a, mode="full")
    got = correlate_full(K, a)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)


PLAYER_X = CFG.physics.player_x
OPPONENT_X = CFG.physics.opponent_x
PADDLE_HALF = (world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH)
PLAYER_CONTRAST = world.Grey().player - world.Grey().table
FAR_BALL = (0.9, 0.6)  # a ball well away from the player's paddle
WIDEN_PX = 3.0  # the prior box: the cell's pixel block widened by this on every side
N_BALLS = 40
# RMSE bounds per axis (m) by acuity; measured about 0.26 cm (h <= 3), 1.5 cm, 4.8 cm.
RMSE_BOUND = {1: 0.01, 2: 0.01, 3: 0.01, 4: 0.03, 5: 0.07}
NEES_MEDIAN = (0.1, 6.0)  # a 2-D NEES has median ~1.4 when the covariance is right


Scene = tuple[mujoco.MjModel, mujoco.MjData, world.Layout, FrameRenderer]


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    """Model, data, layout and renderer; used in the test thread only (EGL)."""
    model = mujoco.MjModel.from_xml_string(world.mjcf(CFG.physics, CFG.opponent))
    data = mujoco.MjData(model)
    renderer = FrameRenderer(model)
    yield model, data, world.Layout.of(model), renderer
    renderer.close()


@pytest.fixture(scope="module")
def locator() -> BallLocator:
    return BallLocator.build()


def render(
    scene: Scene, ball: tuple[float, float], player_y: float = 0.0, opponent_y: float = 0.0
) -> wavelets.HaarPyramid:
    """The Haar pyramid of the world rendered with the ball and paddles at these places."""
    model, data, layout, renderer = scene
    world.set_pose(
        model,
        data,
        layout,
        PLAYER_X,
        np.array([ball[0], ball[1], 0.0, 0.0]),
        np.array([PLAYER_X, player_y, 0.0, 0.0]),
        np.array([OPPONENT_X, opponent_y, 0.0, 0.0]),
    )
    return wavelets.pyramid(renderer.grey(data))


def sample_on_ball(
    pyr: wavelets.HaarPyramid, x: float, y: float, h: int
) -> tuple[np.ndarray, np.ndarray, tuple[float, float], tuple[float, float]]:
    """(cells, coeffs, box_rows, box_cols): the acuity-h sample with the eye at the centre of
    the ball's level-max(h, 3) cell, and that cell's pixel block widened by WIDEN_PX."""
    k = max(h, 3)
    row, col = (int(v) for v in geo.world_to_cell(x, y, k))
    nx, ny = geo.cell_centre_norm(geo.Cell(k, row, col))
    cells, coeffs = wavelets.foveal_sample(pyr, float(nx), float(ny), h)
    size = 1 << k
    box_r = (row * size - WIDEN_PX, (row + 1) * size + WIDEN_PX)
    box_c = (col * size - WIDEN_PX, (col + 1) * size + WIDEN_PX)
    return cells, coeffs, box_r, box_c


def spans(block: tuple[slice, slice]) -> tuple[tuple[int, int], tuple[int, int]]:
    """A pixel block's (start, stop) rows and columns."""
    r, c = block
    return (r.start, r.stop), (c.start, c.stop)


# --- kernels and coverage, pure --------------------------------------------------------


@pytest.mark.parametrize("k", range(1, geo.N_LEVELS + 1))
def test_detail_kernels_agree_with_pywt(k: int) -> None:
    """sum(K_k * block) is pywt's level-k (H, V, D) of cell (0, 0), to rounding (1e-12)."""
    img = np.random.default_rng(k).uniform(size=(32, 32))
    details = pywt.wavedec2(img, WAVELET, mode=MODE, level=k)[1]  # level k, coarsest first
    want = np.array([d[0, 0] for d in details])
    size = 1 << k
    K = detail_kernels(k)
    assert K.shape == (3, size, size)
    got = np.tensordot(K, img[:size, :size], axes=([1, 2], [0, 1]))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("phase", [(0.0, 0.0), (0.5, 0.5)])
def test_coverage_sums_to_the_disk_area(phase: tuple[float, float]) -> None:
    """The pixel fractions add up to pi r^2 within 1 % (16 x 16 supersampling), each in
    [0, 1], and the disk lies wholly inside the patch."""
    a = coverage(phase)
    area = np.pi * BALL_RADIUS_PX**2
    print(f"\ncoverage phase {phase}: sum {a.sum():.3f} px^2 vs pi r^2 {area:.3f}")
    assert abs(a.sum() - area) < 0.01 * area
    assert a.min() >= 0.0 and a.max() <= 1.0
    assert a[0].sum() == a[-1].sum() == a[:, 0].sum() == a[:, -1].sum() == 0.0


# --- the ball on real renders ----------------------------------------------------------


def test_locate_on_renders_is_accurate_and_calibrated(scene: Scene, locator: BallLocator) -> None:
    """RMSE per axis over 40 random balls below 1 cm for h <= 3, 3 cm at h = 4 and 7 cm at
    h = 5 (measured about 0.26, 1.5 and 4.8 cm); the median NEES e' C^-1 e in [0.1, 6], so
    the covariance is neither far too tight nor far too loose at any acuity."""
    rng = np.random.default_rng(0)
    errs: dict[int, list[np.ndarray]] = {h: [] for h in range(1, 6)}
    nees: dict[int, list[float]] = {h: [] for h in range(1, 6)}
    for _ in range(N_BALLS):
        x, y = rng.uniform(-1.1, 1.1), rng.uniform(-0.7, 0.7)
        # Paddles on the far side in y, so they never share a cell with the ball.
        far = -0.45 if y >= 0 else 0.45
        pyr = render(scene, (x, y), far, far)
        for h in range(1, 6):
            mean, cov = locator.locate(*sample_on_ball(pyr, x, y, h))
            e = mean - np.array([x, y])
            errs[h].append(e)
            nees[h].append(float(e @ np.linalg.solve(cov, e)))
    print()
    for h in range(1, 6):
        rmse = np.sqrt(np.mean(np.square(errs[h]), axis=0))
        med = float(np.median(nees[h]))
        print(f"h={h}: RMSE x {100 * rmse[0]:.2f} cm, y {100 * rmse[1]:.2f} cm, NEES med {med:.2f}")
        assert rmse.max() < RMSE_BOUND[h], (h, rmse)
        assert NEES_MEDIAN[0] < med < NEES_MEDIAN[1], (h, med)


# --- the player's paddle as a known rectangle ------------------------------------------


PADDLE_YS = [0.0, 0.123, -0.31]
# rectangle() vs the render, absolute per coefficient (coefficients up to 1.35): both fill
# the pixels whose centres the paddle covers (the renderer does not multisample), so what is
# left is the renderer's own rounding.
RECT_TOL = 0.01
RASTER_TOL = 0.01  # the same rectangle rasterised here by pixel centres vs the render


def edge_eyes(paddle_y: float) -> list[tuple[float, float]]:
    """World eye points on the player's paddle outline: front face, back face, far end."""
    front = PLAYER_X + world.PADDLE_HALF_THICKNESS
    back = PLAYER_X - world.PADDLE_HALF_THICKNESS
    end = paddle_y + world.PADDLE_HALF_LENGTH
    return [(front, paddle_y + 0.05), (back, paddle_y - 0.07), (PLAYER_X, end), (front, end)]


@pytest.mark.parametrize("paddle_y", PADDLE_YS)
def test_rectangle_predicts_the_rendered_paddle(
    scene: Scene, locator: BallLocator, paddle_y: float
) -> None:
    """At acuity 1 with the eye on the paddle's outline, rectangle() gives the rendered
    triplets within RECT_TOL = 0.01, as does the rectangle rasterised here by pixel centres
    and put through pywt (the reference: the renderer fills pixels by their centres)."""
    pyr = render(scene, FAR_BALL, paddle_y)
    r_lo, c_lo = geo.world_to_pixel(PLAYER_X - PADDLE_HALF[0], paddle_y + PADDLE_HALF[1])
    r_hi, c_hi = geo.world_to_pixel(PLAYER_X + PADDLE_HALF[0], paddle_y - PADDLE_HALF[1])
    centres_r = np.arange(geo.IMAGE_HEIGHT) + 0.5
    centres_c = np.arange(geo.IMAGE_WIDTH) + 0.5
    raster = np.outer(
        (centres_r >= r_lo) & (centres_r < r_hi), (centres_c >= c_lo) & (centres_c < c_hi)
    )
    raster_pyr = wavelets.pyramid(PLAYER_CONTRAST * raster.astype(float))
    worst = worst_raster = 0.0
    for ex, ey in edge_eyes(paddle_y):
        nx, ny = geo.world_to_norm(ex, ey)
        cells, coeffs = wavelets.foveal_sample(pyr, float(nx), float(ny), 1)
        predicted = locator.rectangle(cells, (PLAYER_X, paddle_y), PADDLE_HALF, PLAYER_CONTRAST)
        assert np.abs(coeffs).max() > 0.3  # the outline really is in the sample
        worst = max(worst, float(np.abs(predicted - coeffs).max()))
        _, raster_coeffs = wavelets.foveal_sample(raster_pyr, float(nx), float(ny), 1)
        worst_raster = max(worst_raster, float(np.abs(raster_coeffs - coeffs).max()))
    print(f"\npaddle y {paddle_y}: rectangle() max |err| {worst:.3f}, raster {worst_raster:.4f}")
    assert worst < RECT_TOL
    assert worst_raster < RASTER_TOL


@pytest.mark.parametrize(
    "paddle_y, ball_y", [(0.0, 0.03), (0.2, 0.1), (-0.3, -0.25), (0.1, 0.2), (0.0, -0.12)]
)
def test_locating_against_the_paddle_helps(
    scene: Scene, locator: BallLocator, paddle_y: float, ball_y: float
) -> None:
    """A ball just in front of the paddle face (x = player_x + 0.07), h = 3 on its cell: the
    paddle's triplets bias the disk fit by about 3 cm; taking rectangle() off first brings
    the error below 1.5 cm (measured 0.1 to 0.7 cm) and below the error without it."""
    x, y = PLAYER_X + 0.07, ball_y
    pyr = render(scene, (x, y), paddle_y)
    cells, coeffs, box_r, box_c = sample_on_ball(pyr, x, y, 3)
    others = locator.rectangle(cells, (PLAYER_X, paddle_y), PADDLE_HALF, PLAYER_CONTRAST)
    assert np.abs(others).max() > 0.1  # the paddle does share the sample's cells
    truth = np.array([x, y])
    plain = float(np.linalg.norm(locator.locate(cells, coeffs, box_r, box_c)[0] - truth))
    against = float(
        np.linalg.norm(locator.locate(cells, coeffs, box_r, box_c, others=others)[0] - truth)
    )
    print(f"\npaddle y {paddle_y}, ball y {ball_y}: error {plain:.4f} m -> {against:.4f} m")
    assert against < 0.015
    assert against < plain


# --- the opponent's paddle, place unknown, fitted beside the ball -----------------------

OPPONENT_CONTRAST = world.Grey().opponent - world.Grey().table
OPPONENT_LINE = PaddleLine(OPPONENT_X, PADDLE_HALF, OPPONENT_CONTRAST, world.PADDLE_HALF_Y)


def test_rectangles_at_many_places_are_rectangle_at_each(locator: BallLocator) -> None:
    cells = geo.foveal_cell_array(*geo.world_to_norm(OPPONENT_X - 0.03, 0.1), 1)
    ys = np.array([-0.2, 0.0, 0.05, 0.11, 0.3])
    batch = locator.rectangles(cells, OPPONENT_X, ys, PADDLE_HALF, OPPONENT_CONTRAST)
    for y, got in zip(ys, batch, strict=True):
        want = locator.rectangle(cells, (OPPONENT_X, y), PADDLE_HALF, OPPONENT_CONTRAST)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.abs(batch).max() > 0.1  # some of these places do touch the sample


def test_paddle_hypotheses_touch_the_sample_and_share_a_flat_prior(locator: BallLocator) -> None:
    """Every hypothesis but the last (elsewhere, R = 0, y NaN) touches the sample; the
    hypotheses leaving given triplets carry the share of the flat lattice prior that leaves
    them, and their prior-weighted mean y is those places' mean (counted here from
    rectangles at every lattice place); a sample far from the line has none."""
    cells = geo.foveal_cell_array(*geo.world_to_norm(OPPONENT_X - 0.03, 0.1), 3)
    places = locator.paddle_hypotheses(cells, OPPONENT_LINE)
    R, ln_prior = places.R, places.ln_prior
    assert np.isfinite(places.y[:-1]).all() and np.isnan(places.y[-1])
    assert np.abs(R[:-1]).sum(axis=(1, 2)).min() > 0 and not R[-1].any()
    assert np.exp(ln_prior).sum() == pytest.approx(1.0)
    step = PADDLE_STEP_PX * geo.METRES_PER_PIXEL
    line = OPPONENT_LINE
    ys = np.arange(-line.travel, line.travel + 1e-12, step)
    lattice = locator.rectangles(cells, line.x, ys, line.half, line.contrast)
    for i, hypothesis in enumerate(R):
        alike = np.all(np.abs(R - hypothesis) < 1e-12, axis=(1, 2))
        same = np.all(np.abs(lattice - hypothesis) < 1e-12, axis=(1, 2))
        assert np.exp(ln_prior[alike]).sum() == pytest.approx(same.mean())
        if i < len(R) - 1:
            p = np.exp(ln_prior[alike])
            assert p @ places.y[alike] / p.sum() == pytest.approx(ys[same].mean())
    far = geo.foveal_cell_array(*geo.world_to_norm(0.0, 0.1), 3)
    assert len(locator.paddle_hypotheses(far, OPPONENT_LINE)) == 0


def test_a_ball_at_the_opponent_face_is_located_against_its_unknown_paddle(
    scene: Scene, locator: BallLocator
) -> None:
    """30 balls within 15 cm of the opponent's face, its paddle near them (place unknown to
    the locator), h = 3: fitted jointly, RMSE under 1 cm (measured 0.4 cm), where the disk
    alone is pulled into the paddle (measured 1.5 cm, up to 3.8 cm)."""
    rng = np.random.default_rng(0)
    joint, alone = [], []
    for _ in range(30):
        x, y = rng.uniform(OPPONENT_X - 0.18, OPPONENT_X - 0.045), rng.uniform(-0.5, 0.5)
        opponent_y = float(np.clip(y + rng.uniform(-0.2, 0.2), -0.6, 0.6))
        pyr = render(scene, (x, y), -0.5 if y > 0 else 0.5, opponent_y)
        sample = sample_on_ball(pyr, x, y, 3)
        truth = np.array([x, y])
        joint.append(locator.locate(*sample, free_paddle=OPPONENT_LINE)[0] - truth)
        alone.append(locator.locate(*sample)[0] - truth)
    rmse_joint = float(np.sqrt(np.mean(np.sum(np.square(joint), axis=1))))
    rmse_alone = float(np.sqrt(np.mean(np.sum(np.square(alone), axis=1))))
    print(f"\nat the opponent's face: RMSE {rmse_alone:.4f} m alone, {rmse_joint:.4f} m jointly")
    assert rmse_joint < 0.01 and rmse_joint < 0.5 * rmse_alone


@pytest.mark.parametrize("h", [1, 3, 4])
def test_the_bayes_factor_tells_a_ball_beside_the_paddle_from_the_paddle_alone(
    scene: Scene, locator: BallLocator, h: int
) -> None:
    """The same sample place with the ball at the opponent's face and without it (the
    paddle there either way, its place unknown): ln B above 3 with the ball (measured 4 to
    270 nats), below 0 without (measured about -2)."""
    rng = np.random.default_rng(h)
    for _ in range(10):
        x, y = rng.uniform(OPPONENT_X - 0.09, OPPONENT_X - 0.045), rng.uniform(-0.5, 0.5)
        opponent_y = float(np.clip(y + rng.uniform(-0.15, 0.15), -0.6, 0.6))
        player_y = 0.5 if y < 0 else -0.5
        cells, coeffs, box_r, box_c = sample_on_ball(
            render(scene, (x, y), player_y, opponent_y), x, y, h
        )
        with_ball = locator.locate_with_evidence(
            cells, coeffs, box_r, box_c, free_paddle=OPPONENT_LINE
        ).log_bf
        empty = render(scene, (0.0, -np.sign(y) * 0.6), player_y, opponent_y)
        nx, ny = geo.cell_centre_norm(geo.Cell(*cells[0]))
        _, alone = wavelets.foveal_sample(empty, float(nx), float(ny), h)
        without = locator.locate_with_evidence(
            cells, alone, box_r, box_c, free_paddle=OPPONENT_LINE
        ).log_bf
        assert with_ball > 3.0 and without < 0.0, (x, y, opponent_y, with_ball, without)


@pytest.mark.parametrize("h", [3, 4, 5])
def test_a_sample_that_shows_the_opponent_fixes_its_y(
    scene: Scene, locator: BallLocator, h: int
) -> None:
    """Samples over the opponent's line, its paddle (place unknown to the locator) in the
    sample's coarsest cell or 5 cm beyond it, the ball near it or not. Where it lies: p_in
    above 0.95 (0.5 from an h = 5 sample's one triplet: measured 0.78 to 1) and y within
    3 sd of the truth. Where it is away: p_in under 0.3 (measured up to 0.21: an end just
    inside the cell's edge would leave little there)."""
    rng = np.random.default_rng(10 + h)
    for trial in range(12):
        look_y = rng.uniform(-0.45, 0.45)
        nx, ny = geo.world_to_norm(OPPONENT_X - 0.02, look_y)
        coarsest = geo.Cell(*geo.foveal_cell_array(nx, ny, h)[-1])
        lo, hi = geo.pixel_box_world(*spans(geo.cell_pixel_block(coarsest)))
        y_lo, y_hi = float(lo[1]), float(hi[1])
        here = trial % 2 == 0
        if here:  # its centre inside the cell (and its travel): the sample surely shows it
            travel = OPPONENT_LINE.travel - 0.01
            opponent_y = rng.uniform(max(y_lo + 0.01, -travel), min(y_hi - 0.01, travel))
        else:  # its near end 5 cm or more beyond the cell
            far = world.PADDLE_HALF_LENGTH + 0.05
            opponent_y = y_hi + far if look_y < 0 else y_lo - far
        ball = (OPPONENT_X - 0.05, look_y) if trial % 4 < 2 else (0.0, 0.6)
        pyr = render(scene, ball, -0.5, float(opponent_y))
        cells, coeffs = wavelets.foveal_sample(pyr, float(nx), float(ny), h)
        box_r, box_c = spans(geo.cell_pixel_block(geo.Cell(*cells[0])))
        fix = locator.locate_with_evidence(
            cells, coeffs, box_r, box_c, free_paddle=OPPONENT_LINE
        ).paddle
        assert fix is not None
        print(f"h {h} here {here} p_in {fix.p_in:.3f} y {fix.y:+.3f} truth {opponent_y:+.3f}")
        if here:
            error = abs(fix.y - opponent_y)
            assert fix.p_in > (0.5 if h == 5 else 0.95) and error < 3 * np.sqrt(fix.var) + 1e-3
        else:
            assert fix.p_in < 0.3


# --- bad input -------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coefficients_are_refused(
    scene: Scene, locator: BallLocator, bad: float
) -> None:
    """One non-finite coefficient: ValueError, never a NaN or a plausible wrong place."""
    x, y = 0.31, -0.22
    pyr = render(scene, (x, y), 0.45, 0.45)
    cells, coeffs, box_r, box_c = sample_on_ball(pyr, x, y, 2)
    assert np.isfinite(locator.locate(cells, coeffs, box_r, box_c)[0]).all()
    spoilt = np.array(coeffs, dtype=float)
    spoilt[1, 2] = bad
    with pytest.raises(ValueError, match="non-finite"):
        locator.locate(cells, spoilt, box_r, box_c)


def test_what_the_locator_keeps_changes_no_answer(scene: Scene, locator: BallLocator) -> None:
    """The same cells and box met again with other coefficients (a ball elsewhere in the
    block, the opponent's paddle beside it): every answer equals a fresh locator's, and the
    arrays kept cannot be written."""
    import collections
    import dataclasses

    kept = dataclasses.replace(locator, _cache=collections.OrderedDict())
    x0, y0 = OPPONENT_X - 0.06, 0.1
    for dx, dy in [(0.0, 0.0), (0.01, -0.02), (-0.012, 0.015), (0.0, 0.0)]:
        cells, _, box_r, box_c = sample_on_ball(render(scene, (x0, y0), -0.5, 0.1), x0, y0, 4)
        image = render(scene, (x0 + dx, y0 + dy), -0.5, 0.1 + dy)
        nx, ny = geo.cell_centre_norm(geo.Cell(*cells[0]))
        same_cells, coeffs = wavelets.foveal_sample(image, float(nx), float(ny), 4)
        assert np.array_equal(same_cells, cells)
        fresh = dataclasses.replace(locator, _cache=collections.OrderedDict())
        args = (cells, coeffs, box_r, box_c, None, OPPONENT_LINE)
        got, want = kept.locate_with_evidence(*args), fresh.locate_with_evidence(*args)
        assert np.array_equal(got.mean, want.mean) and np.array_equal(got.cov, want.cov)
        assert got.log_bf == want.log_bf and got.paddle == want.paddle
    # One lattice, one set of paddle hypotheses and the line's places, met four times.
    assert sorted(key[0] for key in kept._cache) == ["lattice", "paddle", "paddle places"]
    R = next(v for key, v in kept._cache.items() if key[0] == "lattice")[0]
    with pytest.raises(ValueError):
        R[0] = 0.0
    for a in kept._cache[("paddle places", OPPONENT_LINE)]:
        with pytest.raises(ValueError):
            a[0] = 0.0
