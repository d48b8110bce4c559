"""`bivo render` and bivo.evaluation.render: file sizes, frame counts, errors, and where things are drawn.

Runs on the session's 6-scene synthetic cache (``cache_path`` in conftest); the M_ego layer
and the BiVO artifact use a stand-in ``fused/ego_ogm`` (derived from ``gt_ogm``, as in
``tests/test_replay.py``) and an untrained, exported generator: the tests check the
drawing and the command, not the models.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from bivo.cli.main import main
from PIL import Image

from bivo.data.cache import open_cache
from bivo.evaluation import render as R


@pytest.fixture(scope="module")
def fused_cache(stand_in_fused_path) -> Path:
    """The session cache with a stand-in fused/ego_ogm (conftest.py)."""
    return stand_in_fused_path


@pytest.fixture(scope="module")
def artifacts(generator_artifacts) -> Path:
    """An artifacts folder with generator/: an untrained BiVO generator, exported (conftest.py)."""
    return generator_artifacts


def _bivo(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["render", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _occluded_frame(cache) -> tuple[int, int]:
    """(frame row, agent index within the frame) of an occluded agent well inside the map, away from its corners."""
    g = cache.ego_grid
    start, stop = cache.frames["agent_start"][:], cache.frames["agent_stop"][:]
    occ, st = cache.agents["occluded"][:], cache.agents["state"][:]
    for f in range(cache.n_frames):
        for k, a in enumerate(range(start[f], stop[f])):
            x, y = st[a, :2]
            if occ[a] and g.x_min + 15 < x < g.x_max - 5 and g.y_min + 15 < y < g.y_max - 5:
                return f, k
    raise AssertionError("no occluded agent inside the map")


# --------------------------------------------------------------------------------------------
# The command: sizes, frame counts


def test_frame_png_has_the_figure_size(fused_cache, artifacts, tmp_path, capsys):
    c = open_cache(fused_cache)
    frame, _ = _occluded_frame(c)
    out = tmp_path / "figs" / "frame.png"
    rc, stdout, err = _bivo(capsys, "--cache", str(fused_cache), "--frame", str(frame), "--artifacts",
                            str(artifacts), "--samples", "50", "--dpi", "50", "--out", str(out))
    assert rc == 0, err
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (570, 400) == R.frame_size_px(50)
    assert "BiVO" in stdout and "DriverSensor" in stdout and "Oracle" in stdout
    assert [p.name for p in out.parent.iterdir()] == ["frame.png"]  # no temporary file left


def test_scene_gif_has_one_image_per_keyframe(cache_path, tmp_path, capsys):
    c = open_cache(cache_path)
    scene = str(c.scene_names[1])
    span = c.scene_frames(1)
    out = tmp_path / "anim.gif"
    rc, stdout, err = _bivo(capsys, "--cache", str(cache_path), "--scene", scene, "--every", "10", "--dpi", "30",
                            "--out", str(out))
    assert rc == 0, err
    with Image.open(out) as im:
        assert im.format == "GIF" and im.is_animated
        assert im.n_frames == len(range(span.start, span.stop, 10)) == 4
        assert im.size == R.frame_size_px(30) and im.info["loop"] == 0 and im.info["duration"] == 500
    assert f"4 frames ({span.start}..{span.start + 30})" in stdout


def test_scene_strip_and_frame_in_scene(cache_path, tmp_path, capsys):
    c = open_cache(cache_path)
    scene, span = str(c.scene_names[0]), c.scene_frames(0)
    strip = tmp_path / "strip.png"
    rc, _, err = _bivo(capsys, "--cache", str(cache_path), "--scene", scene, "--panels", "3", "--dpi", "30",
                       "--out", str(strip))
    assert rc == 0, err
    with Image.open(strip) as im:
        assert im.size == R.strip_size_px(3, 30)
    rows = R.strip_frames(c, 0, 3)
    full = c.frames["ego_future_mask"][span.start : span.stop].all(1)
    assert rows[0] == span.start and len(rows) == 3 and all(full[r - span.start] for r in rows)
    one = tmp_path / "k.png"
    rc, stdout, err = _bivo(capsys, "--cache", str(cache_path), "--scene", scene, "--frame-in-scene", "7", "--dpi",
                            "30", "--out", str(one))
    assert rc == 0, err
    assert f"frame {span.start + 7}," in stdout
    with Image.open(one) as im:
        assert im.size == R.frame_size_px(30)


# --------------------------------------------------------------------------------------------
# Bad input: one line, exit 2, nothing written


@pytest.mark.parametrize(
    "case",
    ["missing cache", "frame out of range", "unknown scene", "frame in scene out of range", "out under a file",
     "bad extension", "gif of one frame", "artifacts missing", "artifacts without a model",
     "artifacts on a cache without M_ego"],
)
def test_bad_input_is_one_line_exit_2_nothing_written(case, cache_path, fused_cache, artifacts, tmp_path, capsys):
    c = open_cache(cache_path)
    (tmp_path / "empty-arts").mkdir()
    (tmp_path / "arts-ds" / "driver-sensor").mkdir(parents=True)
    (tmp_path / "a-file").write_text("x")
    out = tmp_path / "new" / "fig.png"
    args = {
        "missing cache": ["--cache", str(tmp_path / "nope.zarr"), "--frame", "0"],
        "frame out of range": ["--cache", str(cache_path), "--frame", str(c.n_frames)],
        "unknown scene": ["--cache", str(cache_path), "--scene", "scene-9999"],
        "frame in scene out of range": ["--cache", str(cache_path), "--scene", str(c.scene_names[0]),
                                        "--frame-in-scene", "40"],
        "out under a file": ["--cache", str(cache_path), "--frame", "0", "--out", str(tmp_path / "a-file" / "f.png")],
        "bad extension": ["--cache", str(cache_path), "--frame", "0", "--out", str(tmp_path / "new" / "fig.jpg")],
        "gif of one frame": ["--cache", str(cache_path), "--frame", "0", "--out", str(tmp_path / "new" / "f.gif")],
        "artifacts missing": ["--cache", str(fused_cache), "--frame", "0", "--artifacts", str(tmp_path / "none")],
        "artifacts without a model": ["--cache", str(fused_cache), "--frame", "0", "--artifacts",
                                      str(tmp_path / "arts-ds")],
        "artifacts on a cache without M_ego": ["--cache", str(cache_path), "--frame", "0", "--artifacts",
                                               str(artifacts)],
    }[case]
    if "--out" not in args:
        args += ["--out", str(out)]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rc, stdout, err = _bivo(capsys, *args)
    assert rc == 2, (case, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bivo render: error: "), err
    assert "Traceback" not in err and stdout == ""
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written


def test_a_failed_render_keeps_the_previous_file(cache_path, tmp_path, capsys):
    out = tmp_path / "fig.png"
    out.write_bytes(b"previous")
    rc, _, _ = _bivo(capsys, "--cache", str(cache_path), "--frame", "-1", "--out", str(out))
    assert rc == 2 and out.read_bytes() == b"previous"


def test_artifact_error_names_the_missing_model(fused_cache, tmp_path, capsys):
    (tmp_path / "arts").mkdir()
    rc, _, err = _bivo(capsys, "--cache", str(fused_cache), "--frame", "0", "--artifacts", str(tmp_path / "arts"),
                       "--out", str(tmp_path / "f.png"))
    assert rc == 2 and "no BiVO model" in err and str(tmp_path / "arts" / "generator") in err


# --------------------------------------------------------------------------------------------
# Where things are drawn


def _pixels(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(np.int16).copy()


def _to_pixel(ax, xy: np.ndarray, height: int) -> np.ndarray:
    """Ego-frame metres [N, 2] -> (column, row) of the figure image [N, 2], through matplotlib's transData."""
    d = ax.transData.transform(np.asarray(xy, np.float64).reshape(-1, 2))
    return np.stack([d[:, 0], height - d[:, 1]], -1)


