"""`bivo evaluate driver-sensor`'s example figure: bivo.plot's layers, frame ids on every panel, the ego mark."""

from __future__ import annotations

import numpy as np
from matplotlib.colors import to_rgba
from matplotlib.patches import Polygon

from bivo import plot as P
from bivo.data.cache import open_cache
from bivo.data.geometry import box_corners
from bivo.evaluation import driver_sensor_figures as F


def test_examples_figure_panels(stand_in_fused_path, tmp_path, monkeypatch):
    c = open_cache(stand_in_fused_path)
    frames = np.arange(40, 120)
    obs = c.frames["obs_ogm"].get_orthogonal_selection((frames,))
    gt = c.frames["gt_ogm"].get_orthogonal_selection((frames,)).astype(np.float32)
    fused = c.fused["ego_ogm"].get_orthogonal_selection((frames,))
    near = (obs == 2) & (np.arange(obs.shape[1])[None, :, None] < 60)
    seen = {}

    def save(fig, path):  # instead of writing the file: keep the figure and its pixels
        fig.canvas.draw()
        seen["fig"], seen["img"] = fig, np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int).copy()

    monkeypatch.setattr(F, "_save", save)
    rows = F.examples_figure(tmp_path / "ds.png", c, frames, obs, fused, gt, near, 2)
    # The frames where drivers add the most evidence, recomputed here.
    score = [np.abs(fused[i] - 0.5).sum() if near[i].any() else 0.0 for i in range(len(frames))]
    assert rows[0] == frames[int(np.argmax(score))] and len(rows) == 2
    fig = seen["fig"]
    maps = [ax for ax in fig.axes if ax.get_title()]
    assert len(maps) == 6
    ego = box_corners(np.zeros(2), 0.0, *P.EGO_SIZE_M)
    for k, ax in enumerate(maps):
        f = rows[k // 3]
        s = int(c.frames["scene"][f])
        span = c.scene_frames(s)
        t = (int(c.frames["timestamp_us"][f]) - int(c.frames["timestamp_us"][span.start])) / 1e6
        head = ax.get_title().split("\n")[0]
        assert head == f"{c.scene_names[s]}, keyframe {f - span.start + 1}/{len(span)} ({t:.1f} s), frame row {f}"
        # The ego's mark: bivo.plot's white box with a black edge at the origin, in every panel.
        boxes = [p for p in ax.patches if isinstance(p, Polygon) and np.allclose(p.get_xy()[:4], ego)]
        assert len(boxes) == 1
        assert boxes[0].get_facecolor() == to_rgba("white") and boxes[0].get_edgecolor() == to_rgba(P.EGO_COLOUR)
    labels = {t.get_text() for leg in fig.legends for t in leg.get_texts()}
    assert {P.HIDDEN_SPACE_LABEL, P.EGO_LABEL, P.OCCUPIED_VISIBLE_LABEL} <= labels
    # Truth panel: hidden occupied cells in the hidden agents' red, at their cell centres.
    img = seen["img"]
    i = int(np.flatnonzero(frames == rows[0])[0])
    cells = (obs[i] == 2) & (gt[i] > 0.5)
    assert cells.sum() > 3
    d = maps[2].transData.transform(c.ego_grid.cell_centers()[cells])
    px = img[np.floor(img.shape[0] - d[:, 1]).astype(int), np.floor(d[:, 0]).astype(int)]
    assert (px[:, 0] > px[:, 2] + 60).mean() > 0.9  # red over blue, whatever the road below
    assert (tmp_path / "ds.png").exists() is False  # _save was replaced: nothing written
