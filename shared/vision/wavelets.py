"""The retina's Haar pyramid and its foveal samples: pure functions, no bus, no renderer.

A grey frame I (128 x 256, values in [0, 1]) is decomposed by the 2-D orthonormal Haar
transform to depth 5 (what ``pywt.wavedec2(I, 'haar', level=5)`` returns, computed here
level by level):

    I  ->  A_5, {(H_k, V_k, D_k) : k = 1..5}

with A_5 the 4 x 8 approximation and, at level k, three detail maps of
(128 >> k) x (256 >> k) cells, each cell summarising a 2^k x 2^k pixel block. pywt returns
the list coarsest first, [A_5, (H_5, V_5, D_5), ..., (H_1, V_1, D_1)]; here
``details[k - 1]`` is level k stacked as an array of shape (3, rows_k, cols_k), triplet
order (H, V, D) as pywt's (cH, cV, cD).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
import pywt

from shared import geometry as geo
from shared.messages import Pyramid

WAVELET = "haar"
# Haar's filters have length 2 and every side is divisible by 2^5, so no boundary padding
# ever happens and the mode only has to be named.
MODE = "symmetric"
IMAGE_SHAPE = (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)
APPROX_SHAPE = (geo.IMAGE_HEIGHT >> geo.N_LEVELS, geo.IMAGE_WIDTH >> geo.N_LEVELS)


@dataclass(frozen=True)
class HaarPyramid:
    """A_5 (4 x 8) and details[k - 1] = stack(H_k, V_k, D_k), shape (3, rows_k, cols_k).

    ``cellwise[k - 1]`` holds the same coefficients as float32 of shape (rows_k, cols_k, 3),
    so that one cell's triplet is a single contiguous read when the fovea samples it
    (made from ``details`` when not given). Treated as immutable: the camera swaps whole
    pyramids, so a reader in another thread always sees one consistent frame.
    """

    approx: np.ndarray
    details: tuple[np.ndarray, ...]
    cellwise: tuple[np.ndarray, ...] = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.cellwise:
            cellwise = tuple(
                np.ascontiguousarray(np.moveaxis(d, 0, -1), dtype=np.float32) for d in self.details
            )
            object.__setattr__(self, "cellwise", cellwise)

    def detail(self, k: int) -> np.ndarray:
        """Level k's (H_k, V_k, D_k) as one (3, rows_k, cols_k) array."""
        return self.details[k - 1]


def pyramid(img: np.ndarray) -> HaarPyramid:
    """The depth-5 Haar decomposition of a grey image: W(I) = (A_5, (H_k, V_k, D_k)_k).

    Equal to ``pywt.wavedec2(I, 'haar', level=5)`` to the last bit (tests check it): each
    level is :func:`haar_level`, whose sums are the two products pywt's filter adds.
    """
    img = np.asarray(img, dtype=np.float64)
    if img.shape != IMAGE_SHAPE:
        raise ValueError(f"image must have shape {IMAGE_SHAPE}, got {img.shape}")
    approx, details, cellwise = np.ascontiguousarray(img), [], []
    for _ in range(geo.N_LEVELS):
        approx, triplet, cells = _haar_level(approx, _HAAR_TAP)
        details.append(triplet)
        cellwise.append(cells)
    return HaarPyramid(approx=approx, details=tuple(details), cellwise=tuple(cellwise))


# The orthonormal Haar filter's tap c = 1/sqrt(2), as pywt holds it.
_HAAR_TAP = pywt.Wavelet(WAVELET).dec_lo[0]


