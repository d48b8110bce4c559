"""The scripts in examples/ run as a newcomer would run them, on the test session's tiny cache."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_read_frames(cache_path, tmp_path):
    out = _run("read_frames.py", str(cache_path), "--out", str(tmp_path / "f.png"), cwd=tmp_path)
    assert "training frames" in out and (tmp_path / "f.png").stat().st_size > 10_000


def test_train_occupancy(cache_path, tmp_path):
    out = _run("train_occupancy.py", str(cache_path), "--epochs", "1", "--max-batches", "2", "--out",
               str(tmp_path / "runs"), cwd=tmp_path)
    assert "val_bce" in out
    assert list((tmp_path / "runs").rglob("*.ckpt"))


def test_plan_frame(stand_in_fused_path, generator_artifacts, tmp_path):
    """The example's Occlusion agnostic hindsight cost is the replay's for the same frame (bivo.evaluation.render)."""
    import re

    from PIL import Image

    from bivo.data.cache import open_cache
    from bivo.evaluation.render import frame_views

    out = _run("plan_frame.py", str(stand_in_fused_path), str(generator_artifacts), "--split", "all", "--samples",
               "50", "--out", str(tmp_path / "plan.png"), cwd=tmp_path)
    m = re.search(r"frame row (\d+): (\d+) hidden agents, (\d+) of 50 samples .*Occlusion agnostic ([\d.]+), "
                  r"BiVO ([\d.]+)", out)
    assert m, out
    row, hidden, kept = int(m[1]), int(m[2]), int(m[3])
    (view,) = frame_views(open_cache(stand_in_fused_path), [row])
    assert hidden == view.n_hidden > 0 and 0 <= kept <= 50
    assert float(m[4]) == pytest.approx(view.hindsight["Occlusion agnostic"], abs=0.006)
    with Image.open(tmp_path / "plan.png") as im:
        assert im.size == (960, 600)
