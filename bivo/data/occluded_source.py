"""`OccludedSource`: the block source of `GeneratorDataModule` (`bivo.data.datamodules`).

Occluded trajectories read in blocks of chunk-aligned frame runs, each frame's grids read
once per block and sent once per batch (with a per-row `grid_index`); `finish` widens them
to the generator's float32 batch on the batch's device.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from bivo.data.block_rows import Batch, Block, BlockSource, Parts, as_float32, empty_like_on, merged, read_all, take
from bivo.data.encoding import conditioning_grid, obs_probability, road_input


class OccludedSource(BlockSource):
    """Occluded trajectories with the grids of their frames (see `GeneratorDataModule`).

    A block is the occluded rows of a chunk-aligned run of frames (as many frames as the
    largest frame chunk of the grids read), so one read of each frame grid serves all the
    rows of that frame. Per-row data that is small (agent, frame, category, state at t) is
    held in memory from setup; futures and frame grids are read per block (`read_blocks`).
    """

    def __init__(
        self,
        location: str,
        occ_agent: np.ndarray,
        occ_frame: np.ndarray,
        occ_category: np.ndarray,
        occ_state: np.ndarray,
        frame_bounds: np.ndarray,
        conditioning: str,
        storage_options: dict[str, Any] | None = None,
        occ_class: np.ndarray | None = None,
    ) -> None:
        super().__init__(location, storage_options)
        self.occ_agent, self.occ_frame = occ_agent, occ_frame
        self.occ_category, self.occ_state = occ_category, occ_state
        #: Road-user class code of each row (`ROAD_USER_CLASSES`; -1: not a road user).
        self.occ_class = np.zeros(len(occ_agent), np.int64) if occ_class is None else occ_class
        self._bounds = frame_bounds
        self.conditioning = conditioning

    @property
    def n_rows(self) -> int:
        return len(self.occ_agent)

    def bounds(self) -> np.ndarray:
        return self._bounds

    def read_blocks(self, spans: Sequence[tuple[int, int]]) -> list[Block]:
        """The occluded rows of each span with the grids of their frames, each frame read once.

        The blocks read together share their arrays (`Block.whole`, and one `shared` array per
        grid for all their frames); `rows["frame_local"]` indexes those grids. Grids stay as
        stored (road codes, obs_ogm codes); `finish` turns them into probabilities on the
        batch's device.
        """
        future = self.array("agents/future")
        names = {"road": "frames/road", "obs_ogm": "frames/obs_ogm"}
        if self.conditioning == "fused":
            names["ego_ogm"] = "fused/ego_ogm"
        frames = [(int(self.occ_frame[s]), int(self.occ_frame[e - 1]) + 1) for s, e in spans]
        f_off = np.cumsum([0] + [f1 - f0 for f0, f1 in frames]).tolist()
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("row", "agent", "frame", "frame_local")}
        jobs, agent_futures = [], []  # every read of the blocks, issued at once below
        for (s, e), (f0, _), off in zip(spans, frames, f_off):
            agent, frame = self.occ_agent[s:e], self.occ_frame[s:e]
            a0, a1 = int(agent[0]), int(agent[-1]) + 1  # occluded rows are in agent order
            parts["row"].append(np.arange(s, e, dtype=np.int64))
            parts["agent"].append(agent)
            parts["frame"].append(frame)
            parts["frame_local"].append(frame - f0 + off)
            agent_futures.append(np.empty((a1 - a0, *future.shape[1:]), future.dtype))
            jobs.append((future, a0, a1, agent_futures[-1]))
        shared = {}
        for name, path in names.items():
            array = self.array(path)
            shared[name] = out = np.empty((f_off[-1], *array.shape[1:]), array.dtype)
            jobs += [(array, f0, f1, out[off : off + f1 - f0]) for (f0, f1), off in zip(frames, f_off)]
        read_all(jobs)
        whole = {k: np.concatenate(v) for k, v in parts.items()}
        whole["future"] = np.concatenate([f[agent - agent[0]] for f, agent in zip(agent_futures, parts["agent"])])
        for k, a in (("category", self.occ_category), ("cls", self.occ_class), ("state", self.occ_state)):
            whole[k] = np.concatenate([a[s:e] for s, e in spans])
        offsets = np.cumsum([0] + [e - s for s, e in spans]).tolist()
        return [Block({k: v[o : o + e - s] for k, v in whole.items()}, shared, whole, o)
                for (s, e), o in zip(spans, offsets)]

    def collate(self, parts: Parts) -> Batch:
        def rows(name: str) -> torch.Tensor:
            return torch.from_numpy(take(merged(parts, name)))

        # Each frame's grids once per batch (a frame has several rows), with each row's index into
        # them: the loader moves the bytes it decoded, not one copy per row; `finish` expands.
        # Consecutive parts of blocks read together share their grids: one gather for them.
        groups: list[tuple[dict[str, np.ndarray], list[np.ndarray]]] = []
        for b, i in parts:
            local = b.rows["frame_local"][i]
            if groups and groups[-1][0] is b.shared:
                groups[-1][1].append(local)
            else:
                groups.append((b.shared, [local]))
        frames, index, n = [], [], 0
        for grids_of, locals_ in groups:
            local, inverse = np.unique(np.concatenate(locals_), return_inverse=True)
            frames.append((grids_of, local))
            index.append(inverse + n)
            n += len(local)

        def grids(name: str) -> torch.Tensor:
            return torch.from_numpy(take([(g[name], local) for g, local in frames]))

        batch = {k: rows(k) for k in ("state", "future", "category", "cls", "frame", "row", "agent")}
        batch["grid_index"] = torch.from_numpy(np.concatenate(index).astype(np.int64))
        batch["road_grids"], batch["obs_grids"] = grids("road"), grids("obs_ogm")  # stored uint8 codes
        if self.conditioning == "fused":
            batch["cond_grids"] = grids("ego_ogm")
        return batch

    def finish(self, batch: Batch) -> Batch:
        """Final tensors on the batch's device: per-row float32 grids from the batch's frames."""
        state, future = batch.pop("state"), batch.pop("future")
        traj_state = torch.cat([state[:, None], future], dim=1)
        index = batch.pop("grid_index")

        def per_row(grids: torch.Tensor) -> torch.Tensor:  # the batch's frames [F, ...] -> float32 [B, ...]
            out = empty_like_on(grids, (len(index), *grids.shape[1:]))
            return torch.index_select(as_float32(grids), 0, index, out=out)

        # The one encoding (bivo.data.encoding), per frame, then gathered per row.
        obs = per_row(obs_probability(batch.pop("obs_grids")))
        fused = per_row(batch.pop("cond_grids")) if self.conditioning == "fused" else None
        batch["cond"] = conditioning_grid(self.conditioning, obs, fused)
        batch.update(
            traj=traj_state[..., :2].contiguous(),
            traj_state=traj_state,
            category=batch["category"].long(),
            road=per_row(road_input(batch.pop("road_grids"))),
            obs=obs,
        )
        return batch
