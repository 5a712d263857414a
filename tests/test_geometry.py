"""The coordinate module: every conversion pinned, round trips exact."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import geometry as geo

xs = st.floats(-geo.FIELD_HALF_X, geo.FIELD_HALF_X, allow_nan=False)
ys = st.floats(-geo.FIELD_HALF_Y, geo.FIELD_HALF_Y, allow_nan=False)


def test_pyramid_has_10912_cells_and_level_shapes() -> None:
    assert geo.n_cells() == 10912
    assert geo.level_shape(1) == (64, 128)
    assert geo.level_shape(3) == (16, 32)
    assert geo.level_shape(5) == (4, 8)
    with pytest.raises(ValueError, match="level"):
        geo.level_shape(0)
    with pytest.raises(ValueError, match="level"):
        geo.level_shape(6)


@given(xs, ys)
def test_world_norm_round_trip(x: float, y: float) -> None:
    nx, ny = geo.world_to_norm(x, y)
    assert -1 <= nx <= 1 and -1 <= ny <= 1
    bx, by = geo.norm_to_world(nx, ny)
    assert bx == pytest.approx(x, abs=1e-12) and by == pytest.approx(y, abs=1e-12)


@given(xs, ys)
def test_world_pixel_round_trip(x: float, y: float) -> None:
    row, col = geo.world_to_pixel(x, y)
    bx, by = geo.pixel_to_world(row, col)
    assert bx == pytest.approx(x, abs=1e-9) and by == pytest.approx(y, abs=1e-9)


def test_pixel_axes_and_signs() -> None:
    # Column grows with x (player on the left); row 0 is the far wall y = +FIELD_HALF_Y.
    assert geo.world_to_pixel(-geo.FIELD_HALF_X, geo.FIELD_HALF_Y) == (0.0, 0.0)
    row, col = geo.world_to_pixel(geo.FIELD_HALF_X, -geo.FIELD_HALF_Y)
    assert (row, col) == (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)
    row, col = geo.world_to_pixel(0.0, 0.0)
    assert (row, col) == (geo.IMAGE_HEIGHT / 2, geo.IMAGE_WIDTH / 2)
    # The bottom-right corner point clips into the last pixel.
    r, c = geo.world_to_pixel_index(geo.FIELD_HALF_X, -geo.FIELD_HALF_Y)
    assert (int(r), int(c)) == (geo.IMAGE_HEIGHT - 1, geo.IMAGE_WIDTH - 1)


@given(st.integers(0, geo.IMAGE_HEIGHT - 1), st.integers(0, geo.IMAGE_WIDTH - 1))
def test_pixel_centre_lies_in_its_pixel(r: int, c: int) -> None:
    x, y = geo.pixel_centre_world(r, c)
    rr, cc = geo.world_to_pixel_index(x, y)
    assert (int(rr), int(cc)) == (r, c)


@given(
    st.integers(0, geo.IMAGE_HEIGHT - 1),
    st.integers(0, geo.IMAGE_WIDTH - 1),
    st.integers(1, geo.N_LEVELS),
)
def test_pixel_lies_inside_its_cell_block(r: int, c: int, k: int) -> None:
    row, col = geo.pixel_to_cell(r, c, k)
    rows, cols = geo.cell_pixel_block(geo.Cell(k, int(row), int(col)))
    assert rows.start <= r < rows.stop and cols.start <= c < cols.stop
    assert rows.stop - rows.start == 2**k


@given(st.integers(1, geo.N_LEVELS), st.data())
def test_cell_centre_maps_back_to_the_cell(k: int, data: st.DataObject) -> None:
    rows, cols = geo.level_shape(k)
    cell = geo.Cell(k, data.draw(st.integers(0, rows - 1)), data.draw(st.integers(0, cols - 1)))
    nx, ny = geo.cell_centre_norm(cell)
    assert tuple(int(v) for v in geo.norm_to_cell(nx, ny, k)) == (cell.row, cell.col)
    index = geo.cell_index(cell.row, cell.col, k)
    assert tuple(int(v) for v in geo.index_to_cell(index, k)) == (cell.row, cell.col)
    assert np.allclose(geo.grid_centres_norm(k)[index], [nx, ny])


def test_foveal_cells_nest_across_levels() -> None:
    cells = geo.foveal_cells(0.3, -0.6, 1)
    assert [cell.k for cell in cells] == [1, 2, 3, 4, 5]
    for finer, coarser in itertools.pairwise(cells):
        assert (finer.row >> 1, finer.col >> 1) == (coarser.row, coarser.col)
    assert len(geo.foveal_cells(0.3, -0.6, 5)) == 1
    with pytest.raises(ValueError, match="acuity"):
        geo.foveal_cells(0.0, 0.0, 6)


def test_corners_of_normalised_space_hit_corner_cells() -> None:
    for k in range(1, geo.N_LEVELS + 1):
        rows, cols = geo.level_shape(k)
        assert tuple(map(int, geo.norm_to_cell(-1.0, 1.0, k))) == (0, 0)
        assert tuple(map(int, geo.norm_to_cell(1.0, -1.0, k))) == (rows - 1, cols - 1)
        assert tuple(map(int, geo.norm_to_cell(1.0, 1.0, k))) == (0, cols - 1)
        assert tuple(map(int, geo.norm_to_cell(-1.0, -1.0, k))) == (rows - 1, 0)


def test_grid_edges_bound_the_cells_in_row_and_column_order() -> None:
    x_edges, y_edges = geo.grid_edges_world(3)
    assert x_edges.shape == (33,) and y_edges.shape == (17,)
    assert x_edges[0] == pytest.approx(-geo.FIELD_HALF_X) and x_edges[-1] == pytest.approx(1.5)
    assert y_edges[0] == pytest.approx(geo.FIELD_HALF_Y) and y_edges[-1] == pytest.approx(-0.75)
    cx, cy = geo.cell_centre_world(geo.Cell(3, 5, 20))
    assert cx == pytest.approx((x_edges[20] + x_edges[21]) / 2)
    assert cy == pytest.approx((y_edges[5] + y_edges[6]) / 2)


def test_a_pixel_covariance_maps_to_world_by_the_jacobian_of_pixel_to_world() -> None:
    """J C J' with J read off pixel_to_world by finite differences: the same matrix."""
    cov_rc = np.array([[4.0, 1.5], [1.5, 2.0]])
    r, c, h = 40.0, 100.0, 1e-3
    x0, y0 = geo.pixel_to_world(r, c)
    xr, yr = geo.pixel_to_world(r + h, c)
    xc, yc = geo.pixel_to_world(r, c + h)
    J = np.array([[xr - x0, xc - x0], [yr - y0, yc - y0]]) / h
    assert geo.pixel_cov_to_world(cov_rc) == pytest.approx(J @ cov_rc @ J.T)


