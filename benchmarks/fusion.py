"""Evidential fusion: bivo's batched closed form against a sequential per-driver loop.

Run: .venv/bin/python benchmarks/fusion.py [--frames 64] [--drivers 8] [--repeats 5] [--threads N]
All sides get the same inputs (default grids, ~8 drivers per frame, Poisson, float32). Two loop
references, frame by frame, driver by driver, with the pairwise Dempster rule:
  per-driver loop:  maps each driver into the whole ego grid on its own, then combines it (the
                    sequential scheme of People as Sensors);
  batched-map loop: maps all drivers into the whole ego grid in one call, then combines them one
                    by one.
`fuse` differs from both by mapping only a window around each driver and by combining all drivers
in closed form. Thread oversubscription on a busy machine makes multi-threaded timings erratic;
--threads 1 gives the steadiest numbers.
Prints ms per frame, the speed-ups of `fuse`, and the largest difference between the results.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bivo.data.grid import driver_grid, ego_grid
from bivo.models.fusion import FusionConfig, combine, driver_masses_in_ego, fuse


def per_driver_loop(obs, probs, poses, frame, ego, drv, cfg) -> torch.Tensor:
    out = torch.empty(obs.shape, dtype=torch.float32)
    for k in range(obs.shape[0]):
        acc = (torch.zeros(ego.shape), torch.zeros(ego.shape), torch.ones(ego.shape))
        for i in (frame == k).nonzero().flatten().tolist():
            m_o, m_f, m_om = driver_masses_in_ego(probs[i : i + 1], poses[i : i + 1], ego, drv, cfg)
            acc = combine(*acc, m_o[0], m_f[0], m_om[0])
        out[k] = torch.where(obs[k] == 2, acc[0] + 0.5 * acc[2], (obs[k] == 1).float())
    return out


def combine_loop(obs, probs, poses, frame, ego, drv, cfg) -> torch.Tensor:
    m_o, m_f, m_om = driver_masses_in_ego(probs, poses, ego, drv, cfg)
    out = torch.empty(obs.shape, dtype=torch.float32)
    order = torch.argsort(frame, stable=True).tolist()
    start = 0
    counts = torch.bincount(frame, minlength=obs.shape[0]).tolist()
    for k, n in enumerate(counts):
        acc = (torch.zeros(ego.shape), torch.zeros(ego.shape), torch.ones(ego.shape))
        for i in order[start : start + n]:
            acc = combine(*acc, m_o[i], m_f[i], m_om[i])
        start += n
        out[k] = torch.where(obs[k] == 2, acc[0] + 0.5 * acc[2], (obs[k] == 1).float())
    return out


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--drivers", type=float, default=8.0, help="mean drivers per frame (Poisson)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ego, drv = ego_grid(), driver_grid()
    rng = np.random.default_rng(0)
    b = args.frames
    per_frame = rng.poisson(args.drivers, size=b)
    frame = torch.as_tensor(np.repeat(np.arange(b), per_frame))
    d = len(frame)
    obs = torch.as_tensor(rng.choice(3, p=[0.3, 0.1, 0.6], size=(b, *ego.shape)), dtype=torch.uint8)
    probs = torch.as_tensor(rng.uniform(size=(d, *drv.shape)), dtype=torch.float32)
    poses = torch.as_tensor(
        np.c_[rng.uniform(-10, 40, d), rng.uniform(-25, 25, d), rng.uniform(-np.pi, np.pi, d)], dtype=torch.float32
    )

    print(
        f"ego grid {ego.shape}, driver grid {drv.shape}, {b} frames, {d} drivers, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )
    for sample in ("bilinear", "nearest"):
        # The loops implement People as Sensors' rule, so "absolute" mode; "relative" mode only adds an
        # elementwise transform of p and one prior term per covered cell.
        cfg = FusionConfig(sample=sample, mode="absolute")
        inputs = (obs, probs, poses, frame, ego, drv, cfg)
        fast = fuse(*inputs)  # also warms up
        diff = max((fast - ref(*inputs)).abs().max().item() for ref in (per_driver_loop, combine_loop))
        t_fast = best_of(lambda inputs=inputs: fuse(*inputs), args.repeats)
        t_drv = best_of(lambda inputs=inputs: per_driver_loop(*inputs), args.repeats)
        t_cmb = best_of(lambda inputs=inputs: combine_loop(*inputs), args.repeats)
        print(
            f"{sample:8s}  fuse {1e3 * t_fast / b:6.3f} ms/frame | per-driver loop {1e3 * t_drv / b:6.3f} "
            f"({t_drv / t_fast:4.1f}x) | batched-map loop {1e3 * t_cmb / b:6.3f} ({t_cmb / t_fast:4.1f}x) | "
            f"max |diff| {diff:.1e}"
        )


if __name__ == "__main__":
    main()
