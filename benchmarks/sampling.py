"""Sampling 1000 occluded road users for one frame: generator sampler + filters, on CPU.

    python benchmarks/sampling.py [--artifact artifacts/generator] [--samples 1000] [--repeats 50]
        [--threads 1] [--hidden 256 128 64]

Without --artifact freshly initialised BiVO generators are exported in memory, one per
`--hidden` width of the encoder, prior and decoder MLPs (timings do not depend on the
weights; the first width is the default model's, the baseline). Prints the median time of
each part and of the whole per width, with the ratio to the baseline measured in the same
run, and the eager LightningModule's sampler of the baseline for the same frame. The filters
hold each sample to its own class's limits (`bivo.data.trajectories.accept`).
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


def _exported(eager):
    ex = (torch.zeros(2, 8, 80, 80), torch.zeros(2, 1, 80, 80), torch.rand(2, 3, 4))
    batch, n = torch.export.Dim("batch", min=1), torch.export.Dim("samples", min=1)
    return torch.export.export(eager, ex, dynamic_shapes=({0: batch}, {0: batch}, {0: batch, 1: n}),
                               strict=False).module()


def _measure(run, road, cond, obs, c2f, u, g, n: int, repeats: int) -> tuple[float, float, float, float]:
    """(sampler ms, filters ms, whole `sample` ms, acceptance) of one sampler on one frame."""
    t_net = _median_ms(lambda: run(road, cond, u), repeats)
    traj, _, cls = run(road, cond, u)
    t_filter = _median_ms(lambda: accept(traj, obs, c2f, cls=cls), repeats)
    t_all = _median_ms(lambda: sample(run, road, cond, obs, c2f, n, generator=g), repeats)
    return t_net, t_filter, t_all, accept(traj, obs, c2f, cls=cls)[2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--artifact")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256, 128, 64])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from bivo.models.generator import TrajectoryGenerator

    g = torch.Generator().manual_seed(0)
    road = (torch.rand(1, 8, 80, 80, generator=g) < 0.3).float()
    obs = torch.randint(0, 3, (1, 80, 80), generator=g)
    cond = torch.where(obs == 2, 0.5, obs.float())[:, None]
    c2f = torch.tensor(ego_grid().cell_to_frame(), dtype=torch.float32)
    runs = []
    if args.artifact:
        from bivo.plan.artifacts import load_artifact

        runs.append((f"artifact {args.artifact}", load_artifact(args.artifact), None))
    eager = None
    for h in ([] if args.artifact else args.hidden):
        torch.manual_seed(0)
        e = TrajectoryGenerator("fused", hidden=h).eval().sampler()
        eager = eager or e
        runs.append((f"hidden {h}", _exported(e), e))
    print(f"sampling {args.samples} road users for one frame, CPU, {args.threads} thread(s), median of "
          f"{args.repeats}")
    base = None
    with torch.no_grad():
        u = uniforms(1, args.samples, g)
        for name, run, _ in runs:
            t_net, t_filter, t_all, rate = _measure(run, road, cond, obs, c2f, u, g, args.samples, args.repeats)
            base = base or t_all
            print(f"{name}:")
            print(f"  generator sampler (context, starts, codes, decoding) {t_net:8.2f} ms")
            print(f"  filters (occluded start, each class's limits)        {t_filter:8.2f} ms   "
                  f"(acceptance {rate:.0%} on random inputs)")
            print(f"  total                                                {t_all:8.2f} ms   "
                  f"ratio to {runs[0][0]} {t_all / base:.2f}")
        if eager is not None:
            t_eager = _median_ms(lambda: sample(eager, road, cond, obs, c2f, args.samples, generator=g), args.repeats)
            print(f"eager LightningModule ({runs[0][0]}): total {t_eager:8.2f} ms   ratio exported/eager "
                  f"{base / t_eager:.2f}")


if __name__ == "__main__":
    main()
