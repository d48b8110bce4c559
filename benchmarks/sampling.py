"""Sampling 1000 occluded trajectories for one frame: generator sampler + filters, on CPU.

    python benchmarks/sampling.py [--artifact artifacts/generator] [--samples 1000] [--repeats 50]

Without --artifact a freshly initialised BiVO generator is exported in memory (timings do not
depend on the weights). Prints the median time of each part and of the whole, and, as a
baseline measured in the same run, the eager LightningModule's sampler for the same frame.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bivo.data.grid import ego_grid
from bivo.data.trajectories import accept, sample, uniforms


def _median_ms(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--artifact")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from bivo.models.generator import BiVOGenerator

    eager = BiVOGenerator().eval().sampler()
    if args.artifact:
        from bivo.plan.artifacts import load_artifact

        run = load_artifact(args.artifact)
    else:
        ex = (torch.zeros(2, 8, 80, 80), torch.zeros(2, 1, 80, 80), torch.rand(2, 3, 4))
        batch, n = torch.export.Dim("batch", min=1), torch.export.Dim("samples", min=1)
        run = torch.export.export(eager, ex, dynamic_shapes=({0: batch}, {0: batch}, {0: batch, 1: n}),
                                  strict=False).module()
    g = torch.Generator().manual_seed(0)
    road = (torch.rand(1, 8, 80, 80, generator=g) < 0.3).float()
    obs = torch.randint(0, 3, (1, 80, 80), generator=g)
    cond = torch.where(obs == 2, 0.5, obs.float())[:, None]
    c2f = torch.tensor(ego_grid().cell_to_frame(), dtype=torch.float32)
    with torch.no_grad():
        u = uniforms(1, args.samples, g)
        t_net = _median_ms(lambda: run(road, cond, u), args.repeats)
        traj, _ = run(road, cond, u)
        t_filter = _median_ms(lambda: accept(traj, obs, c2f), args.repeats)
        t_all = _median_ms(lambda: sample(run, road, cond, obs, c2f, args.samples, generator=g), args.repeats)
        t_eager = _median_ms(lambda: sample(eager, road, cond, obs, c2f, args.samples, generator=g), args.repeats)
        rate = accept(traj, obs, c2f)[2]
    print(f"sampling {args.samples} trajectories for one frame, CPU, {args.threads} thread(s), median of "
          f"{args.repeats}")
    print(f"  generator sampler (context, starts, codes, decoding) {t_net:8.2f} ms")
    print(f"  filters (occluded start, dynamic limits)             {t_filter:8.2f} ms   "
          f"(acceptance {rate:.0%} on random inputs)")
    print(f"  total (artifact)                                     {t_all:8.2f} ms")
    print(f"  total (eager LightningModule)                        {t_eager:8.2f} ms   "
          f"ratio artifact/eager {t_all / t_eager:.2f}")


if __name__ == "__main__":
    main()
