"""The scripts in examples/ run as a newcomer would run them, on the test session's tiny cache."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
