"""`bivo render`: a figure of one cache frame, a strip of a scene's frames, or an animated GIF.

    bivo render --cache PATH --frame N --out fig.png [--artifacts DIR]
    bivo render --cache PATH --scene NAME --frame-in-scene K --out fig.png
    bivo render --cache PATH --scene NAME --out strip.png | anim.gif [--artifacts DIR]
    ... [--layers road hidden agents plans goal] [--plans Oracle "Occlusion agnostic" BiVO]

`--frame N` is the global frame row of the cache (0 .. frames - 1, as in `frames/*` and
`plan_frames.csv`); `--frame-in-scene K` is the K-th keyframe (0-based) of `--scene`. The
layers are those of `bivo.evaluation.render`; the plans are Oracle, Occlusion agnostic and,
with `fused/ego_ogm` in the cache, the DriverSensor heuristic; `--artifacts` (a `bivo export`
folder with `generator/`, and optionally `traj-cvae/`) adds BiVO (whose samples are drawn)
and the Trajectory CVAE, as `bivo evaluate plan` builds them
(`bivo.evaluation.method_set.render_methods`). `--layers` picks what is drawn (default all of
`bivo.evaluation.render.LAYERS`), `--plans` whose plans (default all). Everything is checked
and computed before anything is written; the file is written to a temporary name and renamed.
"""

from __future__ import annotations

from bivo.evaluation.render_file import render
from bivo.plot import FRAME_LAYERS as LAYERS

from .synth import positive_int


def add_parser(sub) -> None:
    p = sub.add_parser("render", help="figure of a cache frame (PNG), a scene strip (PNG) or animation (GIF)",
                       description="Draw cache frames in the ego frame: road layers, hidden space, M_ego, agents "
                                   "(truth), BiVO's samples and each method's chosen plan.")
    p.add_argument("--cache", required=True, help="the cache (bivo preprocess; bivo fuse adds M_ego)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--frame", type=int, metavar="N", help="global frame row of the cache (0-based)")
    which.add_argument("--scene", metavar="NAME", help="scene name, e.g. scene-0014: a strip (.png) or GIF (.gif)")
    p.add_argument("--frame-in-scene", type=int, metavar="K",
                   help="with --scene: only the scene's K-th keyframe (0-based), as one figure")
    p.add_argument("--artifacts", metavar="DIR",
                   help="bivo export folder with generator/ (BiVO) and optionally traj-cvae/")
    p.add_argument("--out", required=True, help="output file: .png (frame or strip) or .gif (scene animation)")
    p.add_argument("--samples", type=positive_int, default=1000,
                   help="generator samples per frame when planning (default 1000, as bivo evaluate plan)")
    p.add_argument("--seed", type=int, default=0, help="torch seed of the sampled methods (default 0)")
    p.add_argument("--panels", type=positive_int, default=5,
                   help="strip: this many evenly spaced keyframes with a complete ego future (default 5)")
    p.add_argument("--every", type=positive_int, default=1, help="GIF: every K-th keyframe of the scene (default 1)")
    p.add_argument("--fps", type=float, default=2.0, help="GIF frames per second (default 2: real time)")
    p.add_argument("--dpi", type=positive_int, help="pixels per inch (default 100: 1140 x 800 px a frame)")
    p.add_argument("--layers", nargs="+", metavar="LAYER", choices=LAYERS, default=list(LAYERS),
                   help=f"what to draw (default all: {' '.join(LAYERS)}; the ego and a scale bar always)")
    p.add_argument("--plans", nargs="+", metavar="METHOD",
                   help="draw only these methods' plans, e.g. Oracle 'Occlusion agnostic' BiVO (default all)")
    p.set_defaults(run=run)


def run(args) -> int:
    res = render(args.cache, args.out, frame=args.frame, scene=args.scene, frame_in_scene=args.frame_in_scene,
                 artifacts=args.artifacts, samples=args.samples, seed=args.seed, panels=args.panels,
                 every=args.every, fps=args.fps, dpi=args.dpi, layers=args.layers, plans=args.plans)
    frames = res["frames"]
    what = {"frame": f"frame {frames[0]}", "strip": f"{len(frames)} frames ({frames[0]}..{frames[-1]})",
            "gif": f"{len(frames)} frames ({frames[0]}..{frames[-1]})"}[res["kind"]]
    plans = ", ".join(res["methods"]) if res["methods"] else "none"
    print(f"wrote {res['path']}: {what}, {res['size_px'][0]} x {res['size_px'][1]} px; plans: {plans} "
          f"({res['seconds']:.1f} s)")
    return 0