def test_an_occluded_agent_is_drawn_at_its_ego_frame_position(fused_cache, tmp_path):
    """Removing one hidden agent changes exactly the pixels of its box, at transData(its position)."""
    import matplotlib.pyplot as plt

    from bivo.data.geometry import box_corners

    c = open_cache(fused_cache)
    frame, k = _occluded_frame(c)
    (view,) = R.frame_views(c, [frame])
    assert not view.agents_visible[k]
    mask = view.agents_mask.copy()
    mask[k, 1:] = False  # the box alone (its true future line would change pixels elsewhere)
    with_agent = dataclasses.replace(view, agents_mask=mask)
    keep = np.arange(len(view.agents_state)) != k
    without = dataclasses.replace(view, **{f: getattr(view, f)[keep] for f in
                                           ("agents_state", "agents_size", "agents_visible", "agents_xy",
                                            "agents_mask")})
    dpi = 100
    fig_a, ax_a, _ = R.frame_figure(with_agent, c.ego_grid, dpi)
    path = tmp_path / "a.png"
    fig_a.savefig(path, format="png", dpi=dpi)
    with Image.open(path) as im:
        img_a = np.asarray(im.convert("RGB")).astype(np.int16)
    fig_b, _, _ = R.frame_figure(without, c.ego_grid, dpi)
    img_b = _pixels(fig_b)
    assert img_a.shape == img_b.shape == (*R.frame_size_px(dpi)[::-1], 3)
    changed = np.abs(img_a - img_b).max(-1) > 8
    rows, cols = np.nonzero(changed)
    st, size = view.agents_state[k], view.agents_size[k]
    centre = _to_pixel(ax_a, st[:2], img_a.shape[0])[0]
    corners = _to_pixel(ax_a, box_corners(st[:2], st[2], size[0], size[1]), img_a.shape[0])
    assert len(rows) > 20
    assert np.hypot(cols.mean() - centre[0], rows.mean() - centre[1]) < 1.5
    lo, hi = corners.min(0) - 3, corners.max(0) + 3
    assert (cols >= lo[0]).all() and (cols <= hi[0]).all() and (rows >= lo[1]).all() and (rows <= hi[1]).all()
    # The changed area spans the box (to within its outline's width).
    assert cols.min() <= corners[:, 0].min() + 2 and cols.max() >= corners[:, 0].max() - 2
    assert rows.min() <= corners[:, 1].min() + 2 and rows.max() >= corners[:, 1].max() - 2
    plt.close(fig_a)
    plt.close(fig_b)