def haar_level(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One level of the 2-D Haar transform of x (2r x 2c), rows first then columns:

        a_i = c x_2i + c x_2i+1,  d_i = c x_2i - c x_2i+1      (c = 1/sqrt(2))

    down the rows, then the same along each row of a and of d, giving A = aa and the
    triplet (H, V, D) = (da, ad, dd) of shape (3, r, c). Each output is the sum of the
    same two rounded products as pywt's two-tap convolution, so the bits agree.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    rows, cols = x.shape
    if rows % 2 or cols % 2:
        raise ValueError(f"a Haar level needs even sides, got {x.shape}")
    approx, triplet, _ = _haar_level(x, _HAAR_TAP)
    return approx, triplet


@numba.njit(cache=True, nogil=True)
def _haar_level(x: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """haar_level's (A, (H, V, D)) and the triplets cell by cell as float32 (r, c, 3).

    Per 2 x 2 block [[p, q], [r, s]], in the order numpy and pywt round: down the rows
    a_0 = (c p + c r) c, d_0 = (c p - c r) c (and a_1, d_1 of q, s), then along the row
    A = a_0 + a_1, H = d_0 + d_1, V = a_0 - a_1, D = d_0 - d_1.
    """
    rows, cols = x.shape[0] // 2, x.shape[1] // 2
    approx = np.empty((rows, cols))
    triplet = np.empty((3, rows, cols))
    cells = np.empty((rows, cols, 3), dtype=np.float32)
    for i in range(rows):
        for j in range(cols):
            p, q = c * x[2 * i, 2 * j], c * x[2 * i, 2 * j + 1]
            r, s = c * x[2 * i + 1, 2 * j], c * x[2 * i + 1, 2 * j + 1]
            a0, d0 = (p + r) * c, (p - r) * c
            a1, d1 = (q + s) * c, (q - s) * c
            approx[i, j] = a0 + a1
            h, v, d = d0 + d1, a0 - a1, d0 - d1
            triplet[0, i, j], triplet[1, i, j], triplet[2, i, j] = h, v, d
            cells[i, j, 0], cells[i, j, 1], cells[i, j, 2] = h, v, d
    return approx, triplet, cells


def reconstruct(
    pyr: HaarPyramid, levels: Sequence[int] | None = None, approx: bool = True
) -> np.ndarray:
    """Inverse transform I' = W^-1(A_5 [if approx], (H_k, V_k, D_k) for k in levels).

    Levels left out (and the approximation when ``approx`` is False) are set to zero, which
    gives the per-level images of the seed's figures; the defaults return the frame itself.
    """
    keep = set(range(1, geo.N_LEVELS + 1) if levels is None else levels)
    coeffs: list = [pyr.approx if approx else np.zeros_like(pyr.approx)]
    for k in range(geo.N_LEVELS, 0, -1):
        d = pyr.detail(k)
        d = d if k in keep else np.zeros_like(d)
        coeffs.append((d[0], d[1], d[2]))
    return pywt.waverec2(coeffs, WAVELET, mode=MODE)


def foveal_sample(
    pyr: HaarPyramid, nx: float, ny: float, acuity: int
) -> tuple[np.ndarray, np.ndarray]:
    """The fovea at e = (nx, ny) with acuity h: cells u_k under e and triplets d_k(u_k).

    Returns (cells, coeffs): cells (6 - h, 3) int16 rows (k, row, col) for k = h..5, finest
    first (the cells of shared.geometry.foveal_cells), and coeffs (6 - h, 3) float32 rows
    (H_k[row, col], V_k[row, col], D_k[row, col]).
    """
    cells = geo.foveal_cell_array(nx, ny, acuity)
    cellwise = pyr.cellwise
    coeffs = np.array([cellwise[k - 1][row, col] for k, row, col in cells.tolist()])
    return cells, coeffs


def to_message(pyr: HaarPyramid, t: float = 0.0) -> Pyramid:
    """The Pyramid message (float32 on the wire) of a pyramid taken from the frame at t."""
    f32 = [np.ascontiguousarray(d, dtype=np.float32) for d in pyr.details]
    return Pyramid(
        t=float(t),
        approx=np.ascontiguousarray(pyr.approx, dtype=np.float32),
        detail1=f32[0],
        detail2=f32[1],
        detail3=f32[2],
        detail4=f32[3],
        detail5=f32[4],
    )


def from_message(msg: Pyramid) -> HaarPyramid:
    """A float64 HaarPyramid from a Pyramid message (inverse of to_message up to float32)."""
    levels = (msg.detail1, msg.detail2, msg.detail3, msg.detail4, msg.detail5)
    return HaarPyramid(
        approx=np.asarray(msg.approx, dtype=np.float64),
        details=tuple(np.asarray(d, dtype=np.float64) for d in levels),
    )


def warm() -> None:
    """Compile the pyramid's kernel (or load it from numba's cache): the camera does it
    before it joins the bus, the docker image at build time
    (``python -m shared.vision.wavelets``)."""
    pyramid(np.zeros(IMAGE_SHAPE))


if __name__ == "__main__":
    warm()
    print("wavelets: the Haar level's kernel compiled")
