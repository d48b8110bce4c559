"""`bivo fuse`: write M_ego (`fused/ego_ogm`) into a cache from a DriverSensor checkpoint.

For every frame, each visible driver's predicted 20 x 30 grid (`DriverSensor.predict_ogm`)
is fused into the ego grid with Dempster-Shafer (`bivo.models.fusion.fuse`); driver
evidence only fills cells the ego sees as occluded. Frames are processed in blocks aligned
with the `fused/ego_ogm` chunks, so a block is written whole or not at all:

- a run holds an exclusive lock on the cache (`.bivo-fuse.lock`, an flock); a second run is
  refused at once, naming the holder;
- the group is built as `fused_partial/` with a `block_done` array marking finished blocks
  and the run's `run_id`, checked before each block is written and before publishing (a
  writer that took the group over makes the run stop, publishing nothing); an interrupted
  run with the same checkpoint and fusion parameters resumes from there;
- when every block is done, `block_done` is dropped, `complete: true` is set and one rename
  makes the group `fused/` (an old `fused/`, which needs `--overwrite` if it came from
  another checkpoint, waits as `fused.previous/` until then); the cache's consolidated
  metadata is rewritten last. Readers take `fused/`'s own metadata as the truth, and the next
  run finishes or undoes a publish that a kill interrupted;
- a cache whose metadata is damaged outside `fused/` is refused (rewriting the consolidated
  copy would drop the nodes whose own metadata is gone).

In "relative" fusion mode (the default) the two rates the FusionConfig leaves None are
estimated first from the cache's training split (`estimate_rates`): `driver_rate`, the
checkpoint's mean prediction over the training drivers' grid cells (no labels), and
`cell_rate`, the occupancy rate of ego-occluded cells inside driver grids in the training
frames.

Attributes of `fused`: `checkpoint_sha256` (first 16 hex of the file's sha256),
`checkpoint_name`, `fusion` (the FusionConfig used, rates filled in), `fusion_requested` (as
asked for; with the checkpoint hash it identifies the output, and is what a re-run is compared
against), `rates_split_policy`, `model_hparams`, `run_id` (the run that wrote it), `complete`.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import zarr
from tqdm import tqdm
from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec

from bivo.data.cache import open_cache
from bivo.data.cache.schema import CHUNK_POLICIES, SPECS
from bivo.data.occlusion import OCCLUDED
from bivo.data.paths import exclusive_lock, publish_dir
from bivo.data.splits import split_scenes
from bivo.errors import BivoError
from bivo.models.fusion import FusionConfig, driver_coverage, fuse

#: The schema's array (dims, dtype) and its rows per chunk: the blocks `bivo fuse` writes whole.
EGO_OGM = SPECS["fused/ego_ogm"]
BLOCK_FRAMES = CHUNK_POLICIES[EGO_OGM.chunks].max_rows


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def load_driver_sensor(checkpoint: str | Path):
    """The DriverSensor LightningModule of a Lightning checkpoint, in eval mode on the CPU (read as data only)."""
    from bivo.models.checkpoints import load_module
    from bivo.models.driver_sensor import DriverSensor

    return load_module(DriverSensor, checkpoint)


#: Rates are kept this far inside (0, 1), so that their logits stay finite.
_RATE_EPS = 1e-4


def estimate_rates(c, model, cfg: FusionConfig, split_policy: str = "official", batch_drivers: int = 4096,
                   block_frames: int = BLOCK_FRAMES) -> FusionConfig:
    """`cfg` with its None rates estimated from the training split of the open cache `c`.

    driver_rate: mean of `model.predict_ogm` over every grid cell of the training drivers;
    cell_rate: occupied fraction of the ego-occluded cells of the training frames whose centre is
    inside at least one driver grid (`driver_coverage`). Absolute mode, or rates already set:
    `cfg` unchanged.
    """
    if cfg.mode == "absolute" or cfg.resolved:
        return cfg
    train = split_scenes(c.scene_splits, split_policy)["train"]
    fs, fe = c.scenes["frame_start"][:], c.scenes["frame_stop"][:]
    runs = [(int(fs[s]), int(fe[s])) for s in train if fe[s] > fs[s]]
    if not runs:
        raise BivoError("the cache has no training frames to estimate the fusion rates from")
    d_start, d_stop = c.frames["driver_start"][:], c.frames["driver_stop"][:]
    n_cells = int(np.prod(c.driver_grid.shape))
    pred_sum, pred_n, occ_sum, occ_n = 0.0, 0, 0, 0
    with torch.no_grad():
        for f0, f1 in runs:
            for b0 in range(f0, f1, block_frames):
                b1 = min(f1, b0 + block_frames)
                r0, r1 = int(d_start[b0]), int(d_stop[b1 - 1])
                if r1 <= r0:
                    continue
                if cfg.driver_rate is None:
                    for s in range(r0, r1, batch_drivers):
                        e = min(r1, s + batch_drivers)
                        p = model.predict_ogm(torch.from_numpy(c.drivers["past"][s:e]),
                                              torch.from_numpy(c.drivers["past_mask"][s:e]))
                        pred_sum += float(p.double().sum())
                        pred_n += (e - s) * n_cells
                if cfg.cell_rate is None:
                    poses = torch.from_numpy(c.drivers["pose_in_ego"][r0:r1].astype(np.float32))
                    fidx = torch.from_numpy(c.drivers["frame"][r0:r1].astype(np.int64) - b0)
                    cov = driver_coverage(poses, fidx, b1 - b0, c.ego_grid, c.driver_grid).numpy()
                    sel = cov & (c.frames["obs_ogm"][b0:b1] == OCCLUDED)
                    occ_sum += int(c.frames["gt_ogm"][b0:b1][sel].sum())
                    occ_n += int(sel.sum())
    rates = {}
    if cfg.driver_rate is None:
        rates["driver_rate"] = pred_sum / max(pred_n, 1)
    if cfg.cell_rate is None:
        if occ_n == 0:
            raise BivoError("no ego-occluded cell inside a driver grid in the training frames: "
                            "cannot estimate the fusion cell_rate")
        rates["cell_rate"] = occ_sum / occ_n
    return replace(cfg, **{k: float(min(max(v, _RATE_EPS), 1 - _RATE_EPS)) for k, v in rates.items()})


def _same_request(attrs: dict, want: dict) -> bool:
    """Same fusion request (config as asked for, and the split its rates come from)."""
    return attrs.get("fusion_requested") == want["fusion_requested"] and \
        attrs.get("rates_split_policy") == want["rates_split_policy"]


def _create(root: zarr.Group, name: str, n: int, shape: tuple[int, int], attrs: dict) -> zarr.Group:
    g = root.create_group(name, overwrite=True, attributes=attrs)
    g.create_array(EGO_OGM.name, shape=(n, *shape), chunks=(BLOCK_FRAMES, *shape), dtype=EGO_OGM.dtype,
                   dimension_names=EGO_OGM.dims, fill_value=0.5,
                   compressors=[BloscCodec(cname="zstd", clevel=5, shuffle=BloscShuffle.shuffle), Crc32cCodec()],
                   config={"write_empty_chunks": True})
    n_blocks = -(-n // BLOCK_FRAMES)
    g.create_array("block_done", shape=(n_blocks,), chunks=(max(n_blocks, 1),), dtype="bool",
                   dimension_names=("block",), fill_value=False)
    return g


#: Lock file inside the cache: one `bivo fuse` at a time per cache.
LOCK_FILE = ".bivo-fuse.lock"
PARTIAL, PUBLISHED, ASIDE = "fused_partial", "fused", "fused.previous"


def _consolidate(path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "consolidated metadata is not in the v3 spec yet"
        zarr.consolidate_metadata(str(path))


def _group_attrs(group_dir: Path) -> dict:
    """A group's attributes read from its own zarr.json on disk ({} when absent or unreadable)."""
    try:
        return dict(json.loads((group_dir / "zarr.json").read_text()).get("attributes") or {})
    except (OSError, ValueError, AttributeError):
        return {}


