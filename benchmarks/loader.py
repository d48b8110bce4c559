"""DataModule loading against plain zarr reads of the same blocks, and a training loop.

Run: .venv/bin/python benchmarks/loader.py [CACHE] [--scenes 24] [--rounds 5] [--workers 0 2]

Without CACHE it synthesizes a `--scenes`-scene nuScenes-format dataset in a temporary
folder and preprocesses it (about a minute). In one run, for each DataModule on its
training rows (`--only driver` or `--only generator` to run one), it measures:

(a) raw: a fair plain-zarr baseline. It reads the arrays the DataModule reads per epoch,
    over the same rows and the same chunk-aligned blocks (the DataModule's own
    `block_spans`: first to last training row of each block), as `array[start:stop]`, one
    block after another; nothing else is done with them (no shuffling, gathering, casting).
    DriverSensor: `drivers/past` and `gt_ogm` per block. Generator: per block,
    `agents/future` over the block's agent rows and `frames/road`, `frames/obs_ogm` (and
    `fused/ego_ogm` when conditioning on it) over its frames. The small per-row arrays the
    DataModules hold from setup (DriverSensor: `past_mask`, `pose_in_ego`, `frame`; generator:
    agent, frame, category, state) are not read by either side per epoch.
(a') for reference, the same reads a window's worth at once (`bivo.data.block_rows.read_all`, as
    the loader issues them): the speed of the reading alone, with zarr decoding the chunks of
    several reads concurrently;
(b) the DataModule's train loader, as the Trainer gets it (shuffled compact batches: stored
    dtypes, the generator's grids once per frame; `on_after_batch_transfer` finishes them on
    the device), with each of `--workers`, and in memory (DriverSensor only); (b') the same
    with the batches finished on the CPU in the loader (`dm.loader("train")`), which is what
    a CPU-only fit pays in total (not a target: on a GPU the finishing runs there);
(c) a small MLP (past -> driver grid logits) trained with SGD on DriverSensor batches held
    in memory and fed by the loader, in steps/s: if the loader were the bottleneck, the fed
    rate would fall.

(a), (a') and (b) run whole epochs in interleaved rounds (one epoch of each per round, after a
warm-up round that also starts the persistent workers) and report the median epoch, so that
other load on the machine hits them alike. The target is a loader rate of at least 90% of
the raw rate (a). A cache whose training rows fit in one shuffle window (a few blocks) cannot
overlap reading with batching, nor split reading between workers.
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

from bivo.data.block_rows import read_all
from bivo.data.datamodules import DriverSensorDataModule, GeneratorDataModule

Reads = list[tuple[zarr.Array, int, int]]


def make_cache(folder: Path, scenes: int) -> Path:
    from bivo.data.preprocess import preprocess
    from bivo.synth.dataset import SynthConfig, synthesize

    synthesize(folder / "nuscenes", SynthConfig(scenes=scenes, seed=0), workers=2, progress=False)
    out = folder / "synth.zarr"
    preprocess(folder / "nuscenes", "v1.0-trainval", out, workers=2, progress=False)
    return out


def driver_reads(path: str, dm: DriverSensorDataModule) -> Reads:
    """The plain-zarr reads of one DriverSensor epoch: every array over every block span."""
    group = zarr.open_group(path, mode="r")["drivers"]
    spans = sorted(dm.dataset("train").block_spans.values())
    streamed = [a for a in DriverSensorDataModule.ARRAYS if a not in DriverSensorDataModule.HELD]
    return [(group[a], s, e) for s, e in spans for a in streamed]


def generator_reads(path: str, dm: GeneratorDataModule) -> Reads:
    """The plain-zarr reads of one generator epoch: futures over the agent rows, grids over the frames."""
    root = zarr.open_group(path, mode="r")
    occ_agent = root["occluded/agent"][:]
    start, stop = root["frames/occluded_start"][:], root["frames/occluded_stop"][:]
    occ_frame = np.repeat(np.arange(len(start)), stop - start)
    grids = [root["frames/road"], root["frames/obs_ogm"]]
    if dm.conditioning == "fused":
        grids.append(root["fused/ego_ogm"])
    reads: Reads = []
    for s, e in sorted(dm.dataset("train").block_spans.values()):
        reads.append((root["agents/future"], int(occ_agent[s]), int(occ_agent[e - 1]) + 1))
        reads += [(g, int(occ_frame[s]), int(occ_frame[e - 1]) + 1) for g in grids]
    return reads


def raw_epoch(reads: Reads, n: int) -> Callable[[int], int]:
    def run(_: int) -> int:
        for array, s, e in reads:
            array[s:e]
        return n

    return run


def raw_concurrent_epoch(reads: Reads, n: int, per_window: int) -> Callable[[int], int]:
    """(a'): the reads of (a), `per_window` of them issued at once (`read_all`), as the loader
    issues those of a shuffle window: how fast the reading alone can go, for reference."""
    def run(_: int) -> int:
        for i in range(0, len(reads), per_window):
            read_all([(a, s, e, np.empty((e - s, *a.shape[1:]), a.dtype)) for a, s, e in reads[i : i + per_window]])
        return n

    return run


def loader_epoch(dm: DriverSensorDataModule | GeneratorDataModule, finished: bool = False) -> Callable[[int], int]:
    """One epoch of the Trainer's loader (compact batches), or with `finished` of `dm.loader`
    (batches finished on the CPU, as a CPU-only fit pays it in `on_after_batch_transfer`)."""
    loader = dm.loader("train") if finished else dm.train_dataloader()

    def run(e: int) -> int:
        loader.sampler.set_epoch(e)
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


def report(result: dict[str, tuple[float, float]]) -> None:
    raw = next(v[0] for k, v in result.items() if k.startswith("(a)"))
    print(f"{'read (median epoch)':<32}{'samples/s':>12}{'/ raw':>8}{'warm-up epoch':>15}   target >= 90%")
    for name, (rate, warm) in result.items():
        verdict = "" if name.startswith(("(a", "(b')")) else ("met" if rate >= 0.9 * raw else "not met")
        print(f"{name:<32}{rate:>12,.0f}{rate / raw:>8.0%}{warm:>14.2f}s   {verdict}")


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
        loader.sampler.set_epoch(e)
        return loader

    return epoch


def bench_driver(path: str, args: argparse.Namespace) -> None:
    bs = args.batch_size
    base = DriverSensorDataModule(path, batch_size=bs)
    base.setup()
    rows = base.split_rows["train"]
    spans = base.dataset("train").block_spans
    print(
        f"\nDriverSensorDataModule: {len(rows):,} training samples (drivers rows) in {len(spans)} block(s) of "
        f"{base.source.block_rows} rows; batch {bs}; shuffle buffer {base.shuffle_buffer_blocks} blocks"
    )
    reads = driver_reads(path, base)
    runs = {"(a) raw zarr, same blocks": raw_epoch(reads, len(rows)),
            "(a') raw, a window at once": raw_concurrent_epoch(reads, len(rows), 2 * base.shuffle_buffer_blocks)}
    for w in args.workers:
        runs[f"(b) DataModule workers={w}"] = loader_epoch(DriverSensorDataModule(path, batch_size=bs, num_workers=w))
    runs["(b) DataModule in_memory"] = loader_epoch(DriverSensorDataModule(path, batch_size=bs, in_memory=True))
    runs["(b') workers=0, finished on CPU"] = loader_epoch(DriverSensorDataModule(path, batch_size=bs), finished=True)
    report(rounds(runs, args.rounds))
    if args.seconds <= 0:
        return
    tp = int(base.source.cache.attrs["driver_steps"])  # rows of drivers/past
    held = list(DriverSensorDataModule(path, batch_size=bs).loader("train"))
    table = [("batches in memory", train_rate(lambda e: held, tp, args.seconds))]
    for w in args.workers:
        loader = DriverSensorDataModule(path, batch_size=bs, num_workers=w).loader("train")
        table.append((f"fed by loader, workers={w}", train_rate(fed(loader), tp, args.seconds)))
    print(f"\n{'(c) MLP training':<32}{'steps/s':>12}{'samples/s':>12}{'/ memory':>10}")
    for name, rate in table:
        print(f"{name:<32}{rate:>12,.1f}{rate * bs:>12,.0f}{rate / table[0][1]:>10.0%}")


def bench_generator(path: str, args: argparse.Namespace) -> None:
    bs = args.generator_batch_size
    fused = "fused" in zarr.open_group(path, mode="r")
    cond = "fused" if fused else "obs"
    base = GeneratorDataModule(path, batch_size=bs, conditioning=cond)
    base.setup()
    rows = base.split_rows["train"]
    spans = base.dataset("train").block_spans
    print(
        f"\nGeneratorDataModule (conditioning {cond!r}): {len(rows):,} training samples (occluded rows) in "
        f"{len(spans)} block(s); batch {bs}; shuffle buffer {base.shuffle_buffer_blocks} blocks"
    )
    reads = generator_reads(path, base)
    per_window = len(reads) // max(len(spans), 1) * base.shuffle_buffer_blocks
    runs = {"(a) raw zarr, same blocks": raw_epoch(reads, len(rows)),
            "(a') raw, a window at once": raw_concurrent_epoch(reads, len(rows), per_window)}
    for w in args.workers:
        dm = GeneratorDataModule(path, batch_size=bs, num_workers=w, conditioning=cond)
        runs[f"(b) DataModule workers={w}"] = loader_epoch(dm)
    dm = GeneratorDataModule(path, batch_size=bs, conditioning=cond)
    runs["(b') workers=0, finished on CPU"] = loader_epoch(dm, finished=True)
    report(rounds(runs, args.rounds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", nargs="?", help="cache path or URL (default: a synthetic one)")
    ap.add_argument("--scenes", type=int, default=24, help="scenes of the synthetic cache")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds of (a) and (b)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="loader num_workers to measure")
    ap.add_argument("--seconds", type=float, default=3.0, help="per training measurement (c); 0 skips it")
    ap.add_argument("--batch-size", type=int, default=256, help="DriverSensor batch")
    ap.add_argument("--generator-batch-size", type=int, default=128)
    ap.add_argument("--only", choices=("driver", "generator"), help="measure one DataModule")
    args = ap.parse_args()
    torch.set_num_threads(1)  # one core for the main process, as beside DataLoader workers

    with tempfile.TemporaryDirectory() as tmp:
        path = args.cache or str(make_cache(Path(tmp), args.scenes))
        print(
            f"cache {path}; main process 1 torch thread; {os.cpu_count()} CPUs, "
            f"load average {os.getloadavg()[0]:.1f} at start"
        )
        if args.only != "generator":
            bench_driver(path, args)
        if args.only != "driver":
            bench_generator(path, args)
        print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
