"""The one owner of coordinates.

Frames (DESIGN.md section 3):

- **world** (metres): x along the table's long axis (player at x < 0, opponent at x > 0),
  y across it, z up. The camera sees the rectangle |x| <= FIELD_HALF_X, |y| <= FIELD_HALF_Y.
- **normalised** [-1, 1]^2: (nx, ny) = (x / FIELD_HALF_X, y / FIELD_HALF_Y). The eye position
  e lives here.
- **pixel** (row, col) of the 128 x 256 (height x width) top-down image: col grows with x,
  row grows as y *decreases* (image row 0 is the far wall at y = +FIELD_HALF_Y, the camera's
  up vector being world +y). Continuous pixel coordinates put pixel (r, c)'s centre at
  (r + 0.5, c + 0.5).
- **pyramid cell** (k, row, col) of the Haar decomposition, k = 1 (finest, 64 x 128 cells of
  2 x 2 px) ... k = 5 (coarsest, 4 x 8 cells of 32 x 32 px); pixel (r, c) lies under cell
  (r >> k, c >> k).
- **grid cell** of a level's discrete model: the pyramid grid at one k, flattened row-major
  (index = row * n_cols + col); level 2 uses k = 3 (16 x 32 = 512 cells).

Nothing else in the project converts between these frames.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

FIELD_HALF_X = 1.5  # m, half the visible table length (camera frame is 2:1)
FIELD_HALF_Y = 0.75  # m, half the width; the side walls' inner faces lie here
IMAGE_WIDTH = 256  # px, along x
IMAGE_HEIGHT = 128  # px, along y
N_LEVELS = 5  # Haar decomposition depth
METRES_PER_PIXEL = 2 * FIELD_HALF_X / IMAGE_WIDTH  # equal along x and y

assert abs(2 * FIELD_HALF_Y / IMAGE_HEIGHT - METRES_PER_PIXEL) < 1e-12


class Cell(NamedTuple):
    """A pyramid cell: level k (1 finest .. 5 coarsest), row, col in that level's grid."""

    k: int
    row: int
    col: int


def level_shape(k: int) -> tuple[int, int]:
    """Grid (rows, cols) of pyramid level k: (128 >> k, 256 >> k)."""
    _check_level(k)
    return IMAGE_HEIGHT >> k, IMAGE_WIDTH >> k


def n_cells(k: int | None = None) -> int:
    """Cells at level k, or over all levels (10912) when k is None."""
    if k is None:
        return sum(n_cells(level) for level in range(1, N_LEVELS + 1))
    rows, cols = level_shape(k)
    return rows * cols


def _check_level(k: int) -> None:
    if not 1 <= int(k) <= N_LEVELS:
        raise ValueError(f"pyramid level k must lie in 1..{N_LEVELS}, got {k}")


# --- world <-> normalised -------------------------------------------------------------


def world_to_norm(x, y):
    """(nx, ny) = (x / FIELD_HALF_X, y / FIELD_HALF_Y)."""
    return np.asarray(x) / FIELD_HALF_X, np.asarray(y) / FIELD_HALF_Y


def norm_to_world(nx, ny):
    """(x, y) = (nx * FIELD_HALF_X, ny * FIELD_HALF_Y)."""
    return np.asarray(nx) * FIELD_HALF_X, np.asarray(ny) * FIELD_HALF_Y


# --- world <-> pixel ------------------------------------------------------------------


def world_to_pixel(x, y):
    """Continuous pixel coordinates (row, col) of world point (x, y).

    col = (x + FIELD_HALF_X) / m_px, row = (FIELD_HALF_Y - y) / m_px, m_px = metres per pixel.
    """
    col = (np.asarray(x) + FIELD_HALF_X) / METRES_PER_PIXEL
    row = (FIELD_HALF_Y - np.asarray(y)) / METRES_PER_PIXEL
    return row, col


def pixel_to_world(row, col):
    """World (x, y) of continuous pixel coordinates (row, col); inverse of world_to_pixel."""
    x = np.asarray(col) * METRES_PER_PIXEL - FIELD_HALF_X
    y = FIELD_HALF_Y - np.asarray(row) * METRES_PER_PIXEL
    return x, y


def pixel_box_world(rows: tuple[float, float], cols: tuple[float, float]):
    """World corners (min x, min y), (max x, max y) of the pixel box [rows) x [cols) in
    continuous pixel coordinates (rows run down the y axis)."""
    (x0, y0), (x1, y1) = (pixel_to_world(r, c) for r, c in zip(rows, cols, strict=True))
    return np.array([min(x0, x1), min(y0, y1)]), np.array([max(x0, x1), max(y0, y1)])


def pixel_cov_to_world(cov_rc: np.ndarray) -> np.ndarray:
    """A covariance over continuous pixel (row, col) as one over world (x, y):
    J C J' with J = d(x, y)/d(row, col) = [[0, m_px], [-m_px, 0]]."""
    m = METRES_PER_PIXEL
    J = np.array([[0.0, m], [-m, 0.0]])
    return J @ np.asarray(cov_rc, dtype=float) @ J.T


def world_to_pixel_index(x, y):
    """Integer pixel (row, col) containing world point (x, y), clipped into the image."""
    if isinstance(x, float) and isinstance(y, float) and math.isfinite(x) and math.isfinite(y):
        # One point (the eye's, at every sample): the same floats by Python's arithmetic,
        # without numpy's dispatch on 0-d arrays, which costs ten times the sums.
        col = (x + FIELD_HALF_X) / METRES_PER_PIXEL
        row = (FIELD_HALF_Y - y) / METRES_PER_PIXEL
        r = min(max(math.floor(row), 0), IMAGE_HEIGHT - 1)
        return r, min(max(math.floor(col), 0), IMAGE_WIDTH - 1)
    row, col = world_to_pixel(x, y)
    r = np.clip(np.floor(row).astype(int), 0, IMAGE_HEIGHT - 1)
    c = np.clip(np.floor(col).astype(int), 0, IMAGE_WIDTH - 1)
    return r, c


