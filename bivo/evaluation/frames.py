"""The replay's frames as the methods see them: :class:`FrameBatch` (B frames in the ego frame at t, padded;
:func:`collate` builds it) and :class:`AgentSet` (the agents, with weights, of the planner's collision term)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor


@dataclass
class FrameBatch:
    """B frames as the planner and the occlusion models see them (ego frame at t; m, rad).

    ``ego_state`` [B, 7] (x = y = yaw = 0 at the ego's own pose), ``goal`` [B, 7] the true ego
    state at t+T, ``lanes`` [B, L, P, 3] / ``lanes_mask`` [B, L, P]. Agents, padded to N:
    ``agents_xy`` [B, N, K, 2] positions at t, t+dt, ..., t+T (K = 11) with ``agents_mask``
    [B, N, K] (False for padding and unknown states), ``agents_state`` [B, N, 7] at t,
    ``agents_size`` [B, N, 2] (width, length), ``agents_category`` [B, N] long,
    ``agents_visible`` [B, N] bool (line of sight from the ego), ``agents_valid`` [B, N] (False:
    padding), ``agents_instance`` [B, N] long (instance rows, -1 padding). Grids on the ego grid:
    ``obs_ogm`` [B, H, W] uint8 codes, ``road`` [B, C, H, W] uint8, ``fused`` [B, H, W] float
    (M_ego) or None. ``frame`` [B] and ``scene`` [B] long are the cache rows of the logged frames.
    """

    ego_state: Tensor
    goal: Tensor
    lanes: Tensor
    lanes_mask: Tensor
    agents_xy: Tensor
    agents_mask: Tensor
    agents_state: Tensor
    agents_size: Tensor
    agents_category: Tensor
    agents_visible: Tensor
    agents_valid: Tensor
    agents_instance: Tensor
    obs_ogm: Tensor
    road: Tensor
    fused: Tensor | None
    frame: Tensor
    scene: Tensor
    extra: dict[str, Tensor] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.ego_state.shape[0])

    @property
    def visible_mask(self) -> Tensor:
        """[B, N, K]: the states of visible agents (what a non-oracle planner may use)."""
        return self.agents_mask & self.agents_visible[..., None]

    @property
    def hidden(self) -> Tensor:
        """[B, N] bool: real agents that are not visible."""
        return self.agents_valid & ~self.agents_visible

    @property
    def hidden_mask(self) -> Tensor:
        """[B, N, K]: the states of hidden agents."""
        return self.agents_mask & self.hidden[..., None]

    def model_inputs(self) -> dict[str, Tensor]:
        """The dict an occlusion model samples from (``bivo.evaluation.methods.OcclusionModel``).

        The grids ``obs_ogm`` (codes 0 free, 1 occupied, 2 occluded), ``road`` and ``fused``
        (``fused/ego_ogm``, M_ego, where the cache has it), ``lanes``/``lanes_mask``, the ego
        state and the visible agents (``visible_*``). Keys starting with ``truth_`` hold the
        hidden agents too; only test doubles may read them.
        """
        out = {
            "obs_ogm": self.obs_ogm,
            "road": self.road,
            "lanes": self.lanes,
            "lanes_mask": self.lanes_mask,
            "ego_state": self.ego_state,
            "visible_xy": self.agents_xy,
            "visible_mask": self.visible_mask,
            "visible_state": self.agents_state,
            "visible_size": self.agents_size,
            "visible_category": self.agents_category,
            "visible_valid": self.agents_valid & self.agents_visible,
            "frame": self.frame,
            # Test doubles only: the truth, hidden agents included.
            "truth_xy": self.agents_xy,
            "truth_mask": self.agents_mask,
            "truth_visible": self.agents_visible,
            "truth_valid": self.agents_valid,
            "truth_category": self.agents_category,
        }
        if self.fused is not None:
            out["fused"] = self.fused
        out.update(self.extra)
        return out


@dataclass
class AgentSet:
    """Agents of the collision term: ``xy`` [B, M, K, 2], ``mask`` [B, M, K], ``weight`` [B, M].

    ``samples_xy`` [B, S, K, 2] / ``samples_mask`` [B, S, K]: the sampled occluded trajectories
    among them (for figures), or None.
    """

    xy: Tensor
    mask: Tensor
    weight: Tensor
    samples_xy: Tensor | None = None
    samples_mask: Tensor | None = None


def collate(items: Sequence[dict], dtype: torch.dtype, device: str | torch.device) -> FrameBatch:
    """Frame dicts of :meth:`LoggedScenes.frame_data` -> one padded :class:`FrameBatch`."""
    b = len(items)
    n = max((len(it["agents_state"]) for it in items), default=0)
    k = items[0]["agents_xy"].shape[1] if n else 11
    for it in items:
        if len(it["agents_state"]):
            k = it["agents_xy"].shape[1]
            break
    xy = np.zeros((b, n, k, 2))
    mask = np.zeros((b, n, k), bool)
    state = np.zeros((b, n, 7))
    size = np.zeros((b, n, 2))
    cat = np.zeros((b, n), np.int64)
    vis = np.zeros((b, n), bool)
    valid = np.zeros((b, n), bool)
    inst = np.full((b, n), -1, np.int64)
    for j, it in enumerate(items):
        m = len(it["agents_state"])
        xy[j, :m] = it["agents_xy"]
        mask[j, :m] = it["agents_mask"]
        state[j, :m] = it["agents_state"]
        size[j, :m] = it["agents_size"]
        cat[j, :m] = it["agents_category"]
        vis[j, :m] = it["agents_visible"]
        valid[j, :m] = True
        inst[j, :m] = it["agents_instance"]

    def f(x):
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

    def t(x, dt=None):
        return torch.as_tensor(np.asarray(x), dtype=dt, device=device)

    has_fused = all(it["fused"] is not None for it in items)
    return FrameBatch(
        ego_state=f(np.stack([it["ego_state"] for it in items])),
        goal=f(np.stack([it["goal"] for it in items])),
        lanes=f(np.stack([it["lanes"] for it in items])),
        lanes_mask=t(np.stack([it["lanes_mask"] for it in items]), torch.bool),
        agents_xy=f(xy),
        agents_mask=t(mask, torch.bool),
        agents_state=f(state),
        agents_size=f(size),
        agents_category=t(cat, torch.long),
        agents_visible=t(vis, torch.bool),
        agents_valid=t(valid, torch.bool),
        agents_instance=t(inst, torch.long),
        obs_ogm=t(np.stack([it["obs_ogm"] for it in items]), torch.uint8),
        road=t(np.stack([it["road"] for it in items]), torch.uint8),
        fused=t(np.stack([it["fused"] for it in items]), torch.float32) if has_fused else None,
        frame=t([it["frame"] for it in items], torch.long),
        scene=t([it["scene"] for it in items], torch.long),
    )
