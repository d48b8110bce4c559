"""Road rasters: each map rasterized once, cropped per frame with one affine warp.

A :class:`MapRaster` holds the map canvas (world frame, metres) at a fine resolution, with the
road layers packed as the bits of ONE ``uint8`` per pixel (bit ``i`` = ``layers[i]``, so at
most 8 layers). A fine pixel is set when its centre lies inside the layer's geometry (an exact
scanline fill). A crop is one ``cv2.warpAffine`` (nearest neighbour) of the packed image into
the cells of a :class:`~bivo.data.grid.GridSpec` placed at an ego pose, then an unpack to
``uint8 [C, H, W]`` of 0/1: each cell takes the fine pixel nearest to its centre.

Regions. The canvas is the bounding box of the map's geometry (the *map canvas*). A raster can
hold only a window of it: ``region`` (world bounds of the points it will be read at, e.g.
:func:`crop_bounds` of the scenes' crops) keeps the map-canvas pixels within one pixel of the
region. The window lies on the map canvas's pixel lattice and its pixels are computed in map-
canvas pixel coordinates (the same arithmetic as for the whole canvas, then offset by whole
pixels), so every read inside the region gives what the whole canvas gives; a read of a
map-canvas pixel outside the window gives 0.

Resolution and memory. The default canvas resolution is 0.25 m (a divisor of the 1 m ego
cells): a cell then reads the map at most ~0.18 m (half a fine pixel's diagonal) from its
centre, well under a cell. Memory is one byte per fine pixel: real nuScenes maps span at most
about 2980 x 2120 m (boston-seaport: ~101 MB at 0.25 m, ~25 MB at 0.5 m) and 3230 x 3690 m
(singapore-queenstown: ~190 MB / ~48 MB); the canvas is the bounding box of the map's own
geometry, so it is usually smaller. Building needs little more (one polygon's bounding box
at a time). After the build the array is only read, so forked workers share its pages.

Geometry comes from the devkit (``NuScenesMap.extract_polygon`` / ``extract_line``), with the
layer semantics of ``NuScenesMapExplorer.get_map_mask``: ``drivable_area`` takes every polygon
of each record; the other polygon layers take their record's polygon, skipped when shapely
finds it invalid (as the devkit does); ``lane`` is lane records only (no lane connectors).
Holes are empty. Overlapping polygons of one layer are united (the devkit instead clears a
polygon's holes over earlier polygons; nuScenes holes rarely overlap other polygons).

Lines. ``get_map_mask`` draws lines with ``cv2.polylines(..., thickness=2)`` on pixel
coordinates truncated to integers. Measured over all directions, that stroke covers 3.0 canvas
pixels across a line on average (2.7 to 3.4 depending on the line's angle), with round caps.
We draw a line as the set of points within ``line_width_m / 2`` of it (its round-capped
buffer, filled like a polygon); the default ``line_width_m = 3.0`` gives the devkit's stroke
at 1 m cells. For a grid of resolution r, pass ``3 * r`` to match the devkit there.

Devkit orientation (checked numerically in tests/test_raster.py): ``get_map_mask(patch_box=
(xc, yc, h, w), patch_angle_deg, layers, canvas_size=(H, W))`` returns [C, H, W] whose columns
run along the patch's own x axis and whose rows run along its own y axis *upwards* (row 0 at
the patch's smallest y), and ``patch_angle`` turns the patch counter-clockwise from the world
x axis (0 = axes aligned with the world's, not "north"); h is the patch's y extent, w its x
extent. So our grid is the devkit's mask flipped upside down (:func:`devkit_mask_to_grid`) for
the patch of :func:`devkit_patch`. The devkit's pixel centres sit half a cell off ours (at
integer canvas coordinates, i.e. at (x_min + col, y_min + row) in patch metres) and its
cv2.fillPoly also fills the pixels a polygon's edges touch, so its polygons come out about
half a cell wider on every side; the two agree exactly away from polygon edges.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import cv2
import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from bivo.data.geometry import se2_matrix
from bivo.data.grid import Bounds, GridSpec

#: Road channels of the cache, in order (bit i of a packed pixel is channel i).
ROAD_LAYERS: tuple[str, ...] = (
    "drivable_area",
    "lane",
    "ped_crossing",
    "walkway",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "stop_line",
)
POLYGON_LAYERS: frozenset[str] = frozenset(
    {"drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
     "carpark_area"}
)
LINE_LAYERS: frozenset[str] = frozenset({"road_divider", "lane_divider"})

DEFAULT_RESOLUTION_M = 0.25
#: Width (m) of drawn lines: the devkit's 2-px cv2 stroke covers 3.0 px across on average.
DEVKIT_LINE_WIDTH_M = 3.0

_LONG_SPAN_PX = 256  # spans at least this long are filled as slices
_CHUNK_SPANS = 1 << 15  # short spans filled per numpy call (at most 8M pixels)
_BATCH_CROSSINGS = 1 << 20  # row crossings computed per batch of polygons (~80 MB of temporaries)
_MAX_CANVAS_PX = 32767  # cv2.warpAffine addresses source pixels with int16 coordinates
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # (col, row) <-> (row, col)


def devkit_patch(
    pose_xyyaw_world: ArrayLike, grid: GridSpec
) -> tuple[tuple[float, float, float, float], float, tuple[int, int]]:
    """``(patch_box, patch_angle_deg, canvas_size)`` of ``get_map_mask`` covering ``grid`` at a pose.

    ``patch_box = (x_center, y_center, height, width)`` in world metres: the grid's centre moved
    to the world, height = its y extent, width = its x extent; the angle is the pose yaw in
    degrees; the canvas is the grid's (H, W). Flip the result with :func:`devkit_mask_to_grid`.
    """
    x, y, yaw = (float(v) for v in np.asarray(pose_xyyaw_world, dtype=np.float64).reshape(3))
    cx = 0.5 * (grid.x_min + grid.x_max)
    cy = 0.5 * (grid.y_min + grid.y_max)
    c, s = math.cos(yaw), math.sin(yaw)
    box = (x + c * cx - s * cy, y + s * cx + c * cy, grid.y_max - grid.y_min, grid.x_max - grid.x_min)
    return box, math.degrees(yaw), grid.shape


def devkit_mask_to_grid(mask: NDArray[Any]) -> NDArray[Any]:
    """A ``get_map_mask`` result [..., H, W] (rows upwards) in our orientation (row 0 at y_max)."""
    return np.ascontiguousarray(mask[..., ::-1, :])


def _to_px(xy: NDArray[np.float64], canvas: GridSpec) -> NDArray[np.float64]:
    """World xy [K, 2] -> continuous canvas (col, row) [K, 2], pixel centres at integers."""
    col = (xy[:, 0] - canvas.x_min) / canvas.resolution_m - 0.5
    row = (canvas.y_max - xy[:, 1]) / canvas.resolution_m - 0.5
    return np.stack([col, row], axis=1)


def _polygons_of(geom: BaseGeometry) -> Iterable[Polygon]:
    if geom.is_empty:
        return ()
    if isinstance(geom, Polygon):
        return (geom,)
    return (g for g in getattr(geom, "geoms", ()) if isinstance(g, Polygon) and not g.is_empty)


def _fill_many(packed: NDArray[np.uint8], geoms: Iterable[BaseGeometry], canvas: GridSpec, bit: int,
               offset: tuple[int, int] = (0, 0)) -> None:
    """Set ``bit`` of the pixels of ``packed`` whose centre lies inside any polygon of ``geoms`` (world).

    ``packed`` is the window of ``canvas`` whose first pixel is (row, col) = ``offset`` of the
    canvas; pixel coordinates are computed on the whole canvas, then offset by whole pixels.

    An exact scanline fill: each pixel row's centre line is crossed with every ring edge (rows
    half-open in y, so a vertex counts once); sorted along the row, crossings pair up into the
    spans inside the polygon (even-odd rule per polygon, so holes stay out and overlapping
    polygons both count), and a span holds the pixels whose centre x is in [x_in, x_out). The
    work is the polygons' area in pixels, not their bounding boxes'. All polygons of a call are
    done together, in batches of about ``_BATCH_CROSSINGS`` row crossings (a real map's layer has
    thousands of small polygons). cv2.fillPoly is not used because it also fills pixels that an
    edge merely touches (up to one pixel outside the polygon).
    """
    h, w = packed.shape
    row0, col0 = offset
    flat = packed.reshape(-1)
    value = np.uint8(1 << bit)
    polys = [p for g in geoms for p in _polygons_of(g)]
    if not polys:
        return
    rings, ring_poly = shapely.get_rings(np.asarray(polys, dtype=object), return_index=True)
    coords, ring_of = shapely.get_coordinates(rings, return_index=True)
    px = _to_px(coords.astype(np.float64), canvas)
    same = ring_of[1:] == ring_of[:-1]  # consecutive points of one (closed) ring make an edge
    p0, p1 = px[:-1][same], px[1:][same]
    edge_poly = ring_poly[ring_of[:-1][same]]
    y_lo, y_hi = np.minimum(p0[:, 1], p1[:, 1]), np.maximum(p0[:, 1], p1[:, 1])
    first_all = np.maximum(np.ceil(y_lo), row0).astype(np.int64)  # rows r with y_lo <= r < y_hi
    last_all = np.minimum(np.ceil(y_hi) - 1, row0 + h - 1).astype(np.int64)
    n_all = np.maximum(last_all - first_all + 1, 0)
    per_poly = np.bincount(edge_poly, weights=n_all, minlength=len(polys))
    # Batches of whole polygons (edges are in polygon order).
    cuts = [0]
    acc = 0.0
    for i, c in enumerate(per_poly.tolist()):
        if acc and acc + c > _BATCH_CROSSINGS:
            cuts.append(i)
            acc = 0.0
        acc += c
    cuts.append(len(polys))
    edge_start = np.searchsorted(edge_poly, cuts)
    for e0, e1 in zip(edge_start[:-1].tolist(), edge_start[1:].tolist()):
        n = n_all[e0:e1]
        total = int(n.sum())
        if total == 0:
            continue
        edge = np.repeat(np.arange(e0, e1), n)
        rows = first_all[edge] + np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        a, b = p0[edge], p1[edge]
        x = a[:, 0] + (rows - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        order = np.lexsort((x, rows, edge_poly[edge]))
        rows, x = rows[order], x[order]
        # Every closed ring crosses a row an even number of times, so pairs never straddle rows
        # (nor polygons).
        c0 = np.clip(np.ceil(x[0::2]), col0, col0 + w).astype(np.int64) - col0
        c1 = np.clip(np.ceil(x[1::2]), col0, col0 + w).astype(np.int64) - col0
        span_rows = rows[0::2] - row0
        length = np.maximum(c1 - c0, 0)
        starts = span_rows * w + c0
        # Long spans (a drivable area's) are cheapest as slices; short ones (lines, crossings)
        # as one fancy-indexed update per chunk, which bounds the index temporaries.
        long = length >= _LONG_SPAN_PX
        for s0, ln in zip(starts[long].tolist(), length[long].tolist()):
            view = flat[s0 : s0 + ln]
            view |= value
        starts, length = starts[~long & (length > 0)], length[~long & (length > 0)]
        for lo in range(0, len(length), _CHUNK_SPANS):
            ln = length[lo : lo + _CHUNK_SPANS]
            idx = np.repeat(starts[lo : lo + _CHUNK_SPANS] - (np.cumsum(ln) - ln), ln) + np.arange(int(ln.sum()))
            flat[idx] |= value


def _canvas_for(geoms: Iterable[BaseGeometry], resolution_m: float, pad_m: float) -> GridSpec:
    """Smallest grid of ``resolution_m`` cells, aligned to multiples of it, holding all ``geoms``."""
    bounds = np.array([g.bounds for g in geoms if not g.is_empty], dtype=np.float64).reshape(-1, 4)
    if len(bounds) == 0:
        bounds = np.zeros((1, 4))
    lo = bounds[:, :2].min(axis=0) - pad_m
    hi = bounds[:, 2:].max(axis=0) + pad_m
    r = resolution_m
    x0, y0 = math.floor(lo[0] / r) * r, math.floor(lo[1] / r) * r
    nx, ny = max(1, math.ceil((hi[0] - x0) / r)), max(1, math.ceil((hi[1] - y0) / r))
    if nx >= _MAX_CANVAS_PX or ny >= _MAX_CANVAS_PX:
        raise ValueError(
            f"map canvas of {nx} x {ny} pixels at {resolution_m} m exceeds cv2's {_MAX_CANVAS_PX}-pixel "
            f"limit; use a coarser resolution_m"
        )
    return GridSpec(resolution_m=r, x_min=x0, x_max=x0 + nx * r, y_min=y0, y_max=y0 + ny * r)


def crop_bounds(poses: ArrayLike, grid: GridSpec) -> Bounds | None:
    """World bounds (m) of the cell centres of ``grid`` placed at every world pose of ``poses`` [N, 3].

    The points a crop reads the map at (:meth:`MapRaster.crop_packed_many`); pass them as a
    raster's ``region``. The extreme centres are the four corner cells'. None without a finite pose.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    poses = poses[np.isfinite(poses).all(axis=1)]
    if len(poses) == 0:
        return None
    h, w = grid.shape
    corners = grid.cell_to_frame() @ np.array([[0, 0, h - 1, h - 1], [0, w - 1, 0, w - 1], [1, 1, 1, 1]], float)
    xy = se2_matrix(poses[:, 0], poses[:, 1], poses[:, 2]) @ corners  # [N, 3, 4] world (x, y, 1)
    return (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))


