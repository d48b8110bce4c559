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

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bivo.errors import BivoError
from bivo.plot import FRAME_LAYERS as LAYERS

from .synth import positive_int

FORMATS = (".png", ".gif")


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


def _frames(cache: Any, frame: int | None, scene: str | None, frame_in_scene: int | None, out: Path,
            panels: int, every: int) -> tuple[str, list[int]]:
    """(kind, frame rows): kind is 'frame', 'strip' or 'gif'."""
    from bivo.evaluation.render import strip_frames

    n = cache.n_frames
    if frame is not None:
        if frame_in_scene is not None:
            raise BivoError("--frame-in-scene goes with --scene, not with --frame")
        if not 0 <= frame < n:
            raise BivoError(f"--frame {frame} out of range: {cache.location} has frame rows 0 to {n - 1}")
        rows, kind = [frame], "frame"
    else:
        try:
            s = cache.scene_index(scene)
        except KeyError:
            names = cache.scene_names
            raise BivoError(f"--scene {scene!r}: no such scene in {cache.location} ({len(names)} scenes, "
                            f"{names[0]} .. {names[-1]})") from None
        span = cache.scene_frames(s)
        if frame_in_scene is not None:
            if not 0 <= frame_in_scene < len(span):
                raise BivoError(f"--frame-in-scene {frame_in_scene} out of range: {scene} has keyframes 0 to "
                                f"{len(span) - 1}")
            rows, kind = [span[frame_in_scene]], "frame"
        elif out.suffix.lower() == ".gif":
            rows, kind = list(span)[::every], "gif"
        else:
            rows, kind = strip_frames(cache, s, panels), "strip"
    if kind == "frame" and out.suffix.lower() != ".png":
        raise BivoError(f"--out {out}: one frame renders to a .png file (a .gif is for a whole --scene)")
    return kind, rows


def render(cache_path: str | Path, out: str | Path, frame: int | None = None, scene: str | None = None,
           frame_in_scene: int | None = None, artifacts: str | Path | None = None, samples: int = 1000,
           seed: int = 0, panels: int = 5, every: int = 1, fps: float = 2.0, dpi: int | None = None,
           layers: Sequence[str] = LAYERS, plans: Sequence[str] | None = None) -> dict:
    """Check the inputs, plan the frames, draw them to ``out`` (see the module docstring); BivoError on bad input.

    Returns ``{"path", "kind" (frame / strip / gif), "frames" (cache rows), "size_px", "methods", "seconds"}``.
    """
    from bivo.data.cache import open_cache
    from bivo.data.paths import check_parent_writable
    from bivo.evaluation import render as R
    from bivo.evaluation.method_set import render_methods

    t0 = time.perf_counter()
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise BivoError(f"--out {out}: the file name must end in .png or .gif")
    if out.is_dir():
        raise BivoError(f"--out {out} is a folder; name a .png or .gif file")
    check_parent_writable(out)
    if (frame is None) == (scene is None):
        raise BivoError("give either --frame N or --scene NAME")
    cache = open_cache(cache_path)
    kind, rows = _frames(cache, frame, scene, frame_in_scene, out, panels, every)
    methods = render_methods(cache, artifacts, samples)
    try:
        views = R.frame_views(cache, rows, methods, seed=seed)
    except ValueError as err:
        raise BivoError(str(err)) from None
    planned = list(dict.fromkeys(n for v in views for n in v.plans))
    if plans is not None:
        unknown = [m for m in plans if m not in planned]
        if unknown:
            raise BivoError(f"--plans {unknown[0]!r}: not a method planned here ({', '.join(planned) or 'none'})")
    grid = cache.ego_grid
    ego_size = tuple(cache.attrs.get("config", {}).get("ego_size_m", (1.73, 4.084)))
    kw = {"layers": layers, "plans": plans}
    if kind == "frame":
        d = dpi or R.PNG_DPI
        R.write_frame_png(out, views[0], grid, d, ego_size, **kw)
        size = R.frame_size_px(d)
    elif kind == "strip":
        d = dpi or R.PNG_DPI
        R.write_strip_png(out, views, grid, d, ego_size, **kw)
        size = R.strip_size_px(len(views), d)
    else:
        d = dpi or R.GIF_DPI
        R.write_gif(out, views, grid, d, fps, ego_size, **kw)
        size = R.frame_size_px(d)
    if plans is not None:
        planned = [m for m in planned if m in plans]
    return {"path": str(out), "kind": kind, "frames": rows, "size_px": size, "methods": planned,
            "seconds": time.perf_counter() - t0}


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
