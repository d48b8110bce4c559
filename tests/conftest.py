"""Shared fixtures: small synthetic nuScenes-format datasets, made once per test session."""

from __future__ import annotations

import os

import pytest

from bivo.synth.dataset import SynthConfig, synthesize

if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    # `make test` runs the files on pytest-xdist workers: each gets its share of the cores as
    # threads, and so do the interpreters its tests start (through the environment), so that a
    # test comparing a subprocess's floats with its own sees one thread count on both sides.
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    _threads = str(max(1, _cores // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = _threads
    import torch

    torch.set_num_threads(int(_threads))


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

    from bivo.synth.mapjson import MAP_NAMES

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


@pytest.fixture(scope="session")
def stand_in_fused_path(cache_path, tmp_path_factory):
    """A copy of the session cache with a stand-in fused/ego_ogm, for tests that read M_ego (read-only).

    Occluded cells get 0.5 + 0.35 * truth + noise: informative, unlike a DriverSensor's, so tests
    of the planner's heuristic and of figures see a map that varies.
    """
    import shutil
    import warnings

    import numpy as np
    import zarr

    dst = tmp_path_factory.mktemp("fused") / "fused.zarr"
    shutil.copytree(cache_path, dst)
    root = zarr.open_group(str(dst), mode="r+")
    obs, gt = root["frames/obs_ogm"][:], root["frames/gt_ogm"][:]
    rng = np.random.default_rng(0)
    p = np.where(obs == 1, 1.0, np.where(obs == 0, 0.0, 0.5 + 0.35 * gt + rng.normal(0, 0.05, obs.shape)))
    g = root.create_group("fused")
    arr = g.create_array("ego_ogm", shape=obs.shape, chunks=(64, *obs.shape[1:]), dtype="float32",
                         dimension_names=("frame", "row", "col"))
    arr[:] = np.clip(p, 0, 1).astype(np.float32)
    g.attrs.update({"stand_in": "tests only", "complete": True})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # consolidated metadata is not in the v3 spec yet
        zarr.consolidate_metadata(str(dst))
    return dst


@pytest.fixture(scope="session")
def generator_artifacts(stand_in_fused_path, tmp_path_factory):
    """An artifacts folder with generator/: an untrained BiVO generator, exported (bivo export)."""
    import lightning as L

    from bivo.models.export import export_checkpoint
    from bivo.models.generator import TrajectoryGenerator

    tmp = tmp_path_factory.mktemp("generator-art")
    L.seed_everything(0, verbose=False)
    model = TrajectoryGenerator("fused")
    model.hparams["_class_path"] = "bivo.models.generator.TrajectoryGenerator"
    trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)
    trainer.strategy.connect(model)
    trainer.save_checkpoint(str(tmp / "generator.ckpt"))
    export_checkpoint(tmp / "generator.ckpt", tmp / "arts" / "generator", cache=stand_in_fused_path)
    return tmp / "arts"