class MapRaster:
    """One map's road layers as a packed bit raster (world frame), cropped per frame.

    ``packed`` is uint8 [Hc, Wc] on ``canvas`` (a GridSpec in world metres: row 0 at the
    canvas's y_max, column 0 at its x_min); bit i holds ``layers[i]``. ``canvas`` is the window
    of ``map_canvas`` (the whole map's) whose first pixel is (row, col) = ``offset`` there; the
    default is the whole map canvas. Picklable.
    """

    def __init__(
        self,
        packed: NDArray[np.uint8],
        canvas: GridSpec,
        layers: Sequence[str],
        line_width_m: float = DEVKIT_LINE_WIDTH_M,
        map_name: str = "",
        map_canvas: GridSpec | None = None,
        offset: tuple[int, int] = (0, 0),
    ) -> None:
        if len(layers) > 8:
            raise ValueError(f"a packed raster holds at most 8 layers, got {len(layers)}: {list(layers)}")
        if packed.dtype != np.uint8 or packed.shape != canvas.shape:
            raise ValueError(f"packed must be uint8 of shape {canvas.shape}, got {packed.dtype} {packed.shape}")
        map_canvas = canvas if map_canvas is None else map_canvas
        row0, col0 = (int(v) for v in offset)
        (h, w), (mh, mw) = canvas.shape, map_canvas.shape
        if canvas.resolution_m != map_canvas.resolution_m or not (0 <= row0 <= mh - h and 0 <= col0 <= mw - w):
            raise ValueError(f"canvas {canvas} is no window at {offset} of map canvas {map_canvas}")
        self.packed = np.ascontiguousarray(packed)
        self.canvas = canvas
        self.map_canvas = map_canvas
        self.offset = (row0, col0)
        self.layers = tuple(layers)
        self.line_width_m = float(line_width_m)
        self.map_name = map_name
        self._bits = np.arange(len(self.layers), dtype=np.uint8)[:, None, None]
        # (col, row) of the held window, with pixel centres integral, from world (x, y): the map
        # canvas's, offset by whole pixels (so reads match the whole canvas's).
        self._px_from_world = _SWAP @ map_canvas.frame_to_cell()

    def __repr__(self) -> str:
        h, w = self.canvas.shape
        mh, mw = self.map_canvas.shape
        of = "" if (h, w) == (mh, mw) else f" of {mw} x {mh}"
        return (f"MapRaster({self.map_name!r}, {len(self.layers)} layers, {w} x {h} px{of} at "
                f"{self.canvas.resolution_m} m, {self.nbytes / 2**20:.1f} MiB)")

    def holds(self, region: Bounds | None) -> bool:
        """Whether every read within world ``region`` (m) gives what the whole map canvas gives."""
        r0, c0, h, w = self.map_canvas.window(region, margin_cells=1)
        (hr, hc), (hh, hw) = self.offset, self.canvas.shape
        return hr <= r0 and hc <= c0 and r0 + h <= hr + hh and c0 + w <= hc + hw

    @property
    def nbytes(self) -> int:
        """Bytes held by the raster."""
        return int(self.packed.nbytes)

    @classmethod
    def from_geometries(
        cls,
        geometries: Mapping[str, Sequence[BaseGeometry]],
        layers: Sequence[str] = ROAD_LAYERS,
        resolution_m: float = DEFAULT_RESOLUTION_M,
        line_width_m: float = DEVKIT_LINE_WIDTH_M,
        map_name: str = "",
        region: Bounds | None = None,
    ) -> MapRaster:
        """Rasterize world-frame shapely geometries per layer (polygons filled, lines stroked).

        Layers in :data:`LINE_LAYERS` are drawn as the ``line_width_m`` wide round-capped
        buffer of their lines; every other layer takes polygons. A layer missing from
        ``geometries`` is empty. ``region`` (world bounds, m): hold only the map-canvas pixels
        within one pixel of it (:meth:`GridSpec.window`); None: the whole map canvas.
        """
        if len(layers) > 8:
            raise ValueError(f"a packed raster holds at most 8 layers, got {len(layers)}: {list(layers)}")
        if not (resolution_m > 0 and math.isfinite(resolution_m)):
            raise ValueError(f"resolution_m must be a positive number, got {resolution_m}")
        half = 0.5 * float(line_width_m)
        shapes: dict[str, NDArray[np.object_]] = {}
        for name in layers:
            geoms = np.asarray([g for g in geometries.get(name, ()) if g is not None], dtype=object)
            geoms = geoms[~shapely.is_empty(geoms)] if len(geoms) else geoms
            if name in LINE_LAYERS and len(geoms):
                geoms = shapely.buffer(geoms, half)
            shapes[name] = geoms
        map_canvas = _canvas_for((g for gs in shapes.values() for g in gs), resolution_m, pad_m=2 * resolution_m)
        window = map_canvas.window(region, margin_cells=1)
        canvas = map_canvas.subgrid(window)
        # Geometry away from the window sets none of its pixels (a pixel is set only where its
        # centre is inside; one pixel of slack for rounding).
        lo_x, lo_y = canvas.x_min - resolution_m, canvas.y_min - resolution_m
        hi_x, hi_y = canvas.x_max + resolution_m, canvas.y_max + resolution_m
        packed = np.zeros(canvas.shape, np.uint8)
        for bit, name in enumerate(layers):
            geoms = shapes[name]
            if region is not None and len(geoms):
                b = shapely.bounds(geoms)
                geoms = geoms[(b[:, 0] <= hi_x) & (b[:, 2] >= lo_x) & (b[:, 1] <= hi_y) & (b[:, 3] >= lo_y)]
            _fill_many(packed, geoms, map_canvas, bit, offset=window[:2])
        return cls(packed, canvas, layers, line_width_m, map_name, map_canvas=map_canvas, offset=window[:2])

    @classmethod
    def from_nusc_map(
        cls,
        nusc_map: Any,
        layers: Sequence[str] = ROAD_LAYERS,
        resolution_m: float = DEFAULT_RESOLUTION_M,
        line_width_m: float = DEVKIT_LINE_WIDTH_M,
        region: Bounds | None = None,
    ) -> MapRaster:
        """Build from a devkit ``NuScenesMap`` (its polygons and lines), once per map.

        ``region``: as for :meth:`from_geometries` (world bounds, m; None: the whole map).
        """
        unknown = [name for name in layers if name not in POLYGON_LAYERS | LINE_LAYERS]
        if unknown:
            raise ValueError(
                f"unknown map layers {unknown}; expected some of {sorted(POLYGON_LAYERS | LINE_LAYERS)}"
            )
        geometries = map_geometries(nusc_map, layers)
        return cls.from_geometries(geometries, layers, resolution_m, line_width_m,
                                   map_name=getattr(nusc_map, "map_name", ""), region=region)

    def _warp_matrices(self, poses: NDArray[np.float64], grid: GridSpec) -> NDArray[np.float64]:
        """[N, 2, 3] affines taking output (col, row) to canvas (col, row), for cv2's inverse map."""
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must be [N, 3] (x, y, yaw), got shape {poses.shape}")
        if not np.isfinite(poses).all():
            raise ValueError("poses must be finite")
        world_from_ego = se2_matrix(poses[:, 0], poses[:, 1], poses[:, 2])
        m = self._px_from_world @ world_from_ego @ (grid.cell_to_frame() @ _SWAP)
        m[:, 0, 2] -= self.offset[1]
        m[:, 1, 2] -= self.offset[0]
        return m[:, :2, :]

    def crop_packed_many(self, poses: ArrayLike, grid: GridSpec) -> NDArray[np.uint8]:
        """Packed crops uint8 [N, H, W] (bit i = ``layers[i]``) of ``grid`` at world ``poses`` [N, 3].

        Cells outside the canvas are 0 (the whole map canvas's pixels only where the held window
        covers the poses' :func:`crop_bounds`).
        """
        poses = np.asarray(poses, dtype=np.float64)
        if poses.size == 0:
            poses = poses.reshape(0, 3)
        mats = self._warp_matrices(poses, grid)
        h, w = grid.shape
        out = np.empty((len(poses), h, w), np.uint8)
        for i, m in enumerate(mats):
            cv2.warpAffine(self.packed, m, (w, h), dst=out[i],
                           flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out

    def layer_at(self, xy_world: ArrayLike, layer: str) -> NDArray[np.bool_]:
        """bool [N]: world points ``xy_world`` [N, 2] (m) whose canvas pixel has ``layer`` set.

        The pixel is the one containing the point (found on the map canvas); points off the held
        canvas are outside every layer.
        """
        if layer not in self.layers:
            raise ValueError(f"layer {layer!r} is not in this raster ({', '.join(self.layers)})")
        rows, cols, on_map = self.map_canvas.points_to_cells(np.asarray(xy_world, dtype=np.float64).reshape(-1, 2))
        rows, cols = rows - self.offset[0], cols - self.offset[1]
        h, w = self.canvas.shape
        inside = on_map & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        bit = np.uint8(1 << self.layers.index(layer))
        out = np.zeros(len(rows), bool)
        out[inside] = (self.packed[rows[inside], cols[inside]] & bit) != 0
        return out

    def unpack(self, packed: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Packed [..., H, W] -> uint8 0/1 [..., C, H, W] in the order of ``layers``."""
        return (packed[..., None, :, :] >> self._bits) & np.uint8(1)

    def crop(self, pose_xyyaw_world: ArrayLike, grid: GridSpec) -> NDArray[np.uint8]:
        """Layers uint8 0/1 [C, H, W] of ``grid`` placed at the ego pose (world x, y in m, yaw in rad)."""
        pose = np.asarray(pose_xyyaw_world, dtype=np.float64).reshape(1, 3)
        return self.unpack(self.crop_packed_many(pose, grid)[0])

    def crop_many(self, poses: ArrayLike, grid: GridSpec) -> NDArray[np.uint8]:
        """Layers uint8 0/1 [N, C, H, W] of ``grid`` at each world pose of ``poses`` [N, 3]."""
        return self.unpack(self.crop_packed_many(poses, grid))


def map_geometries(nusc_map: Any, layers: Sequence[str] = ROAD_LAYERS) -> dict[str, list[BaseGeometry]]:
    """World-frame shapely polygons (polygon layers) or lines (line layers) of a devkit map.

    The records and rules of the devkit's ``get_map_mask`` (see the module docstring).
    """
    out: dict[str, list[BaseGeometry]] = {}
    for name in layers:
        records = getattr(nusc_map, name)
        if name == "drivable_area":
            out[name] = [nusc_map.extract_polygon(t) for rec in records for t in rec["polygon_tokens"]]
        elif name in LINE_LAYERS:
            out[name] = [g for rec in records if len((g := nusc_map.extract_line(rec["line_token"])).coords) >= 2]
        else:
            # As the devkit's get_map_mask: invalid polygons of these layers are left out.
            out[name] = [p for rec in records if (p := nusc_map.extract_polygon(rec["polygon_token"])).is_valid]
    return out


__all__ = [
    "DEFAULT_RESOLUTION_M",
    "DEVKIT_LINE_WIDTH_M",
    "LINE_LAYERS",
    "POLYGON_LAYERS",
    "ROAD_LAYERS",
    "MapRaster",
    "crop_bounds",
    "devkit_patch",
    "devkit_mask_to_grid",
    "map_geometries",
]
