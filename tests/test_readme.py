"""The README's Python example runs as written (on the session cache, in a scratch folder)."""

from __future__ import annotations

import os
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(cache_path, tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has a Python example"
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "synth.zarr").symlink_to(cache_path)  # the README's path, relative to the working folder
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        for code in blocks:
            scope: dict = {}
            exec(compile(code, str(README), "exec"), scope)
    finally:
        os.chdir(old)
    assert (tmp_path / "frame.png").stat().st_size > 10_000
    item, ds = scope["item"], scope["ds"]
    assert len(ds) > 0 and item["obs_ogm"].shape == tuple(ds.ego_grid.shape)
    batch = next(iter(scope["loader"]))
    assert batch["obs_ogm"].shape[0] == min(32, len(ds))
    from bivo.data.cache import open_cache
    from bivo.data.splits import split_frame_rows

    test_frames = split_frame_rows(open_cache(cache_path), "test")  # the session cache may hold no test scene
    assert (len(scope["hidden"]) > 0) == (len(test_frames) > 0)
