"""Sampling 1000 occluded road users for one frame: generator sampler + filters, on CPU.

    python benchmarks/sampling.py [--artifact artifacts/generator] [--samples 1000] [--repeats 50]
        [--threads 1] [--hidden 256 128 64]

Without --artifact freshly initialised BiVO generators are exported in memory, one per
`--hidden` width of the encoder, prior and decoder MLPs (timings do not depend on the
weights; the first width is the default model's, the baseline). Prints the median time of
each part and of the whole per width, with the ratio to the baseline measured in the same
run, and the eager LightningModule's sampler of the baseline for the same frame. The filters
hold each sample to its own class's limits (`bivo.data.trajectories.accept`).

Then the baseline's parts, eager, in the same run (per-frame features, start draw, cell
features, code prior, decoder) and the matrix products of the prior's and decoder's linear
layers alone. Every sample's prior and decoder row is distinct (the start's position inside
its cell is an input of both; the count is printed), so any path whose samples equal these
bit for bit computes at least these products: the floor under the 2 ms target (issue 18).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from bivo.data.grid import ego_grid
from bivo.data.trajectories import accept, sample, uniforms
from bivo.models.generator_networks import GeneratorNet, _inverse_cdf


def _median_ms(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def _interleaved_ms(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, tuple[float, float]]:
    """(median, min) ms of each function, timed in turn within each repeat (so a shared machine's
    load weighs on all alike; the min is the least disturbed run)."""
    for fn in fns.values():
        fn()
    ts: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[name].append((time.perf_counter() - t) * 1e3)
    return {name: (statistics.median(v), min(v)) for name, v in ts.items()}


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


def _linears(mlp: torch.nn.Module) -> list[torch.nn.Linear]:
    """The per-sample linear layers of a `SplitMLP` (its context layer runs once per frame)."""
    return [mlp.local] + [m for m in mlp.rest if isinstance(m, torch.nn.Linear)]


def _chain(layers: list[torch.nn.Linear], x: torch.Tensor) -> torch.Tensor:
    """The linear layers applied in turn, without the activations between them."""
    for m in layers:
        x = m(x)
    return x


def _parts(net: GeneratorNet, road, cond, u, repeats: int) -> None:
    """Prints the eager sampler's parts (ms, median and min of `repeats`) as `GeneratorSampler` runs them."""
    g, (h, w) = net.grid, net.grid.shape
    c, maps, logits = net.features(road, cond)
    log_start = torch.log_softmax(logits, -1)
    idx = _inverse_cdf(log_start, u[..., 0])
    cls, cells = idx // (h * w), idx % (h * w)
    start = torch.stack([g.x_min + (cells % w + u[..., 1]) * g.resolution_m,
                         g.y_max - (cells // w + u[..., 2]) * g.resolution_m], -1)
    local = net.local(net.cell_features(maps, cells), start, cls)
    log_code = torch.log_softmax(net.prior(local, c), -1)
    k = _inverse_cdf(log_code, u[..., 3:4])
    z = net.codebook[k[..., 0]]
    chains = [(_linears(net.prior), local), (_linears(net.decoder), torch.cat([z, local], -1))]
    parts = {
        "per-frame features (context CNN, start head)": lambda: net.features(road, cond),
        "start draw (softmax, inverse CDF over (class, cell))": lambda: _inverse_cdf(torch.log_softmax(logits, -1),
                                                                                    u[..., 0]),
        "cell features and per-sample inputs": lambda: net.local(net.cell_features(maps, cells), start, cls),
        "code prior and its draw": lambda: _inverse_cdf(torch.log_softmax(net.prior(local, c), -1), u[..., 3:4]),
        "decoder": lambda: net.decode(z, local, c, start),
        "floor: the prior's and decoder's matrix products": lambda: [_chain(ms, x) for ms, x in chains],
    }
    for name, (t, t_min) in _interleaved_ms(parts, repeats).items():
        print(f"  {name:52s} {t:8.2f} ms   (min {t_min:.2f})")
    n_tuples = len(torch.unique(torch.stack([cls[0], cells[0], k[0, :, 0]], -1), dim=0))
    n_rows = len(torch.unique(torch.cat([z, local], -1)[0], dim=0))
    print(f"  distinct (class, cell, code) {n_tuples}, distinct decoder input rows {n_rows}, of {u.shape[1]} "
          "samples (this frame)")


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
            print(f"parts of the eager sampler ({runs[0][0]}; exact, so every row is evaluated):")
            _parts(eager.net, road, cond, u, args.repeats)


if __name__ == "__main__":
    main()
