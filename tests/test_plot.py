"""bivo.plot draws dataset items: the layers it says it drew are the ones in the data."""

from __future__ import annotations

import numpy as np

from bivo.data.datasets import FrameDataset
from bivo.plot import ROAD_STYLE, draw_item, fused_rgba, hidden_rgba, item_figure, plt, road_rgb


def test_road_and_hidden_layers_follow_the_data(cache_path):
    ds = FrameDataset(cache_path, split=None, fields=["road", "obs_ogm"])
    it = ds[10]
    road, obs = it["road"].numpy(), it["obs_ogm"].numpy()
    img, drawn = road_rgb(road, ds.road_channels)
    present = [ROAD_STYLE[c][1] for c in ROAD_STYLE if c in ds.road_channels and road[ds.road_channels.index(c)].any()]
    assert drawn == present
    off_road = ~road.any(0)
    assert np.all(img[off_road] == 1.0)  # white where no layer is drawn
    h = hidden_rgba(obs)
    assert np.array_equal(h[..., 3] > 0, obs == 2)
    f = fused_rgba(np.full(obs.shape, 0.5), obs)
    assert np.allclose(f[obs == 2, 3], 0.4) and np.all(f[obs != 2, 3] == 0)


def test_item_figure_draws_every_agent(cache_path, tmp_path):
    ds = FrameDataset(cache_path, split=None, fields=["road", "obs_ogm", "agents", "lanes", "ids"])
    it = ds[25]
    fig = plt().figure()
    ax = fig.gca()
    info = draw_item(it, ds.ego_grid, ds.road_channels, ax=ax)
    # One patch per agent plus the ego's box.
    assert len(ax.patches) == len(it["agents_state"]) + 1
    assert "hidden space (obs_ogm = occluded)" in [h.get_label() for h in info["handles"]]
    assert ax.get_title().startswith(it["scene_name"])
    plt().close(fig)
    fig = item_figure(it, ds.ego_grid, ds.road_channels)
    fig.savefig(tmp_path / "item.png")
    plt().close(fig)
    assert (tmp_path / "item.png").stat().st_size > 10_000
