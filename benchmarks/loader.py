"""DriverSensor loading: plain zarr block reads against the DataModule, and a training loop.

Run: .venv/bin/python benchmarks/loader.py [CACHE] [--scenes 24] [--rounds 7] [--batch-size 256]

Without CACHE it synthesizes a `--scenes`-scene nuScenes-format dataset in a temporary
folder and preprocesses it (about a minute). In one run it measures, on the training rows:

(a) raw: the arrays the DataModule reads (`drivers/past`, `past_mask`, `gt_ogm`,
    `pose_in_ego`, `frame`), read with plain zarr in chunk-aligned blocks of
    `cache.block_rows("drivers")` rows, one after the other; nothing else is done with them;
(b) the DataModule's train loader (`DriverSensorDataModule.train_dataloader()`: shuffled
    batches of tensors, `gt_ogm` cast to float32) with 0 and 2 workers, and in memory;
(c) a small MLP (past -> driver grid logits) trained with SGD, on batches held in memory and
    fed by the loader, in steps/s: if the loader were the bottleneck, the fed rate would fall.

(a) and (b) run whole epochs in interleaved rounds (one epoch of each per round, after a
warm-up round that also starts the persistent workers) and report the median epoch, so that
other load on the machine hits them alike. The target is a loader rate of at least 80% of
the raw rate. Samples are DriverSensor samples (drivers rows). A cache whose training rows
fit in one block (the 24-scene default: ~6k rows, blocks of 8192) cannot overlap reading
with batching, nor split blocks between workers; pass a larger cache for those effects.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
import zarr

from bivo.data.datamodules import DriverSensorDataModule

ARRAYS = DriverSensorDataModule.ARRAYS


def make_cache(folder: Path, scenes: int) -> Path:
    from bivo.data.preprocess import preprocess
    from bivo.data.synth.dataset import SynthConfig, synthesize

    synthesize(folder / "nuscenes", SynthConfig(scenes=scenes, seed=0), workers=2, progress=False)
    out = folder / "synth.zarr"
    preprocess(folder / "nuscenes", "v1.0-trainval", out, workers=2, progress=False)
    return out


def raw_epoch(path: Path, rows: np.ndarray, block: int) -> Callable[[int], int]:
    """One pass of plain zarr reads over the blocks holding `rows` (first to last row of each)."""
    group = zarr.open_group(str(path), mode="r")["drivers"]
    arrays = [group[a] for a in ARRAYS]
    block_of = rows // block
    _, first = np.unique(block_of, return_index=True)
    last = np.append(first[1:], len(rows)) - 1
    spans = [(int(rows[f]), int(rows[e]) + 1) for f, e in zip(first, last)]

    def run(_: int) -> int:
        for s, e in spans:
            for a in arrays:
                a[s:e]
        return len(rows)

    return run


def loader_epoch(dm: DriverSensorDataModule) -> Callable[[int], int]:
    loader = dm.train_dataloader()

    def run(e: int) -> int:
        loader.dataset.set_epoch(e)
        return sum(len(b["row"]) for b in loader)

    return run


def rounds(runs: dict[str, Callable[[int], int]], n: int) -> dict[str, tuple[float, float]]:
    """name -> (median samples/s, seconds of the warm-up epoch) over `n` interleaved rounds."""
    times: dict[str, list[float]] = {k: [] for k in runs}
    samples: dict[str, int] = {}
    for r in range(n + 1):
        for name, run in runs.items():
            t = time.perf_counter()
            samples[name] = run(r)
            times[name].append(time.perf_counter() - t)
    return {k: (samples[k] / statistics.median(v[1:]), v[0]) for k, v in times.items()}


def mlp(tp: int) -> torch.nn.Module:
    return torch.nn.Sequential(
        torch.nn.Flatten(),
        torch.nn.Linear(tp * 8, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 600),
    )


def train_rate(epochs: Callable[[int], Iterable[dict[str, torch.Tensor]]], tp: int, seconds: float) -> float:
    """SGD steps per second over whole epochs of batches from `epochs(e)`, for about `seconds`."""
    torch.manual_seed(0)
    model = mlp(tp)
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    steps, e, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for b in epochs(e):
            x = torch.cat([b["past"], b["past_mask"][..., None].float()], -1)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(model(x), b["gt_ogm"].flatten(1))
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
        e += 1
    return steps / (time.perf_counter() - t0)


def fed(loader) -> Callable[[int], Iterable[dict[str, torch.Tensor]]]:
    def epoch(e: int):
        loader.dataset.set_epoch(e)
        return loader

    return epoch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", nargs="?", help="cache path or URL (default: a synthetic one)")
    ap.add_argument("--scenes", type=int, default=24, help="scenes of the synthetic cache")
    ap.add_argument("--rounds", type=int, default=7, help="timed rounds of (a) and (b)")
    ap.add_argument("--seconds", type=float, default=3.0, help="per training measurement (c)")
    ap.add_argument("--batch-size", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(1)  # one core for the main process, as beside DataLoader workers

    with tempfile.TemporaryDirectory() as tmp:
        path = args.cache or str(make_cache(Path(tmp), args.scenes))
        bs = args.batch_size
        base = DriverSensorDataModule(path, batch_size=bs)
        base.setup()
        rows = base.split_rows["train"]
        block = base.source.block_rows
        n_blocks = len(np.unique(rows // block))
        print(
            f"cache {path}: {len(rows):,} training DriverSensor samples in {n_blocks} block(s) of {block} rows; "
            f"batch {bs}; shuffle buffer {base.shuffle_buffer_blocks} blocks; main process 1 torch thread; "
            f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start"
        )

        runs = {"(a) raw zarr blocks": raw_epoch(Path(path), rows, block)}
        for name, kw in (("workers=0", {}), ("workers=2", {"num_workers": 2}), ("in_memory", {"in_memory": True})):
            runs[f"(b) DataModule {name}"] = loader_epoch(DriverSensorDataModule(path, batch_size=bs, **kw))
        result = rounds(runs, args.rounds)
        raw = result["(a) raw zarr blocks"][0]
        print(f"\n{'read (median epoch)':<28}{'samples/s':>12}{'/ raw':>8}{'warm-up epoch':>15}   target >= 80%")
        for name, (rate, warm) in result.items():
            verdict = "" if name.startswith("(a)") else ("met" if rate >= 0.8 * raw else "not met")
            print(f"{name:<28}{rate:>12,.0f}{rate / raw:>8.0%}{warm:>14.2f}s   {verdict}")

        tp = int(base.source.cache.attrs["past_steps"])
        held = list(DriverSensorDataModule(path, batch_size=bs).train_dataloader())
        table = [("batches in memory", train_rate(lambda e: held, tp, args.seconds))]
        for w in (0, 2):
            loader = DriverSensorDataModule(path, batch_size=bs, num_workers=w).train_dataloader()
            table.append((f"fed by loader, workers={w}", train_rate(fed(loader), tp, args.seconds)))
        print(f"\n{'(c) MLP training':<28}{'steps/s':>12}{'samples/s':>12}{'/ memory':>10}")
        for name, rate in table:
            print(f"{name:<28}{rate:>12,.1f}{rate * bs:>12,.0f}{rate / table[0][1]:>10.0%}")
        print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
