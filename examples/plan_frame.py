"""Plan one cache frame with an exported BiVO generator and draw it (bivo.data, evaluation, plan, plot; no Lightning).

The frame comes from the public dataset (`FrameDataset`), the generator from `bivo export`
(torch alone loads it), the plans from bivo's planner: once seeing only the visible agents
(Occlusion agnostic), once with the generator's samples of hidden agents as well (BiVO). Both
plans are scored with every agent's true future (the hindsight cost, lower is better).

    python examples/plan_frame.py CACHE.zarr ARTIFACTS [--split test] [--frame N] [--samples 200] [--out plan.png]

CACHE must have M_ego (`bivo fuse`); ARTIFACTS is a `bivo export` folder with `generator/`.
"""

from __future__ import annotations

import argparse

import torch

from bivo.data.datasets import FrameDataset
from bivo.evaluation.estimators import estimate_pi_e
from bivo.evaluation.generator_model import GeneratorOcclusionModel
from bivo.evaluation.methods import start_in_occluded
from bivo.plan import Planner, agent_set
from bivo.plot import item_figure, save_figure

FIELDS = ["ego", "obs_ogm", "road", "lanes", "m_ego", "agents", "ids"]


def ego_state_at_t(item: dict, previous: dict) -> torch.Tensor:
    """The ego state [7] at t in its own frame: at the origin, velocity and acceleration by backward
    differences over the real time since the previous keyframe `previous` (as preprocessing does)."""
    dt = float(item["timestamp_us"] - previous["timestamp_us"]) / 1e6  # nuScenes keyframes: roughly 0.5 s
    last = item["ego_past"][-1].double()  # the state at the previous keyframe, in the ego frame at t
    v = -last[:2] / dt
    a = (v - last[3:5]) / dt
    return torch.cat([torch.zeros(3, dtype=torch.float64), v, a])


def pick_frame(ds: FrameDataset) -> int:
    """The first item with a whole ego past and future and at least one hidden agent."""
    for i in range(1, len(ds)):
        it = ds[i]
        if it["ego_past_mask"].all() and it["ego_future_mask"].all() and (~it["agents_visible"]).any():
            return i
    raise SystemExit("no frame with a full ego past and future and a hidden agent")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("artifacts", help="bivo export folder with generator/")
    ap.add_argument("--split", default="test", help="bivo split to read (default test: frames no model trained on)")
    ap.add_argument("--frame", type=int, help="item of the split (default: the first with a hidden agent)")
    ap.add_argument("--samples", type=int, default=200, help="generator samples (default 200)")
    ap.add_argument("--out", default="plan.png")
    args = ap.parse_args()

    ds = FrameDataset(args.cache, split=args.split, fields=FIELDS)
    i = pick_frame(ds) if args.frame is None else args.frame
    # Items of a split are its scenes' keyframes in time order: the previous item is the previous keyframe.
    item, previous = ds[i], ds[max(i - 1, 0)]
    if i < 1 or previous["scene"] != item["scene"] or not item["ego_past_mask"][-1]:
        raise SystemExit(f"item {i} is its scene's first keyframe: the ego's velocity at t is unknown")
    grid = ds.ego_grid

    # The planner's inputs, a batch of one frame (ego frame at t, metres).
    ego, goal = ego_state_at_t(item, previous)[None], item["ego_future"][-1].double()[None]
    lanes, lanes_mask = item["lanes"].double()[None], item["lanes_mask"][None]
    state, future = item["agents_state"].double(), item["agents_future"].double()
    xy = torch.cat([state[:, None, :2], future[..., :2]], 1)[None]  # [1, N, 11, 2]: t .. t+5 s
    mask = torch.cat([torch.ones(len(state), 1, dtype=torch.bool), item["agents_future_mask"]], 1)[None]
    seen = item["agents_visible"]

    # Hidden agents sampled by the generator, kept if they start in hidden space (the paper's filter).
    model = GeneratorOcclusionModel(f"{args.artifacts}/generator", grid, args.samples)
    grids = {"road": item["road"][None], "obs_ogm": item["obs_ogm"][None], "fused": item["m_ego"][None]}
    s_xy, s_mask = model.sample(grids)
    s_xy, s_mask = s_xy.double(), s_mask & start_in_occluded(s_xy[:, :, 0], grids["obs_ogm"], grid)[..., None]
    pi_e = estimate_pi_e(args.cache)  # the weight the samples share, from the training split

    planner = Planner()
    plans, costs = {}, {}
    for name, agents in (("Occlusion agnostic", agent_set(xy[:, seen], mask[:, seen])),
                         ("BiVO", agent_set(xy[:, seen], mask[:, seen], s_xy, s_mask, pi_e))):
        traj = planner.plan(ego, goal, lanes, lanes_mask, *agents).traj
        plans[name] = traj[0].numpy()
        costs[name] = float(planner.hindsight_cost(traj, goal, lanes, lanes_mask, xy, mask).total[0])

    kept = s_mask.any(-1)[0]
    print(f"{item['scene_name']}, frame row {int(item['frame'])}: {int((~seen).sum())} hidden agents, "
          f"{int(kept.sum())} of {args.samples} samples start in hidden space; hindsight cost "
          + ", ".join(f"{n} {c:.2f}" for n, c in costs.items()))
    fig = item_figure(item, grid, ds.road_channels, samples_xy=s_xy[0, kept].numpy(),
                      samples_mask=s_mask[0, kept].numpy(), samples_label="BiVO samples", plans=plans,
                      plan_costs=costs, goal=goal[0].numpy())
    save_figure(fig, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
