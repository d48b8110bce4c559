"""Driver grids in the ego grid: a driver's P(occupied) grid sampled at ego cell centres.

`check_drivers` validates driver grids and their poses; `sample_dense` samples every ego cell,
`sample_windows` only a window around each driver's footprint; `driver_coverage` says which ego
cells some driver grid of their frame covers. All take poses (x, y, yaw) in the ego frame.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from bivo.data.grid import GridSpec


def _as_float(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    """float32 or float64 tensor (others, half precision included, become float32: too coarse)."""
    t = torch.as_tensor(x)
    return t if t.dtype in (torch.float32, torch.float64) else t.to(torch.float32)


def _sample_at(
    driver_probs: torch.Tensor,
    poses: torch.Tensor,
    xs: torch.Tensor,
    ys: torch.Tensor,
    driver_grid: GridSpec,
    sample: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Driver probabilities at ego points on a rows x columns lattice: (p, inside), each [D, R, C].

    ``poses`` [D, 3] = (x, y, yaw) of each driver-grid frame in the ego frame (metres, radians);
    ``xs`` [D or 1, 1, C] and ``ys`` [D or 1, R, 1] are ego-frame x of the columns and y of the
    rows (metres). ``inside`` follows the half-open convention of ``GridSpec.points_to_cells``:
    x in [x_min, x_max), y in (y_min, y_max] of the driver grid.
    """
    d = driver_probs.shape[0]
    h_d, w_d = driver_grid.shape
    # Ego point -> driver frame: p_d = R(yaw)^T (p_ego - t).
    dx = xs - poses[:, 0].view(d, 1, 1)
    dy = ys - poses[:, 1].view(d, 1, 1)
    c = torch.cos(poses[:, 2]).view(d, 1, 1)
    s = torch.sin(poses[:, 2]).view(d, 1, 1)
    # Continuous driver-grid coordinates with cell edges at integers (u along columns, v along rows).
    inv_res = 1.0 / driver_grid.resolution_m
    u = (c * dx + s * dy - driver_grid.x_min) * inv_res
    v = (driver_grid.y_max - (c * dy - s * dx)) * inv_res
    col = torch.floor(u)
    row = torch.floor(v)
    inside = (col >= 0) & (col < w_d) & (row >= 0) & (row < h_d)
    if sample == "nearest":
        flat = (row.clamp(0, h_d - 1) * w_d + col.clamp(0, w_d - 1)).long().view(d, -1)
        p = torch.gather(driver_probs.reshape(d, -1), 1, flat).view(u.shape)
    else:
        # align_corners=False maps [-1, 1] to the outer cell edges, i.e. u in [0, w_d];
        # "border" padding returns the edge cells in the outer half-cell band (inside points only
        # ever need that; outside points are discarded by ``inside``).
        grid = torch.stack((u * (2.0 / w_d) - 1.0, v * (2.0 / h_d) - 1.0), dim=-1)
        p = F.grid_sample(
            driver_probs.unsqueeze(1), grid, mode="bilinear", padding_mode="border", align_corners=False
        ).squeeze(1)
    return p, inside