def _recover(path: Path) -> None:
    """Finishes or undoes the publish of a run killed between its renames (under the lock)."""
    published, aside, partial = path / PUBLISHED, path / ASIDE, path / PARTIAL
    if aside.is_dir() and not published.exists():
        if partial.is_dir() and _group_attrs(partial).get("complete") is True:
            partial.rename(published)  # the new group was finished: publish it
        else:
            aside.rename(published)  # put the previous group back
    if aside.is_dir():
        shutil.rmtree(aside)


def _check_run(path: Path, run_id: str) -> None:
    """The partial group must still be this run's (another writer would have put its own run id)."""
    found = _group_attrs(path / PARTIAL).get("run_id")
    if found != run_id:
        raise BivoError(f"{path / PARTIAL} was taken over by another writer during this run (run id {found!r}, this "
                        f"run's {run_id!r}); nothing was published: run bivo fuse again")


def _check_metadata(c) -> bool:
    """Rewrites a stale consolidated copy of fused/ (this command's own; returns True then); refuses damage
    anywhere else.

    Rewriting the consolidated copy from what is on disk would drop a node whose own metadata is gone.
    """
    from bivo.data.cache.integrity import metadata_faults

    faults = metadata_faults(c.root)
    others = [f for f in faults if not f.startswith((f"{PUBLISHED}/", f"{PUBLISHED}:"))]
    if others:
        raise BivoError(f"{c.location}: {others[0]}; refusing to fuse into a cache with damaged metadata (run bivo "
                        f"cache verify {c.location})")
    if faults:  # a run killed after publishing fused/, before consolidating
        _consolidate(Path(c.location))
    return bool(faults)


