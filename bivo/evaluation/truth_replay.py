"""The truth-replay occlusion model: the hidden agents' true futures as samples (a test double, and the
"Upper bound" row of Table II)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from bivo.evaluation.methods import OcclusionModel, generator_categories


class ReplayOcclusionModel(OcclusionModel):
    """Test double and upper bound: the "samples" are the true futures of the hidden agents (``truth_*`` inputs).

    With ``mass="agent"`` (default) each sample carries mass 1, so ``SampledMethod(..., pi_e=1,
    start_filter=False)`` costs exactly the Oracle's agent set (visible + hidden, weight 1) and
    picks its plans. ``mass="uniform"`` gives the paper's ``pi_e / K`` instead (equal to the
    Oracle where a frame hides one agent): what a perfect generator's K samples would cost,
    since drawing them from the true distribution of "an occluded agent's trajectory" in the
    frame gives each hidden agent a share ``1 / K_b`` of the samples.

    ``categories`` (category codes; None: all) and ``full_future`` (only agents whose 11
    states are all known) restrict the samples to what a generator is trained on
    (:func:`generator_categories`: every road user; full 5 s futures): :meth:`generator_subject` builds that
    model for a cache's category names. With ``SampledMethod``'s start filter the samples
    are also limited to agents that start in an occluded cell, as generated samples are.
    """

    name = "replay"

    def __init__(self, mass: str = "agent", categories: Sequence[int] | None = None, full_future: bool = False) -> None:
        if mass not in ("agent", "uniform"):
            raise ValueError(f"mass must be 'agent' or 'uniform', got {mass!r}")
        self.mass = mass
        self.categories = None if categories is None else tuple(int(c) for c in categories)
        self.full_future = bool(full_future)

    @classmethod
    def generator_subject(cls, category_names: Sequence[str], mass: str = "uniform") -> ReplayOcclusionModel:
        """Only hidden agents of the generator's categories with a full future (a perfect generator's samples)."""
        names = list(category_names)
        codes = [names.index(n) for n in generator_categories(names)]
        return cls(mass=mass, categories=codes, full_future=True)

    def sample(self, frames_batch: dict[str, Tensor]) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        hidden = frames_batch["truth_valid"] & ~frames_batch["truth_visible"]
        xy = frames_batch["truth_xy"]
        if self.categories is not None:
            cat = frames_batch["truth_category"]
            codes = torch.as_tensor(self.categories, dtype=cat.dtype, device=cat.device)
            hidden = hidden & (cat[..., None] == codes).any(-1)
        if self.full_future:
            hidden = hidden & frames_batch["truth_mask"].all(-1)
        mask = frames_batch["truth_mask"] & hidden[..., None]
        if self.mass == "uniform":
            return xy, mask
        return xy, mask, hidden.to(xy.dtype)

    def describe(self) -> dict[str, Any]:
        return {
            "model": type(self).__name__,
            "mass": self.mass,
            "categories": None if self.categories is None else list(self.categories),
            "full_future": self.full_future,
        }