def test_shaded_cells_are_the_occluded_cells_and_m_ego_only_colours_them(fused_cache):
    """At every cell centre (through transData) the shade is present iff obs_ogm == 2; M_ego adds only there."""
    import matplotlib.pyplot as plt

    c = open_cache(fused_cache)
    frame, _ = _occluded_frame(c)
    (view,) = R.frame_views(c, [frame])
    empty = {"agents_state": np.zeros((0, 7)), "agents_size": np.zeros((0, 2)), "agents_visible": np.zeros(0, bool),
             "agents_xy": np.zeros((0, 11, 2)), "agents_mask": np.zeros((0, 11), bool), "plans": {},
             "hindsight": {}, "samples": {}, "goal": None}
    bare = dataclasses.replace(view, fused=None, **empty)
    obs = view.obs_ogm
    assert (obs == 2).sum() > 100 and (obs != 2).sum() > 100
    grid = c.ego_grid
    imgs, axes, figs = {}, {}, []
    for name, v in {"shade": bare, "none": dataclasses.replace(bare, obs_ogm=np.where(obs == 2, 0, obs)),
                    "fused": dataclasses.replace(bare, fused=view.fused)}.items():
        fig, ax, info = R.frame_figure(v, grid, 100)
        imgs[name], axes[name] = _pixels(fig), ax
        figs.append(fig)
        if name == "shade":
            bar = info["scale_bar"].get_window_extent(fig.canvas.get_renderer())
    h = imgs["shade"].shape[0]
    centres = grid.cell_centers().reshape(-1, 2)
    px = np.floor(_to_pixel(axes["shade"], centres, h)).astype(int)
    # Cells under the scale bar show the bar in every image: leave them out.
    disp = axes["shade"].transData.transform(centres)
    free = ~((disp[:, 0] >= bar.x0 - 2) & (disp[:, 0] <= bar.x1 + 2) & (disp[:, 1] >= bar.y0 - 2)
             & (disp[:, 1] <= bar.y1 + 2))
    assert free.mean() > 0.95

    def at(img):
        return img[px[:, 1], px[:, 0]]

    hidden = (obs == 2).reshape(-1)
    shaded = np.abs(at(imgs["shade"]) - at(imgs["none"])).max(-1) > 8
    np.testing.assert_array_equal(shaded[free], hidden[free])
    # The shade darkens: every shaded cell centre is darker than without it.
    assert (at(imgs["shade"]).sum(-1) < at(imgs["none"]).sum(-1))[hidden & free].all()
    # M_ego changes hidden cells only, and every hidden cell whose P(occupied) is clearly above 0.
    tinted = np.abs(at(imgs["fused"]) - at(imgs["shade"])).max(-1) > 8
    p = view.fused.reshape(-1)
    d = np.abs(at(imgs["fused"]) - at(imgs["shade"])).max(-1)
    assert not tinted[free & ~hidden].any()
    high, mid = free & hidden & (p > 0.7), free & hidden & (p > 0.4) & (p < 0.6)
    assert high.sum() > 10 and mid.sum() > 10
    assert tinted[high].all() and d[high].mean() > d[mid].mean() + 10  # the stronger P(occupied), the darker
    for fig in figs:
        plt.close(fig)


