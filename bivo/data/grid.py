"""Raster grids in metres: the ego grid and the driver grid.

Convention (fixed, recorded in every cache): a grid lives in its own metric frame (the ego's, or
a driver's) with +x forward and +y to the left. Rows run along lateral y from ``y_max`` (row 0,
the top) downwards; columns run along longitudinal x from ``x_min`` (column 0). The centre of cell
(row, col) is

    x = x_min + (col + 0.5) * res,    y = y_max - (row + 0.5) * res,

so ``imshow(grid)`` shows the frame with +x to the right and +y up. Cell (row, col) covers
x in [x_min + col*res, x_min + (col+1)*res] and y in [y_max - (row+1)*res, y_max - row*res].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bivo.errors import BivoError

#: World bounds (x_min, y_min, x_max, y_max) in metres, shapely's order.
Bounds = tuple[float, float, float, float]


@dataclass(frozen=True)
class GridSpec:
    """A regular grid of square cells of side ``resolution_m`` over [x_min, x_max) x [y_min, y_max).

    Extents are metres in the grid's own frame; each extent must be a whole number of cells.
    """

    resolution_m: float
    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise ValueError(f"grid resolution_m must be a positive number, got {self.resolution_m}")
        for lo, hi, axis in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y")):
            n = (hi - lo) / self.resolution_m
            if not (n >= 1 and abs(n - round(n)) < 1e-6):
                raise ValueError(
                    f"grid {axis} extent [{lo}, {hi}) is not a positive whole number of "
                    f"{self.resolution_m} m cells"
                )

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W): rows along y, columns along x."""
        res = self.resolution_m
        return round((self.y_max - self.y_min) / res), round((self.x_max - self.x_min) / res)

    def cell_to_frame(self) -> NDArray[np.float64]:
        """3x3 affine taking (row, col, 1) of a cell centre to (x, y, 1) in metres."""
        res = self.resolution_m
        return np.array(
            [
                [0.0, res, self.x_min + 0.5 * res],
                [-res, 0.0, self.y_max - 0.5 * res],
                [0.0, 0.0, 1.0],
            ]
        )

    def frame_to_cell(self) -> NDArray[np.float64]:
        """3x3 affine taking (x, y, 1) in metres to continuous (row, col, 1); centres are integers."""
        res = self.resolution_m
        return np.array(
            [
                [0.0, -1.0 / res, (self.y_max - 0.5 * res) / res],
                [1.0 / res, 0.0, -(self.x_min + 0.5 * res) / res],
                [0.0, 0.0, 1.0],
            ]
        )

    def cell_centers(self) -> NDArray[np.float64]:
        """(H, W, 2) array of cell-centre (x, y) in metres."""
        h, w = self.shape
        res = self.resolution_m
        xs = self.x_min + (np.arange(w) + 0.5) * res
        ys = self.y_max - (np.arange(h) + 0.5) * res
        out = np.empty((h, w, 2))
        out[..., 0] = xs[None, :]
        out[..., 1] = ys[:, None]
        return out

    def points_to_cells(
        self, xy: ArrayLike
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """Cells containing points ``xy`` [..., 2] (metres, grid frame).

        Returns (rows, cols, inside), each of shape [...]. Cells are half-open: a point on a cell
        border belongs to the cell of larger x and of smaller y (so x = x_max and y = y_min fall
        outside). Rows and columns of outside points are returned unclipped; ``inside`` marks the
        valid ones. Non-finite points are outside (their indices are 0).
        """
        xy = np.asarray(xy, dtype=np.float64)
        res = self.resolution_m
        fc = np.floor((xy[..., 0] - self.x_min) / res)
        fr = np.floor((self.y_max - xy[..., 1]) / res)
        finite = np.isfinite(fc) & np.isfinite(fr)
        cols = np.where(finite, fc, 0).astype(np.int64)
        rows = np.where(finite, fr, 0).astype(np.int64)
        h, w = self.shape
        inside = finite & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        return rows, cols, inside

    def window(self, bounds: Bounds | None, margin_cells: int = 0) -> tuple[int, int, int, int]:
        """(row0, col0, rows, cols): the cells containing a point of ``bounds`` (grid frame, m),
        grown by ``margin_cells`` on every side, clipped to the grid and at least one cell.

        None: the whole grid.
        """
        h, w = self.shape
        if bounds is None:
            return 0, 0, h, w
        res, m = self.resolution_m, int(margin_cells)
        x0, y0, x1, y1 = (float(v) for v in bounds)
        c0, c1 = math.floor((x0 - self.x_min) / res) - m, math.floor((x1 - self.x_min) / res) + m
        r0, r1 = math.floor((self.y_max - y1) / res) - m, math.floor((self.y_max - y0) / res) + m
        c0, c1 = min(max(c0, 0), w - 1), min(max(c1, 0), w - 1)
        r0, r1 = min(max(r0, 0), h - 1), min(max(r1, 0), h - 1)
        return r0, c0, max(r1, r0) - r0 + 1, max(c1, c0) - c0 + 1

    def subgrid(self, window: tuple[int, int, int, int]) -> GridSpec:
        """The grid of cells ``window`` = (row0, col0, rows, cols) of this one (same frame and cells)."""
        row0, col0, h, w = window
        res = self.resolution_m
        x0, y1 = self.x_min + col0 * res, self.y_max - row0 * res
        return GridSpec(resolution_m=res, x_min=x0, x_max=x0 + w * res, y_min=y1 - h * res, y_max=y1)

    def to_attrs(self) -> dict[str, Any]:
        """JSON-ready description: resolution, shape, extent and the cell-to-frame affine."""
        h, w = self.shape
        return {
            "resolution_m": float(self.resolution_m),
            "shape": [h, w],
            "extent": {
                "x_min": float(self.x_min),
                "x_max": float(self.x_max),
                "y_min": float(self.y_min),
                "y_max": float(self.y_max),
            },
            "cell_to_frame": self.cell_to_frame().tolist(),
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> GridSpec:
        """Inverse of :meth:`to_attrs`; checks that ``shape`` and ``cell_to_frame`` agree."""
        try:
            ext = attrs["extent"]
            grid = cls(
                resolution_m=float(attrs["resolution_m"]),
                x_min=float(ext["x_min"]),
                x_max=float(ext["x_max"]),
                y_min=float(ext["y_min"]),
                y_max=float(ext["y_max"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise BivoError(f"grid attributes are malformed ({err!r}): {attrs!r}") from None
        if "shape" in attrs and list(attrs["shape"]) != list(grid.shape):
            raise BivoError(f"grid attribute shape {attrs['shape']} does not match its extent {ext}")
        if "cell_to_frame" in attrs and not np.allclose(
            np.asarray(attrs["cell_to_frame"], dtype=np.float64), grid.cell_to_frame(), atol=1e-9
        ):
            raise BivoError(f"grid attribute cell_to_frame does not match its extent {ext}")
        return grid


def points_bounds(xy: ArrayLike) -> Bounds | None:
    """Bounds (m) of the finite points ``xy`` [N, 2]; None without one."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return None
    return (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))


def union_bounds(*bounds: Bounds | None) -> Bounds | None:
    """Smallest bounds holding every given one (None ones skipped); None if all are None."""
    given = np.array([b for b in bounds if b is not None], dtype=np.float64).reshape(-1, 4)
    if len(given) == 0:
        return None
    return (float(given[:, 0].min()), float(given[:, 1].min()), float(given[:, 2].max()), float(given[:, 3].max()))


def ego_grid() -> GridSpec:
    """Default ego grid: 1 m cells, x in [-20, 60), y in [-40, 40), ego centre at the origin -> 80x80."""
    return GridSpec(resolution_m=1.0, x_min=-20.0, x_max=60.0, y_min=-40.0, y_max=40.0)


def driver_grid() -> GridSpec:
    """Default driver grid: 1 m cells, x in [0, 30), y in [-10, 10) -> 20x30.

    Its frame has the origin at the centre of the driver's front bumper, heading along +x.
    """
    return GridSpec(resolution_m=1.0, x_min=0.0, x_max=30.0, y_min=-10.0, y_max=10.0)