def _ego_axes(
    ego_grid: GridSpec, rows: torch.Tensor, cols: torch.Tensor, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame y of ``rows`` and x of ``cols`` (integer cell indices), in metres."""
    res = ego_grid.resolution_m
    return ego_grid.y_max - (rows.to(dtype) + 0.5) * res, ego_grid.x_min + (cols.to(dtype) + 0.5) * res


def sample_dense(
    driver_probs: torch.Tensor, poses: torch.Tensor, ego_grid: GridSpec, driver_grid: GridSpec, sample: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(p, inside) [D, H, W] at every ego cell centre."""
    h_e, w_e = ego_grid.shape
    dev = driver_probs.device
    ys, xs = _ego_axes(ego_grid, torch.arange(h_e, device=dev), torch.arange(w_e, device=dev), driver_probs.dtype)
    return _sample_at(driver_probs, poses, xs.view(1, 1, w_e), ys.view(1, h_e, 1), driver_grid, sample)


def sample_windows(
    driver_probs: torch.Tensor, poses: torch.Tensor, ego_grid: GridSpec, driver_grid: GridSpec, sample: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(p, inside, rows, cols) on an n x n window of ego cells around each driver's grid.

    A driver grid covers only its own footprint (600 of the 6400 default ego cells), so `fuse`
    samples a fixed-size window (the footprint's bounding box at any yaw, plus a margin of a cell
    for rounding) instead of the whole ego grid: about 4x less work with the default grids. Cells
    off the ego grid come back with ``inside`` False. ``rows`` [D, n], ``cols`` [D, n]: ego indices.
    """
    d = driver_probs.shape[0]
    dtype, dev = driver_probs.dtype, driver_probs.device
    res = ego_grid.resolution_m
    g = driver_grid
    diag = math.hypot(g.x_max - g.x_min, g.y_max - g.y_min)
    n = math.ceil(diag / res) + 3
    # Driver-grid corners in the ego frame -> the lowest ego column and row whose centre can be inside.
    cx = torch.tensor([g.x_min, g.x_min, g.x_max, g.x_max], dtype=dtype, device=dev)
    cy = torch.tensor([g.y_min, g.y_max, g.y_min, g.y_max], dtype=dtype, device=dev)
    c = torch.cos(poses[:, 2:3])
    s = torch.sin(poses[:, 2:3])
    x_lo = (poses[:, 0:1] + c * cx - s * cy).amin(1)
    y_hi = (poses[:, 1:2] + s * cx + c * cy).amax(1)
    col0 = torch.floor((x_lo - ego_grid.x_min) / res - 0.5).long() - 1
    row0 = torch.floor((ego_grid.y_max - y_hi) / res - 0.5).long() - 1
    steps = torch.arange(n, device=dev)
    rows = row0[:, None] + steps  # [D, n]
    cols = col0[:, None] + steps
    ys, xs = _ego_axes(ego_grid, rows, cols, dtype)
    p, inside = _sample_at(driver_probs, poses, xs.view(d, 1, n), ys.view(d, n, 1), driver_grid, sample)
    h_e, w_e = ego_grid.shape
    on_ego = ((rows >= 0) & (rows < h_e))[:, :, None] & ((cols >= 0) & (cols < w_e))[:, None, :]
    return p, inside & on_ego, rows, cols


def check_drivers(
    driver_probs: torch.Tensor | np.ndarray, poses: torch.Tensor | np.ndarray, driver_grid: GridSpec
) -> tuple[torch.Tensor, torch.Tensor]:
    """(driver_probs, poses) as float tensors on one device, checked: probabilities [D, h, w] in
    [0, 1] on `driver_grid`'s shape, and finite poses [D, 3]."""
    probs = _as_float(driver_probs)
    if probs.dim() != 3 or tuple(probs.shape[1:]) != driver_grid.shape:
        raise ValueError(
            f"driver_probs must be [D, {driver_grid.shape[0]}, {driver_grid.shape[1]}], got {tuple(probs.shape)}"
        )
    pose = torch.as_tensor(poses).to(device=probs.device, dtype=probs.dtype)
    if tuple(pose.shape) != (probs.shape[0], 3):
        raise ValueError(f"poses must be [D, 3] with D = {probs.shape[0]}, got {tuple(pose.shape)}")
    if probs.numel() and not bool(((probs >= 0) & (probs <= 1)).all()):
        raise ValueError("driver_probs must be probabilities in [0, 1] (no NaN)")
    if not bool(torch.isfinite(pose).all()):
        raise ValueError("poses must be finite")
    return probs, pose


def driver_coverage(
    poses: torch.Tensor | np.ndarray,
    frame_index: torch.Tensor | np.ndarray,
    num_frames: int,
    ego_grid: GridSpec,
    driver_grid: GridSpec,
) -> torch.Tensor:
    """bool [B, H, W]: ego cells whose centre is inside at least one driver grid of their frame.

    ``poses`` [D, 3] (metres, radians, ego frame) and ``frame_index`` [D] (0..B-1) as in `fuse`;
    the same cells that `fuse` lets drivers inform (and where "relative" mode adds the prior).
    """
    pose = _as_float(poses)
    h_e, w_e = ego_grid.shape
    out = torch.zeros(num_frames * h_e * w_e + 1, dtype=torch.bool, device=pose.device)
    d = pose.shape[0]
    if d:
        zeros = torch.zeros((d, *driver_grid.shape), dtype=pose.dtype, device=pose.device)
        _, inside, rows, cols = sample_windows(zeros, pose, ego_grid, driver_grid, "nearest")
        index = torch.as_tensor(frame_index, device=pose.device).long()
        flat = index.view(-1, 1, 1) * (h_e * w_e) + rows[:, :, None] * w_e + cols[:, None, :]
        out[torch.where(inside, flat, num_frames * h_e * w_e).view(-1)] = True
    return out[:-1].view(num_frames, h_e, w_e)