def test_bivo_samples_start_in_hidden_space(fused_cache, artifacts):
    """The samples drawn are the planner's (after its start filter): each starts in an obs_ogm == 2 cell."""
    from bivo.evaluation.method_set import render_methods

    c = open_cache(fused_cache)
    frame, _ = _occluded_frame(c)
    (view,) = R.frame_views(c, [frame], render_methods(c, artifacts, 200), max_plot_samples=30)
    assert list(view.plans) == ["Oracle", "Occlusion agnostic", "BiVO", "DriverSensor"]
    xy, mask = view.samples["BiVO"]
    assert 0 < len(xy) <= 30 and len(xy) <= view.samples_total["BiVO"] <= 200
    r, col, inside = c.ego_grid.points_to_cells(xy[:, 0])
    assert inside.all() and (view.obs_ogm[r, col] == 2).all() and mask[:, 0].all()
    for p in view.plans.values():
        assert p.shape == (11, 7) and np.isfinite(p).all()


def test_frames_without_a_goal_have_no_plans(cache_path):
    c = open_cache(cache_path)
    span = c.scene_frames(0)
    last = span.stop - 1
    v_last, v_first = R.frame_views(c, [last, span.start])
    assert v_last.goal is None and v_last.plans == {} and v_last.frame_in_scene == len(span) - 1
    assert v_first.goal is not None and list(v_first.plans) == ["Oracle", "Occlusion agnostic"]
    assert v_first.hindsight["Oracle"] <= v_first.hindsight["Occlusion agnostic"] + 1e-9


def test_pick_frame_prefers_critical_then_hidden(tmp_path):
    head = "scene,scene_name,frame,method,n_hidden,agnostic_minus_oracle\n"
    p = tmp_path / "a.csv"
    p.write_text(head + "0,s,10,Oracle,1,0.0\n0,s,11,Oracle,4,0.5\n1,t,50,Oracle,2,2.5\n1,t,51,Oracle,0,1e-9\n")
    assert R.pick_frame(p)[0] == 50
    p.write_text(head + "0,s,10,Oracle,1,0.0\n0,s,11,Oracle,4,0.0\n1,t,50,Oracle,2,1e-9\n")
    frame, why = R.pick_frame(p)
    assert frame == 11 and "hidden" in why
    p.write_text(head + "0,s,12,Oracle,0,0.0\n0,s,11,Oracle,0,0.0\n")
    assert R.pick_frame(p)[0] == 11


