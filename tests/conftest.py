"""Shared fixtures: small synthetic nuScenes-format datasets, made once per test session."""

from __future__ import annotations

import pytest

from bivo.data.synth.dataset import SynthConfig, synthesize


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """A 6-scene synthetic trainval dataset (seed 0)."""
    root = tmp_path_factory.mktemp("synth") / "nuscenes"
    synthesize(root, SynthConfig(scenes=6, seed=0), workers=2, progress=False)
    return root


@pytest.fixture(scope="session")
def nusc_maps(synth_root):
    """The four synthetic maps, loaded by the devkit's NuScenesMap."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    from bivo.data.synth.mapjson import MAP_NAMES

    return {name: NuScenesMap(dataroot=str(synth_root), map_name=name) for name in MAP_NAMES}


@pytest.fixture(scope="session")
def nusc(synth_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes("v1.0-trainval", dataroot=str(synth_root), verbose=False)


@pytest.fixture(scope="session")
def cache_path(synth_root, tmp_path_factory):
    """The cache of the 6-scene synthetic dataset (default config, 2 workers)."""
    from bivo.data.preprocess import preprocess

    out = tmp_path_factory.mktemp("cache") / "synth.zarr"
    preprocess(synth_root, "v1.0-trainval", out, workers=2, progress=False)
    return out
