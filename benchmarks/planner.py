"""One planning step with every candidate: batched torch against a per-candidate loop.

Run: .venv/bin/python benchmarks/planner.py [--frames 64] [--samples 1000] [--visible 20]
                                           [--repeats 30] [--threads 1 2] [--device cpu]
                                           [--compare main [--rounds 100]]
Scene per frame (float32, ego frame): the cache's 16 lane rows of 40 points (three lanes
ahead, two oncoming, two turning branches, parallel streets), a goal on the ego's lane near
the constant-speed point, ``--visible`` agents driving along the lanes (weight 1) and
``--samples`` sampled occluded trajectories (weight pi_e / K), 11 states each.

Sides, measured in the same run on the same inputs:
  batched:   ``Planner.plan`` (generate, compact, cost every valid candidate at once), on a new
             frame (``frame_cache=0``: nothing reused), and again on the same frame tensors
             with the candidates and agent-independent terms kept (``Planner``'s frame cache:
             the replay's case, where every method plans the same frames with its own agents);
  loop:      the same candidates, then the cost of one candidate at a time (a Python loop over
             candidates, each call vectorised over agents and steps), then the argmin.
  --compare REF: the planner as it is at git revision REF (its bivo/plan modules, loaded
             side by side), alternating with this one call by call on the same frames, so both
             see the same machine load; prints both and their ratio per round, and whether both
             chose the same plans (one frame and the ``--frames`` batch).
Prints the load average, per torch thread count the median (and best) ms per step for one
frame and frames/s for ``--frames`` frames in one batch (against ``--frames`` single-frame
calls), the CPU time of this thread per step (``time.thread_time``: on a shared machine it
leaves out the time the process waits for a core), the speed-ups over the loop, and whether
both sides chose the same plans. On a small, shared CPU one intra-op thread is usually
fastest for a single frame (the ops are small); more threads pay off for batches. The code is
device-agnostic: ``--device cuda`` runs the same step on a GPU.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from bivo.plan import Planner, PlannerConfig, agent_set
from bivo.plan.cost import trajectory_cost

P, L, K = 40, 16, 11


def turn(s: torch.Tensor, y0: float, x0: float, r: float) -> torch.Tensor:
    """A row along y = y0 that turns 90 deg at x0 on radius |r| (r > 0: left), then runs straight."""
    arc = abs(r) * math.pi / 2
    u = (s - x0).clamp(0.0, arc)  # arc length into the turn
    th = u / abs(r)
    after = (s - x0 - arc).clamp_min(0.0)
    x = torch.where(s < x0, s, x0 + abs(r) * torch.sin(th))
    y = torch.where(s < x0, torch.full_like(s, y0), y0 + r * (1 - torch.cos(th)) + math.copysign(1.0, r) * after)
    return torch.stack([x, y, math.copysign(1.0, r) * th], -1)


def lane_rows() -> tuple[torch.Tensor, torch.Tensor]:
    """16 rows [L, P, 3] of 2 m spaced points from 10 m behind the ego, and their mask."""
    s = torch.arange(P, dtype=torch.float64) * 2.0 - 10.0
    rows = []
    for y in (-3.5, 0.0, 3.5):  # lanes of the ego's direction
        rows.append(torch.stack([s, torch.full_like(s, y), torch.zeros_like(s)], -1))
    for y in (7.0, 10.5):  # oncoming lanes
        rows.append(torch.stack([-s + 58.0, torch.full_like(s, y), torch.full_like(s, math.pi)], -1))
    for y0, x0, r in ((-3.5, 20.0, -15.0), (0.0, 25.0, 25.0)):  # right and left turns branching off
        rows.append(turn(s, y0, x0, r))
    for i in range(L - len(rows)):  # parallel streets and their oncoming lanes, 18-40 m away
        y = (18.0 + 3.5 * (i // 2)) * (1 if i % 2 == 0 else -1)
        yaw = 0.0 if (i // 2) % 2 == 0 else math.pi
        x = s if yaw == 0.0 else -s + 58.0
        rows.append(torch.stack([x, torch.full_like(s, y), torch.full_like(s, yaw)], -1))
    lanes = torch.stack(rows).float()
    return lanes, torch.ones(L, P, dtype=torch.bool)


def make_frames(b: int, n_visible: int, n_samples: int, pi_e: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lanes, mask = lane_rows()
    t = torch.arange(K, dtype=torch.float32) * 0.5
    v0 = 5.0 + 10.0 * torch.rand(b, generator=g)
    ego = torch.zeros(b, 7)
    ego[:, 3] = v0
    goal = torch.zeros(b, 3)
    goal[:, 0] = v0 * 5.0 + torch.randn(b, generator=g)
    goal[:, 1] = 0.3 * torch.randn(b, generator=g)
    # Visible agents: on the five straight lanes, at lane speed.
    lane_y = torch.tensor([-3.5, 0.0, 3.5, 7.0, 10.5])
    li = torch.randint(0, 5, (b, n_visible), generator=g)
    sign = torch.where(li >= 3, -1.0, 1.0)
    x0 = -10.0 + 70.0 * torch.rand(b, n_visible, generator=g)
    v = sign * (3.0 + 10.0 * torch.rand(b, n_visible, generator=g))
    vis = torch.stack([x0[..., None] + v[..., None] * t, lane_y[li][..., None].expand(-1, -1, K)], -1)
    # Sampled occluded trajectories: anywhere in the scene, any direction, up to 12 m/s.
    p0 = torch.stack(
        [60.0 * torch.rand(b, n_samples, generator=g), 30.0 * torch.rand(b, n_samples, generator=g) - 15], -1
    )
    vel = (torch.rand(b, n_samples, 2, generator=g) * 2 - 1) * 12.0
    samp = p0[:, :, None] + vel[:, :, None] * t[:, None]
    xy, am, w = agent_set(vis, torch.ones(b, n_visible, K, dtype=torch.bool), samp, None, pi_e=pi_e)
    return (ego, goal, lanes.expand(b, -1, -1, -1).contiguous(), mask.expand(b, -1, -1).contiguous(), xy, am, w)


def loop_plan(planner: Planner, ego, goal, lanes, mask, xy, am, w) -> torch.Tensor:
    """Reference: the cost of one candidate at a time, then the argmin; returns the slots [B]."""
    cfg = planner.config
    cand = planner.candidates(ego, goal, lanes, mask)
    slots = []
    for b in range(ego.shape[0]):
        best, best_slot = math.inf, -1
        for j in cand.valid[b].nonzero().flatten().tolist():
            c = trajectory_cost(
                cand.traj[b : b + 1, j : j + 1],
                goal[b : b + 1],
                lanes[b : b + 1],
                mask[b : b + 1],
                xy[b : b + 1],
                am[b : b + 1],
                w[b : b + 1],
                cfg,
            ).total.item()
            if c < best:
                best, best_slot = c, j
        slots.append(best_slot)
    return torch.tensor(slots)


def timings(fn, repeats: int) -> tuple[float, float, float]:
    """(median, best, median CPU) time of ``fn`` in ms, after one warm-up call."""
    fn()
    times, cpu = [], []
    for _ in range(repeats):
        c, t = time.thread_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
    return 1e3 * statistics.median(times), 1e3 * min(times), 1e3 * statistics.median(cpu)


#: The modules of the standalone planner, as `--compare` loads them from another revision.
PLANNER_MODULES = ("planner", "cost", "candidates", "spline", "lanes", "config", "tensors")


def planner_at(ref: str):
    """The ``bivo.plan.planner`` module as it is at git revision ``ref``, imported as ``bivo_at_ref``.

    Its modules are written to a temporary package (removed at exit) with their ``bivo.plan.``
    imports renamed; ones the revision lacks are left out.
    """
    repo = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="bivo_ref_"))
    atexit.register(shutil.rmtree, tmp, True)
    pkg = tmp / "bivo_at_ref" / "plan"
    pkg.mkdir(parents=True)
    (pkg.parent / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    for name in PLANNER_MODULES:
        out = subprocess.run(["git", "-C", str(repo), "show", f"{ref}:bivo/plan/{name}.py"], capture_output=True,
                             text=True)
        if out.returncode == 0:
            (pkg / f"{name}.py").write_text(out.stdout.replace("bivo.plan.", "bivo_at_ref.plan."))
    sys.path.insert(0, str(tmp))
    return importlib.import_module("bivo_at_ref.plan.planner"), importlib.import_module("bivo_at_ref.plan.config")


def compare(ref: str, inputs, batch, rounds: int) -> None:
    """This planner against the one at ``ref``, call by call on one frame ``inputs`` (module
    docstring); their plans compared on it and on ``batch``."""
    mod, cfg_mod = planner_at(ref)
    sides = {
        "this, new frame": Planner(PlannerConfig(frame_cache=0)),
        f"{ref}, new frame": mod.Planner(_config(cfg_mod, frame_cache=0)),
        "this, same frame again": Planner(PlannerConfig()),
        f"{ref}, same frame again": mod.Planner(_config(cfg_mod)),
    }
    same = {}
    for name, x in (("1 frame", inputs), (f"{batch[0].shape[0]} frames", batch)):
        a, b = (sides[k].plan(*x) for k in ("this, new frame", f"{ref}, new frame"))
        same[name] = bool((a.slot == b.slot).all())
    wall = {k: [] for k in sides}
    cpu = {k: [] for k in sides}
    for p in sides.values():
        p.plan(*inputs)
    load0 = os.getloadavg()[0]
    for _ in range(rounds):
        for k, p in sides.items():
            c, t = time.thread_time(), time.perf_counter()
            p.plan(*inputs)
            wall[k].append(time.perf_counter() - t)
            cpu[k].append(time.thread_time() - c)
    print()
    print(f"against {ref}, alternating call by call, {rounds} rounds, torch threads {torch.get_num_threads()}, "
          f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}; same plans: "
          + ", ".join(f"{k} {v}" for k, v in same.items()))
    print(f"{'':34s} {'median ms':>10s} {'best ms':>9s} {'CPU ms':>8s}")
    for k in sides:
        print(f"{k:34s} {1e3 * statistics.median(wall[k]):10.2f} {1e3 * min(wall[k]):9.2f} "
              f"{1e3 * statistics.median(cpu[k]):8.2f}")
    for case in ("new frame", "same frame again"):
        a, b = cpu[f"this, {case}"], cpu[f"{ref}, {case}"]
        ratio = statistics.median([x / y for x, y in zip(a, b)])
        walls = statistics.median(wall[f"this, {case}"]) / statistics.median(wall[f"{ref}, {case}"])
        print(f"this / {ref}, {case}: {ratio:.2f} (median over rounds of the CPU-time ratio), "
              f"{walls:.2f} (wall medians)")


def _config(cfg_mod, **kw):
    """The other revision's PlannerConfig with those of ``kw`` it knows."""
    fields = cfg_mod.PlannerConfig.__dataclass_fields__
    return cfg_mod.PlannerConfig(**{k: v for k, v in kw.items() if k in fields})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--visible", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=sorted({1, len(os.sched_getaffinity(0))}),
        help="torch intra-op thread counts to measure (default: 1 and all cores)",
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compare", metavar="REF", help="also time the planner of git revision REF, interleaved")
    ap.add_argument("--rounds", type=int, default=100, help="rounds of the --compare run")
    args = ap.parse_args()
    planner = Planner(PlannerConfig(frame_cache=0))  # every call plans new frames
    cached = Planner(PlannerConfig())  # keeps the frames' candidates between calls
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    batch = [x.to(dev) for x in make_frames(args.frames, args.visible, args.samples, planner.config.pi_e)]
    one = [x[:1] for x in batch]

    def run(inputs, p=planner):
        out = p.plan(*inputs)
        sync()
        return out

    res1 = run(one)
    resb = run(batch)
    n_slots = planner.candidates(*one[:4]).num
    print(
        f"device {dev}, float32; cores available {len(os.sched_getaffinity(0))}, load average {os.getloadavg()[0]:.2f}"
    )
    print(
        f"one frame: {n_slots} candidate slots, {int(res1.candidates.valid.sum())} valid, {one[4].shape[1]} agents "
        f"({args.visible} visible + {args.samples} sampled), {K} states; batch of {args.frames}: "
        f"{resb.candidates.num} candidates costed per frame"
    )
    sub = slice(0, min(8, args.frames))  # the loop reference is slow; check its choice on a few frames
    same1 = bool((loop_plan(planner, *one) == res1.slot.cpu()).all())
    same_b = bool((loop_plan(planner, *[x[sub] for x in batch]) == resb.slot[sub].cpu()).all())
    same_c = bool((run(one, cached).slot == res1.slot).all() and (run(one, cached).slot == res1.slot).all())
    print(f"same plans as the per-candidate loop: 1 frame {same1}, first {sub.stop} frames of the batch {same_b}; "
          f"cached frame {same_c}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        t_gen = timings(lambda: (planner.candidates(*one[:4], only_in_use=True).compact(), sync()), args.repeats)
        t_plan = timings(lambda: run(one), args.repeats)
        t_warm = timings(lambda: run(one, cached), args.repeats)
        t_loop = timings(lambda: loop_plan(planner, *one), max(3, args.repeats // 10))
        t_batch = timings(lambda: run(batch), max(3, args.repeats // 5))
        t_singles = timings(lambda: [run([x[b : b + 1] for x in batch]) for b in range(args.frames)], 3)
        print()
        print(f"torch threads {torch.get_num_threads()}")
        print(f"{'':44s} {'median ms':>10s} {'best ms':>9s} {'CPU ms':>8s} {'frames/s':>9s}")
        rows = [
            ("1 frame: candidates (generate + compact)", t_gen, 1),
            ("1 frame: Planner.plan, new frame", t_plan, 1),
            ("1 frame: Planner.plan, same frame again", t_warm, 1),
            ("1 frame: per-candidate loop", t_loop, 1),
            (f"{args.frames} frames: one Planner.plan call", t_batch, args.frames),
            (f"{args.frames} frames: {args.frames} single-frame calls", t_singles, args.frames),
        ]
        for name, (med, best, cpu), n in rows:
            print(f"{name:44s} {med:10.2f} {best:9.2f} {cpu:8.2f} {1e3 * n / med:9.0f}")
        print(f"speed-up of Planner.plan over the per-candidate loop (1 frame, medians): {t_loop[0] / t_plan[0]:6.1f}x "
              f"(new frame), {t_loop[0] / t_warm[0]:6.1f}x (same frame again); CPU time: "
              f"{t_loop[2] / t_plan[2]:6.1f}x, {t_loop[2] / t_warm[2]:6.1f}x")
        print(
            f"speed-up of one {args.frames}-frame call over single-frame calls (medians): "
            f"{t_singles[0] / t_batch[0]:6.1f}x"
        )
        if args.compare:
            compare(args.compare, one, batch, args.rounds)


if __name__ == "__main__":
    main()