def test_evaluate_plan_over_seed_folders_and_pi_e_definitions(fused_cache, artifacts, tmp_path, capsys):
    """`bivo evaluate plan` with one artifact set per seed and two pi_e definitions: per-seed rows,
    the pi_e rows, and the summary over seeds with paired intervals (plan_seeds.json)."""
    import json
    import shutil

    from bivo.evaluation.estimators import estimate_pi_e

    for s in (0, 1):
        shutil.copytree(artifacts / "generator", tmp_path / "arts" / f"seed{s}" / "generator")
    out = tmp_path / "plan"
    rc = main(["evaluate", "plan", "--cache", str(fused_cache), "--artifacts", str(tmp_path / "arts"), "--split",
               "val", "--samples", "20", "--pi-e", "count", "generator", "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0
    res = json.loads((out / "plan_results.json").read_text())
    methods = {m["name"]: m for m in res["methods"]}
    assert {"BiVO [seed 0]", "BiVO [seed 1]", "BiVO (pi_e generator) [seed 0]"} <= set(methods)
    c = open_cache(fused_cache)
    assert methods["BiVO [seed 1]"]["pi_e"] == pytest.approx(estimate_pi_e(c, definition="count"))
    assert methods["BiVO (pi_e generator) [seed 1]"]["pi_e"] == pytest.approx(estimate_pi_e(c, definition="generator"))
    summary = json.loads((out / "plan_seeds.json").read_text())
    rows = {r["method"]: r for r in summary["table"]}
    assert rows["BiVO"]["seeds"] == [0, 1] and rows["Oracle"]["seeds"] == []
    # The two seed folders hold the same artifact and sample with the same seed: the same numbers.
    assert rows["BiVO"]["open_loop_all_se"] == pytest.approx(0.0, abs=1e-9)
    per_seed = [r["open_loop_all"] for r in res["table"] if r["method"].startswith("BiVO [seed")]
    assert rows["BiVO"]["open_loop_all"] == pytest.approx(np.mean(per_seed))
    diff = {d["pair"]: d for d in summary["differences"]}["BiVO - Occlusion agnostic"]["open_loop_all"]
    agn = next(r["open_loop_all"] for r in res["table"] if r["method"] == "Occlusion agnostic")
    assert diff["mean"] == pytest.approx(rows["BiVO"]["open_loop_all"] - agn)
    assert "paired differences" in text and "BiVO (2 seeds)" in text


# --------------------------------------------------------------------------------------------
# One figure style: frame ids, legible text, the same figure in bivo evaluate plan


def _texts(fig) -> list:
    """The visible, non-empty text artists of a drawn figure with their window extents (pixels)."""
    from matplotlib.text import Text

    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    return [(t, t.get_window_extent(r)) for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def test_gif_text_is_legible_and_inside_the_image_at_the_default_size(fused_cache):
    """Every text of a GIF image at the default dpi is at least 10 px tall and inside the image, with five plans."""
    import matplotlib.pyplot as plt

    c = open_cache(fused_cache)
    frame, _ = _occluded_frame(c)
    (view,) = R.frame_views(c, [frame], [])
    p = view.plans["Oracle"]
    plans = {**view.plans, "Trajectory CVAE": p + 1.0, "DriverSensor": p + 1.0, "BiVO": p}
    costs = {**view.hindsight, "Trajectory CVAE": 2.0, "DriverSensor": 2.0, "BiVO": 1.0}
    view = dataclasses.replace(view, plans=plans, hindsight=costs)
    fig, _, _ = R.frame_figure(view, c.ego_grid, R.GIF_DPI)
    w, h = R.frame_size_px(R.GIF_DPI)
    texts = _texts(fig)
    labels = [t.get_text() for t, _ in texts]
    assert "DriverSensor: 2.00\n(same plan as Trajectory CVAE)" in labels  # the longest plan label, broken
    assert any(view.sample_token in s for s in labels) and len(view.sample_token) == 32
    for t, box in texts:
        lines = t.get_text().count("\n") + 1
        assert box.height / lines >= 10, (t.get_text(), box.height)
        assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= w and box.y1 <= h, (t.get_text(), box)
    plt.close(fig)


def test_every_strip_panel_names_its_frame(cache_path):
    import matplotlib.pyplot as plt

    c = open_cache(cache_path)
    rows = R.strip_frames(c, 0, 3)
    views = R.frame_views(c, rows)
    fig = plt.figure()
    # write_strip_png closes its figure: draw the same panels through draw_view and read their titles.
    for k, v in enumerate(views):
        ax = fig.add_subplot(1, 3, k + 1)
        R.draw_view(ax, v, c.ego_grid, title=v.short_title)
        span = c.scene_frames(0)
        assert ax.get_title() == (f"{c.scene_names[0]}, keyframe {rows[k] - span.start + 1}/{len(span)} "
                                  f"({v.time_s:.1f} s), frame row {rows[k]}")
    plt.close(fig)


def test_strip_titles_do_not_overlap(cache_path, tmp_path, monkeypatch):
    """The strip's panel titles (frame id and costs) each stay within their own panel's width."""
    from bivo import plot as P

    c = open_cache(cache_path)
    views = R.frame_views(c, R.strip_frames(c, 0, 3))
    seen = {}
    monkeypatch.setattr(P, "save_figure", lambda fig, path, dpi=100, close=True: seen.setdefault("fig", fig))
    R.write_strip_png(tmp_path / "s.png", views, c.ego_grid, 100)
    fig = seen["fig"]
    texts = _texts(fig)
    titles = [(t, b) for t, b in texts if "keyframe " in t.get_text()]
    assert len(titles) == 3
    for (_, a), (_, b) in zip(titles, titles[1:], strict=False):
        assert a.x1 < b.x0
    w = fig.get_figwidth() * fig.dpi
    assert all(0 <= b.x0 and b.x1 <= w for _, b in texts)


def test_layers_and_plans_choose_what_is_drawn(fused_cache):
    import matplotlib.pyplot as plt

    c = open_cache(fused_cache)
    frame, _ = _occluded_frame(c)
    (view,) = R.frame_views(c, [frame])
    fig, ax, info = R.frame_figure(view, c.ego_grid, 50, layers=["road", "plans"], plans=["Oracle"])
    labels = [h.get_label() for h in info["handles"]]
    assert info["road_layers"] and set(info["road_layers"]) <= set(labels)
    assert not any(s.startswith(("hidden", "visible", "goal")) for s in labels)
    assert info["fused_image"] is None and len(ax.patches) == 1  # the ego's box only
    assert [h.get_label().split(":")[0] for h in info["plan_handles"]] == ["Oracle"]
    plt.close(fig)
    with pytest.raises(ValueError, match="unknown layers"):
        R.draw_view(ax, view, c.ego_grid, layers=["roads"])


def test_unknown_plan_name_is_one_line(cache_path, tmp_path, capsys):
    rc, _, err = _bivo(capsys, "--cache", str(cache_path), "--frame", "0", "--plans", "BiVO", "--out",
                       str(tmp_path / "f.png"))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--plans 'BiVO'" in err
    assert not (tmp_path / "f.png").exists()


def test_evaluate_plan_figure_is_bivo_renders_figure(fused_cache, tmp_path, monkeypatch):
    """`bivo evaluate plan`'s critical-frame figure is pixel for pixel the `bivo render` figure of that frame."""
    from bivo.evaluation import report
    from bivo.evaluation.table2 import evaluate

    frames = []
    draw = report.plot_critical_frame

    def spy(path, data, cache, **kw):
        frames.append(int(data["frame"]))
        return draw(path, data, cache, **kw)

    monkeypatch.setattr(report, "plot_critical_frame", spy)
    out = tmp_path / "plan"
    # Scene 1 of the session cache is critical under the default planner (a figure is drawn).
    res = evaluate(fused_cache, [], out, split="all", closed_loop_keyframes=11, skip_scenes=1, max_scenes=1)
    assert frames and len(res["figures"]) == len(frames)
    c = open_cache(fused_cache)
    (view,) = R.frame_views(c, frames[:1])
    ego = tuple(c.attrs["config"].get("ego_size_m", (1.73, 4.084)))
    R.write_frame_png(tmp_path / "render.png", view, c.ego_grid, 100, ego)
    with Image.open(res["figures"][0]) as a, Image.open(tmp_path / "render.png") as b:
        ia, ib = np.asarray(a.convert("RGB")).astype(int), np.asarray(b.convert("RGB")).astype(int)
    assert ia.shape == ib.shape == (*R.frame_size_px(100)[::-1], 3)
    assert (np.abs(ia - ib).max(-1) > 0).mean() < 1e-3
