"""A figure of cache frames written to a file: one frame (PNG), a strip of a scene's frames (PNG)
or an animated GIF, with every method's plan (what `bivo render` does; the drawing itself is
:mod:`bivo.evaluation.render`). Everything is checked and computed before anything is written.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bivo.errors import BivoError
from bivo.plot import FRAME_LAYERS as LAYERS

#: The file types a figure can be written as.
FORMATS = (".png", ".gif")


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