def pixel_centre_world(r, c):
    """World (x, y) of the centre of integer pixel (r, c)."""
    return pixel_to_world(np.asarray(r) + 0.5, np.asarray(c) + 0.5)


# --- pixel <-> pyramid cell -----------------------------------------------------------


def pixel_to_cell(r, c, k: int):
    """Cell (row, col) at level k under integer pixel (r, c): (r >> k, c >> k)."""
    _check_level(k)
    if type(r) is int and type(c) is int:  # one pixel (Python ints): ints back
        return r >> k, c >> k
    return np.asarray(r) >> k, np.asarray(c) >> k


def cell_pixel_block(cell: Cell) -> tuple[slice, slice]:
    """The image slices (rows, cols) of the 2^k x 2^k pixel block under a cell."""
    _check_level(cell.k)
    size = 1 << cell.k
    return (
        slice(cell.row * size, (cell.row + 1) * size),
        slice(cell.col * size, (cell.col + 1) * size),
    )


def grid_edges_world(k: int) -> tuple[np.ndarray, np.ndarray]:
    """World edges of level k's cells: x_edges (cols + 1,) increasing with the column,
    y_edges (rows + 1,) in row order (decreasing: row 0 lies at y = +FIELD_HALF_Y)."""
    rows, cols = level_shape(k)
    size = 1 << k
    x_edges, _ = pixel_to_world(0.0, np.arange(cols + 1) * size)
    _, y_edges = pixel_to_world(np.arange(rows + 1) * size, 0.0)
    return np.asarray(x_edges, dtype=float), np.asarray(y_edges, dtype=float)


def cell_centre_world(cell: Cell):
    """World (x, y) of a cell's centre."""
    size = 1 << cell.k
    return pixel_to_world((cell.row + 0.5) * size, (cell.col + 0.5) * size)


def world_to_cell(x, y, k: int):
    """Cell (row, col) at level k containing world point (x, y), clipped into the grid."""
    r, c = world_to_pixel_index(x, y)
    return pixel_to_cell(r, c, k)


# --- normalised (eye) <-> cells -------------------------------------------------------


def norm_to_cell(nx, ny, k: int):
    """Cell (row, col) at level k under normalised point (nx, ny) (the eye's position e)."""
    if isinstance(nx, float) and isinstance(ny, float):  # one point: no array dispatch
        x, y = nx * FIELD_HALF_X, ny * FIELD_HALF_Y
    else:
        x, y = norm_to_world(nx, ny)
    return world_to_cell(x, y, k)


def cell_centre_norm(cell: Cell):
    """Normalised (nx, ny) of a cell's centre: the attracting location eta of a saccade."""
    return world_to_norm(*cell_centre_world(cell))


def foveal_cells(nx: float, ny: float, acuity: int) -> list[Cell]:
    """Cells seen by a fovea at e = (nx, ny) with acuity h: levels k = h .. 5, finest first.

    At h = 1 the fovea holds 5 triplets (15 numbers), at h = 5 one (the peripheral gist).
    """
    return [Cell(int(k), int(row), int(col)) for k, row, col in foveal_cell_array(nx, ny, acuity)]


def foveal_cell_array(nx: float, ny: float, acuity: int) -> np.ndarray:
    """foveal_cells(nx, ny, acuity) as an int16 array of rows (k, row, col), finest first.

    The same cells by the same floating-point operations (norm_to_world, world_to_pixel,
    floor, clip, >> k), done on Python scalars: a few microseconds instead of ~90, since the
    camera takes a foveal sample at every eye tick (250 Hz).
    """
    if not 1 <= int(acuity) <= N_LEVELS:
        raise ValueError(f"acuity h must lie in 1..{N_LEVELS}, got {acuity}")
    x, y = float(nx) * FIELD_HALF_X, float(ny) * FIELD_HALF_Y
    r = min(max(math.floor((FIELD_HALF_Y - y) / METRES_PER_PIXEL), 0), IMAGE_HEIGHT - 1)
    c = min(max(math.floor((x + FIELD_HALF_X) / METRES_PER_PIXEL), 0), IMAGE_WIDTH - 1)
    rows = [(k, r >> k, c >> k) for k in range(int(acuity), N_LEVELS + 1)]
    return np.array(rows, dtype=np.int16)


# --- flattened grid index of one level -------------------------------------------------


def cell_index(row, col, k: int):
    """Row-major flat index of cell (row, col) in level k's grid: row * n_cols + col."""
    return np.asarray(row) * level_shape(k)[1] + np.asarray(col)


def index_to_cell(index, k: int):
    """Inverse of cell_index: (row, col) = divmod(index, n_cols)."""
    return np.divmod(np.asarray(index), level_shape(k)[1])


def cell_half_norm(k: int) -> np.ndarray:
    """Half a level-k cell in normalised units, (x, y): (1 / n_cols, 1 / n_rows)."""
    rows, cols = level_shape(k)
    return np.array([1.0 / cols, 1.0 / rows])


def grid_centres_norm(k: int) -> np.ndarray:
    """Normalised centres of every cell of level k, shape (n_cells(k), 2) in index order."""
    rows, cols = level_shape(k)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    size = 1 << k
    x, y = pixel_to_world((rr.ravel() + 0.5) * size, (cc.ravel() + 0.5) * size)
    nx, ny = world_to_norm(x, y)
    return np.stack([nx, ny], axis=1)
