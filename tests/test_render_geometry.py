"""Real EGL renders against shared.geometry: the ball and paddles appear where it says.

Every check renders the MuJoCo world (shared.world) with shared.vision.render and compares
what is on the image (segmentation labels, bright grey blob, Haar coefficients) with the
pixel and cell that geometry predicts for the world position that was set.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import pywt

from shared import geometry as geo
from shared import world
from shared.config import load_config
from shared.vision import wavelets
from shared.vision.render import FrameRenderer, grey_to_uint8, labels_from_segmentation

BALL, PLAYER, OPPONENT = (world.CLASSES.index(n) for n in ("ball", "player", "opponent"))
CFG = load_config()
REACH_X = CFG.physics.goal_x  # the ball is in play up to the goal line
REACH_Y = geo.FIELD_HALF_Y - world.BALL_RADIUS  # ... and touches the side walls at most
OFF_SCREEN = np.array([10.0, 10.0, 0.0, 0.0])  # a ball outside the camera's view
TOL_PX = 0.5  # blob centroid vs prediction: rasterising the 4 px disc moves it <= 0.3 px

CORNERS = [(sx * REACH_X, sy * REACH_Y) for sx in (-1, 1) for sy in (-1, 1)]
OTHERS = [(0.0, 0.0), (0.37, 0.21), (-0.8, -0.5), (1.0, 0.5), (-1.1, 0.6), (0.05, -0.7)]
RANDOM = [
    tuple(p)
    for p in np.random.default_rng(7).uniform((-REACH_X, -REACH_Y), (REACH_X, REACH_Y), (8, 2))
]
POSITIONS = CORNERS + OTHERS + RANDOM


@pytest.fixture(scope="module")
def scene():
    model = world.build_model(CFG.physics, CFG.opponent)
    data = mujoco.MjData(model)
    renderer = FrameRenderer(model)
    yield model, data, world.Layout.of(model), renderer
    renderer.close()


def pose(scene, ball, player_y=0.0, opponent_y=0.0):
    """Set the ball (x, y) and the paddles' y; return (grey, labels) of the render."""
    model, data, layout, renderer = scene
    player = np.array([CFG.physics.player_x, player_y, 0.0, 0.0])
    opponent = np.array([CFG.physics.opponent_x, opponent_y, 0.0, 0.0])
    ball = np.array([ball[0], ball[1], 0.0, 0.0])
    world.set_pose(model, data, layout, CFG.physics.player_x, ball, player, opponent)
    return renderer.grey(data), renderer.labels(data)


def away(y: float) -> float:
    """A paddle y on the other side of the table from the ball, so the two never overlap."""
    return -0.45 if y >= 0 else 0.45


def centroid(mask: np.ndarray) -> np.ndarray:
    """Mean continuous (row, col) of the pixels in mask (pixel (r, c)'s centre is r+.5, c+.5)."""
    rows, cols = np.nonzero(mask)
    assert rows.size > 0, "nothing of that class on the image"
    return np.array([rows.mean() + 0.5, cols.mean() + 0.5])


def predicted(x: float, y: float) -> np.ndarray:
    return np.array(geo.world_to_pixel(x, y), dtype=float)


# --- pixels ---------------------------------------------------------------------------


@pytest.mark.parametrize("x, y", POSITIONS)
def test_ball_appears_at_the_predicted_pixel(scene, x, y):
    grey, labels = pose(scene, (x, y), away(y), away(y))
    want = predicted(x, y)
    ball = labels == BALL
    assert np.abs(centroid(ball) - want).max() < TOL_PX
    # The grey image's bright blob is the ball, the same pixels as the segmentation's.
    bright = grey > 0.8
    assert np.abs(centroid(bright) - want).max() < TOL_PX
    assert np.array_equal(bright, ball)
    # Its size is that of a disc of radius BALL_RADIUS (about 14 px).
    area = np.pi * (world.BALL_RADIUS / geo.METRES_PER_PIXEL) ** 2
    assert abs(ball.sum() - area) < 0.35 * area


def test_image_row_zero_is_far_wall_y_plus_and_column_zero_is_player_end(scene):
    """y up is image row 0 (y = +0.75), x grows with the column (player at the left)."""
    _, labels = pose(scene, (0.0, REACH_Y), -0.45, -0.45)  # touching the wall y = +0.75
    assert (labels[0] == BALL).any() and not (labels[-1] == BALL).any()
    _, labels = pose(scene, (0.0, -REACH_Y), 0.45, 0.45)  # touching y = -0.75
    assert (labels[-1] == BALL).any() and not (labels[0] == BALL).any()
    _, labels = pose(scene, (-geo.FIELD_HALF_X + world.BALL_RADIUS, 0.0), 0.45, 0.45)
    assert (labels[:, 0] == BALL).any() and not (labels[:, -1] == BALL).any()
    assert geo.pixel_to_world(0.0, 0.0) == (-geo.FIELD_HALF_X, geo.FIELD_HALF_Y)