def fuse_cache(cache: str | Path, checkpoint: str | Path, cfg: FusionConfig | None = None, overwrite: bool = False,
               batch_drivers: int = 4096, progress: bool = True, split_policy: str = "official") -> dict:
    """Writes `fused/ego_ogm` [N, H, W] float32 (P(occupied)) into a local cache. Returns the attrs.

    `split_policy` picks the training split the fusion rates are estimated from (`estimate_rates`).
    One run at a time per cache: a second is refused at once (`LOCK_FILE`, an flock).
    """
    path = Path(cache)
    if "://" in str(cache) or (path.exists() and not path.is_dir()):
        raise BivoError(f"bivo fuse writes into a local cache folder; {cache} is not one")
    open_cache(path)  # a cache at all (and a model), before the lock file is made in it
    model = load_driver_sensor(checkpoint)
    with exclusive_lock(path / LOCK_FILE, f"another bivo fuse on {path}"):
        _recover(path)
        return _fuse_locked(path, checkpoint, model, cfg or FusionConfig(), overwrite, batch_drivers, progress,
                            split_policy)


def _fuse_locked(path: Path, checkpoint: str | Path, model, cfg: FusionConfig, overwrite: bool, batch_drivers: int,
                 progress: bool, split_policy: str) -> dict:
    c = open_cache(path)
    if _check_metadata(c):
        c = open_cache(path)
    ck_hash = file_sha256(checkpoint)
    hparams = {"inference": "mixture", **json.loads(json.dumps(dict(model.hparams), default=str))}
    run_id = uuid.uuid4().hex
    want = {"checkpoint_sha256": ck_hash, "checkpoint_name": Path(checkpoint).name, "fusion": asdict(cfg),
            "fusion_requested": asdict(cfg), "rates_split_policy": split_policy, "model_hparams": hparams,
            "complete": False, "run_id": run_id}
    if (path / PUBLISHED).is_dir():
        old = _group_attrs(path / PUBLISHED)
        same = old.get("checkpoint_sha256") == ck_hash and _same_request(old, want) and \
            old.get("model_hparams", {}).get("inference") == hparams["inference"]
        if same and c.fused_problem is None:
            return old
        if not same and not overwrite:
            raise BivoError(f"{path} already holds fused/ego_ogm from checkpoint {old.get('checkpoint_name')!r} "
                            f"({old.get('checkpoint_sha256')}); pass --overwrite to replace it")
    N, (H, W) = c.n_frames, c.ego_grid.shape
    root = zarr.open_group(str(path), mode="r+", use_consolidated=False)
    part = None
    if (path / PARTIAL).is_dir():
        g = zarr.open_group(str(path / PARTIAL), mode="r+")
        a = dict(g.attrs)
        finished = a.get("complete") is True and "block_done" not in g
        if a.get("checkpoint_sha256") == ck_hash and _same_request(a, want) and "ego_ogm" in g \
                and g["ego_ogm"].shape[0] == N and (finished or "block_done" in g):
            part = g  # resume (or publish), with the rates the interrupted run estimated; this run owns it now
            cfg = FusionConfig(**a["fusion"])
            part.attrs["run_id"] = run_id
    if part is None:
        cfg = estimate_rates(c, model, cfg, split_policy, batch_drivers)
        want["fusion"] = asdict(cfg)
        part = _create(root, PARTIAL, N, (H, W), want)
    if "block_done" in part:
        _fuse_blocks(c, model, part, cfg, batch_drivers, progress, lambda: _check_run(path, run_id))
        _check_run(path, run_id)
        shutil.rmtree(path / PARTIAL / "block_done")  # resume bookkeeping, not part of the schema
        part.attrs["complete"] = True
    _check_run(path, run_id)
    # Publish: one rename makes the finished group fused/ (the previous one waits aside until then),
    # then the consolidated metadata is rewritten; readers trust fused/'s own metadata meanwhile.
    publish_dir(path / PARTIAL, path / PUBLISHED, aside=path / ASIDE)
    _consolidate(path)
    return _group_attrs(path / PUBLISHED)


