"""bivo.plot: the layers it says it drew are the ones in the data, in the devkit's colours, where the data is."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from bivo import plot as P
from bivo.data.datasets import FrameDataset
from bivo.data.grid import GridSpec
from bivo.plot import ROAD_STYLE, draw_item, fused_rgba, hidden_rgba, item_figure, plt, road_rgb


def _pixels(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(np.int16).copy()


def _at(ax, img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The figure image's pixels at ego-frame points [N, 2] (through transData)."""
    d = ax.transData.transform(np.asarray(xy, np.float64).reshape(-1, 2))
    col, row = np.floor(d[:, 0]).astype(int), np.floor(img.shape[0] - d[:, 1]).astype(int)
    return img[row, col]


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


def test_road_colours_are_the_devkits_lightened_and_tell_the_layers_apart(nusc_maps):
    """Each fill lies between the devkit explorer's own colour for its layer and white, and no two fills are alike."""
    devkit = next(iter(nusc_maps.values())).explorer.color_map
    for name, (fill, _) in ROAD_STYLE.items():
        d, f = np.array(to_rgb(devkit[name])), np.array(to_rgb(fill))
        t = P.ROAD_LIGHTEN[name]
        assert 0 <= t < 1
        np.testing.assert_allclose(f, d + (1 - d) * t, atol=1 / 255)
    rgb = {n: np.array(to_rgb(c)) * 255 for n, (c, _) in ROAD_STYLE.items()}
    closest = min(np.linalg.norm(rgb[a] - rgb[b]) for a, b in itertools.combinations(rgb, 2))
    assert closest > 30  # RGB distance (0..255) between the two most alike road fills
    assert len({lab for _, lab in ROAD_STYLE.values()}) == len(ROAD_STYLE)  # one legend entry per layer


def test_each_road_cell_shows_its_top_layers_colour(cache_path):
    """At every cell centre the drawn pixel is the fill of the last-painted layer present there (white off road)."""
    ds = FrameDataset(cache_path, split=None, fields=["road"])
    road = ds[25]["road"].numpy()
    grid = ds.ego_grid
    fig = plt().figure(figsize=(8, 8), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    P.draw_road(ax, grid, road, ds.road_channels)
    P.frame_axes(ax, grid, labels=False)
    ax.set_axis_off()
    img = _pixels(fig)
    plt().close(fig)
    expect = np.full((*road.shape[1:], 3), 255.0)
    for name, (fill, _) in ROAD_STYLE.items():  # painting order
        m = road[ds.road_channels.index(name)] > 0
        expect[m] = np.array(to_rgb(fill)) * 255
    got = _at(ax, img, grid.cell_centers().reshape(-1, 2)).reshape(expect.shape)
    assert np.abs(got - expect).max() <= 2
    assert len({tuple(c) for c in expect.reshape(-1, 3)}) >= 4  # the frame shows several layers


def test_occupied_cells_take_the_agents_colours():
    """draw_occupied: cells in line of sight in the visible agents' blue, hidden ones in the hidden agents' red."""
    grid = GridSpec(x_min=0.0, x_max=8.0, y_min=0.0, y_max=8.0, resolution_m=1.0)
    occ = np.zeros((8, 8), bool)
    occ[1, 2] = occ[5, 6] = True
    hidden = np.zeros((8, 8), bool)
    hidden[5, 6] = True
    fig = plt().figure(figsize=(4, 4), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    handles = P.draw_occupied(ax, grid, occ, hidden)
    P.frame_axes(ax, grid, labels=False)
    ax.set_axis_off()
    img = _pixels(fig)
    plt().close(fig)
    # Row r, column c has its centre at (x_min + (c + 0.5) res, y_max - (r + 0.5) res).
    blue, red, empty = _at(ax, img, np.array([[2.5, 6.5], [6.5, 2.5], [0.5, 0.5]]))
    over_white = lambda c: 255 - 0.85 * (255 - np.array(to_rgb(c)) * 255)  # noqa: E731
    assert np.abs(blue - over_white(P.VISIBLE_COLOUR)).max() <= 2
    assert np.abs(red - over_white(P.HIDDEN_COLOUR)).max() <= 2
    assert (empty == 255).all()
    assert [h.get_label() for h in handles] == [P.OCCUPIED_VISIBLE_LABEL, P.OCCUPIED_HIDDEN_LABEL]


@pytest.mark.parametrize("kw, want", [
    ({"keyframe": 12, "keyframes": 40, "frame_row": 772, "time_s": 6.0, "sample_token": "ab12"},
     "scene-0014, keyframe 13/40 (6.0 s), frame row 772\nsample ab12"),
    ({"frame_row": 5}, "scene-0014, frame row 5"),
    ({"keyframe": 0}, "scene-0014, keyframe 1"),
])
def test_frame_title(kw, want):
    assert P.frame_title("scene-0014", **kw) == want


def test_item_figure_draws_every_agent(cache_path, tmp_path):
    ds = FrameDataset(cache_path, split=None, fields=["road", "obs_ogm", "agents", "lanes", "ids"])
    it = ds[25]
    fig = plt().figure()
    ax = fig.gca()
    info = draw_item(it, ds.ego_grid, ds.road_channels, ax=ax)
    # One patch per agent plus the ego's box.
    assert len(ax.patches) == len(it["agents_state"]) + 1
    labels = [h.get_label() for h in info["handles"]]
    assert P.HIDDEN_SPACE_LABEL in labels and P.EGO_LABEL in labels
    assert ax.get_title() == f"{it['scene_name']}, frame row {int(it['frame'])}\nsample {it['sample_token']}"
    plt().close(fig)
    fig = item_figure(it, ds.ego_grid, ds.road_channels)
    fig.savefig(tmp_path / "item.png")
    plt().close(fig)
    assert (tmp_path / "item.png").stat().st_size > 10_000