@pytest.mark.parametrize("player_y, opponent_y", [(0.4, -0.3), (-0.55, 0.5), (0.0, 0.0)])
def test_paddles_on_their_sides_at_the_predicted_pixels(scene, player_y, opponent_y):
    grey, labels = pose(scene, (0.0, 0.0), player_y, opponent_y)
    player = centroid(labels == PLAYER)
    opponent = centroid(labels == OPPONENT)
    assert player[1] < geo.IMAGE_WIDTH / 4 < 3 * geo.IMAGE_WIDTH / 4 < opponent[1]
    assert np.abs(player - predicted(CFG.physics.player_x, player_y)).max() < TOL_PX
    assert np.abs(opponent - predicted(CFG.physics.opponent_x, opponent_y)).max() < TOL_PX
    # A paddle higher in y sits higher on the image (smaller row).
    assert (player[0] < opponent[0]) == (player_y > opponent_y) or player_y == opponent_y
    # Length along y: 2 * PADDLE_HALF_LENGTH / m_px rows, thickness along x much less.
    rows, cols = np.nonzero(labels == PLAYER)
    length = 2 * world.PADDLE_HALF_LENGTH / geo.METRES_PER_PIXEL
    assert abs((rows.max() - rows.min() + 1) - length) <= 1.5
    assert cols.max() - cols.min() + 1 < length / 4
    # The grey levels are the world's: ball brightest, then player, opponent, table.
    g = world.Grey()
    for cls, level in ((PLAYER, g.player), (OPPONENT, g.opponent), (0, g.table)):
        assert np.abs(grey[labels == cls] - level).max() < 1.5 / 255


def test_labels_map_geoms_and_background():
    geom_class = np.array([0, 0, 0, 1, 2, 3])
    seg = np.full((2, 3, 2), -1, dtype=np.int32)
    seg[0, 0] = (3, mujoco.mjtObj.mjOBJ_GEOM)
    seg[0, 1] = (5, mujoco.mjtObj.mjOBJ_GEOM)
    seg[1, 2] = (4, mujoco.mjtObj.mjOBJ_SITE)  # not a geom: background
    labels = labels_from_segmentation(seg, geom_class)
    assert labels.tolist() == [[1, 3, 0], [0, 0, 0]]


def test_grey_frame_type_range_and_8_bit_copy(scene):
    grey, _ = pose(scene, (0.2, 0.1))
    assert grey.dtype == np.float64 and grey.shape == (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)
    assert grey.min() >= 0.0 and grey.max() <= 1.0
    image = grey_to_uint8(grey)
    assert image.dtype == np.uint8 and np.abs(image / 255.0 - grey).max() <= 0.5 / 255


# --- pyramid cells ---------------------------------------------------------------------


def footprint_cells(x: float, y: float, k: int) -> tuple[slice, slice]:
    """Cells of level k under the ball's pixel bounding box, one pixel of margin."""
    reach = world.BALL_RADIUS + geo.METRES_PER_PIXEL
    r0, c0 = geo.world_to_pixel_index(x - reach, y + reach)
    r1, c1 = geo.world_to_pixel_index(x + reach, y - reach)
    cr0, cc0 = geo.pixel_to_cell(r0, c0, k)
    cr1, cc1 = geo.pixel_to_cell(r1, c1, k)
    return slice(int(cr0), int(cr1) + 1), slice(int(cc0), int(cc1) + 1)


def border_distance_px(x: float, y: float, k: int) -> float:
    """Pixels from the ball's centre to the nearest border of a level-k block."""
    size = 1 << k
    return min(
        size * abs(v / size - round(v / size)) for v in np.array(geo.world_to_pixel(x, y), float)
    )


def chebyshev(a, b) -> int:
    return int(max(abs(int(a[0]) - int(b[0])), abs(int(a[1]) - int(b[1]))))


@pytest.mark.parametrize("x, y", POSITIONS)
def test_ball_lights_the_predicted_pyramid_cells(scene, x, y):
    """The ball's own coefficients (frame minus the same frame without it: the transform is
    linear) live only under its footprint, and peak at or next to geometry's cell."""
    with_ball, _ = pose(scene, (x, y), away(y), away(y))
    without, _ = pose(scene, OFF_SCREEN, away(y), away(y))
    diff = wavelets.pyramid(with_ball - without)
    signal_levels = []
    for k in range(1, geo.N_LEVELS + 1):
        energy = (diff.detail(k) ** 2).sum(axis=0)  # |(H, V, D)|^2 per cell
        rows, cols = footprint_cells(x, y, k)
        outside = energy.copy()
        outside[rows, cols] = 0.0
        assert outside.max() < 1e-20, f"level {k}: ball coefficients outside its cells"
        cell = geo.world_to_cell(x, y, k)
        if energy.max() > 1e-6:  # a ball centred in a coarse cell can leave its details 0
            signal_levels.append(k)
            peak = np.unravel_index(np.argmax(energy), energy.shape)
            assert chebyshev(peak, cell) <= 1, f"level {k}: peak {peak}, predicted {cell}"
        # The ball's mass per block (the level-k approximation is 2^-k x block sums) is
        # largest in geometry's cell: a disc puts most of itself in the block holding its
        # centre. With the centre on a block border the rasterised disc may tip either way.
        mass = pywt.wavedec2(with_ball - without, "haar", level=k)[0]
        if border_distance_px(x, y, k) > 0.25:
            assert mass[cell] >= mass.max() * (1 - 1e-9) > 0, f"level {k}: cell {cell}"
        else:
            peak = np.unravel_index(np.argmax(mass), mass.shape)
            assert chebyshev(peak, cell) <= 1 and mass[cell] >= 0.5 * mass.max() > 0
    # Its edges always show at the finest levels.
    assert {1, 2} <= set(signal_levels)


def test_coarse_levels_see_the_ball_somewhere(scene):
    """Guard against a vacuous pyramid check: off-centre balls do show at levels 3..5."""
    seen = set()
    for x, y in POSITIONS:
        with_ball, _ = pose(scene, (x, y), away(y), away(y))
        without, _ = pose(scene, OFF_SCREEN, away(y), away(y))
        diff = wavelets.pyramid(with_ball - without)
        seen |= {k for k in range(1, 6) if (diff.detail(k) ** 2).sum() > 1e-6}
    assert seen == {1, 2, 3, 4, 5}
