"""bivo.data.encoding: the cache-code -> model-input encoding shared by training and planning."""

from __future__ import annotations

import pytest
import torch

from bivo.data.encoding import conditioning_grid, obs_probability, road_input


def test_codes_by_hand():
    codes = torch.tensor([[0, 1], [2, 2]], dtype=torch.uint8)  # free, occupied; occluded twice
    assert obs_probability(codes).tolist() == [[0.0, 1.0], [0.5, 0.5]]
    assert obs_probability(codes).dtype == torch.float32
    road = torch.tensor([[0, 3], [1, 255]], dtype=torch.uint8)  # 0 absent, any positive code present
    assert road_input(road).tolist() == [[0.0, 1.0], [1.0, 1.0]]


def test_conditioning_grids():
    obs = obs_probability(torch.tensor([[[0, 2], [1, 2]]]))
    fused = torch.tensor([[[0.0, 0.3], [1.0, 0.9]]], dtype=torch.float64)
    assert conditioning_grid("fused", obs, fused).tolist() == [[[[0.0, pytest.approx(0.3)], [1.0, pytest.approx(0.9)]]]]
    assert conditioning_grid("fused", obs, fused).shape == (1, 1, 2, 2)
    got = conditioning_grid("obs", obs)
    assert got.tolist() == [[[[0.0, 0.5], [1.0, 0.5]]]]
    got[0, 0, 0, 0] = 7.0  # a copy: the observed grid itself is untouched
    assert obs[0, 0, 0] == 0.0
    assert conditioning_grid("none", obs).abs().sum() == 0
    with pytest.raises(ValueError, match="run bivo fuse"):
        conditioning_grid("fused", obs)
    with pytest.raises(ValueError, match="unknown conditioning"):
        conditioning_grid("maybe", obs)