def _fuse_blocks(c, model, part: zarr.Group, cfg: FusionConfig, batch_drivers: int, progress: bool,
                 check_run) -> None:
    """Fuses every block not yet marked done in `part["block_done"]`; `check_run()` before each write."""
    N = c.n_frames
    done = part["block_done"][:]
    d_start, d_stop = c.frames["driver_start"][:], c.frames["driver_stop"][:]
    ego_grid, driver_grid = c.ego_grid, c.driver_grid
    bar = tqdm(total=len(done), initial=int(done.sum()), desc="fuse", unit="block", disable=not progress)
    with torch.no_grad():
        for b in np.flatnonzero(~done):
            f0, f1 = b * BLOCK_FRAMES, min(N, (b + 1) * BLOCK_FRAMES)
            obs = torch.from_numpy(c.frames["obs_ogm"][f0:f1])
            r0, r1 = int(d_start[f0]), int(d_stop[f1 - 1])
            probs = []
            for s in range(r0, r1, batch_drivers):
                e = min(r1, s + batch_drivers)
                past = torch.from_numpy(c.drivers["past"][s:e])
                mask = torch.from_numpy(c.drivers["past_mask"][s:e])
                probs.append(model.predict_ogm(past, mask))
            h, w = driver_grid.shape
            probs_t = torch.cat(probs) if probs else torch.zeros(0, h, w)
            poses = torch.from_numpy(c.drivers["pose_in_ego"][r0:r1].astype(np.float32))
            fidx = torch.from_numpy(c.drivers["frame"][r0:r1].astype(np.int64) - f0)
            fused = fuse(obs, probs_t, poses, fidx, ego_grid, driver_grid, cfg)
            check_run()
            part["ego_ogm"][f0:f1] = fused.numpy().astype(np.float32)
            done[b] = True
            part["block_done"][:] = done
            bar.update(1)
    bar.close()