def test_pixel_box_world_gives_the_corners_in_world_order() -> None:
    """The whole image is the whole field; a block's corners come out (min, max)."""
    lo, hi = geo.pixel_box_world((0, geo.IMAGE_HEIGHT), (0, geo.IMAGE_WIDTH))
    assert lo == pytest.approx([-geo.FIELD_HALF_X, -geo.FIELD_HALF_Y])
    assert hi == pytest.approx([geo.FIELD_HALF_X, geo.FIELD_HALF_Y])
    lo, hi = geo.pixel_box_world((8, 16), (24, 32))
    x0, y_top = geo.pixel_to_world(8, 24)
    x1, y_bottom = geo.pixel_to_world(16, 32)
    assert lo == pytest.approx([x0, y_bottom]) and hi == pytest.approx([x1, y_top])


@given(
    st.floats(-3.0, 3.0, allow_nan=False) | st.sampled_from([1.0, -1.0, 0.0, 1e6, -1e6]),
    st.floats(-3.0, 3.0, allow_nan=False) | st.sampled_from([1.0, -1.0, 0.0, 1e6, -1e6]),
    st.integers(1, geo.N_LEVELS),
)
def test_one_point_finds_the_cell_an_array_of_it_finds(nx: float, ny: float, k: int) -> None:
    """The scalar path (Python floats in, ints out: the eye at every sample) gives the cell
    the array path gives for the same point, at the borders and outside (clipped)."""
    row, col = geo.norm_to_cell(nx, ny, k)
    rows, cols = geo.norm_to_cell(np.array([nx]), np.array([ny]), k)
    assert (type(row), type(col)) == (int, int)
    assert (row, col) == (int(rows[0]), int(cols[0]))
    r, c = geo.world_to_pixel_index(nx * geo.FIELD_HALF_X, ny * geo.FIELD_HALF_Y)
    assert (r >> k, c >> k) == (row, col)


def test_one_point_far_outside_clips_to_the_corner_cell() -> None:
    """Beyond where numpy's float-to-int cast is defined, the scalar path still clips."""
    rows, cols = geo.level_shape(2)
    assert geo.norm_to_cell(-1e300, 1e300, 2) == (0, 0)
    assert geo.norm_to_cell(1e300, -1e300, 2) == (rows - 1, cols - 1)
