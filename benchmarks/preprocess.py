"""Preprocessing speed, side by side: bivo's whole `bivo preprocess` against peers on one dataroot.

    python benchmarks/preprocess.py [--dataroot DIR] [--version v1.0-trainval] [--workers 2]
        [--scenes 40] [--peer trajdata] [--baseline-bivo PATH] [--stages 40] [--repeat 1]

Without --dataroot a synthetic trainval of --scenes scenes is made first (`bivo synth`). Each
contender runs as a whole process, one after the other, on the same dataroot with the same
worker count, and the table prints every time with its ratio to bivo's, measured in this run:

- `bivo`: `bivo preprocess --dataroot D --version V --workers N` of this checkout;
- `baseline`: the same command of another bivo (`--baseline-bivo .../bin/bivo`, e.g. an
  older checkout's), to show what a change gained;
- `trajdata`: trajdata 1.4.0's cache build of the same dataroot (`UnifiedDataset` with
  `rebuild_cache` and `rebuild_maps`, `num_workers` N): agent tables and maps. Its pins
  (numpy < 2, nuscenes-devkit 1.1.9, zarr 2) conflict with bivo's, so it runs from its own
  virtual environment, made by this script under ~/.cache/bivo-bench/trajdata-venv when it is
  missing (pip, with the torch version of bivo's own environment, so a CPU build stays one).
  `--peer none` skips it. trajdata reads the ego pose from each sample's CAM_FRONT record,
  which `bivo synth` does not write: the benchmark then adds one per keyframe (the LIDAR_TOP
  ego pose) to a copy of the tables that every contender reads.

Then, in this process, bivo's stage breakdown: devkit load (tables + scene inputs), map build,
and per frame on the first `--stages` scenes: agent states, occlusion (footprints + line of
sight), rasters (road crop + lanes), drivers (DriverSensor samples). The machine's load average
(`os.getloadavg`) is printed before and after: on a shared machine, trust the ratios.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VENV = Path(os.environ.get("BIVO_BENCH_CACHE", Path.home() / ".cache" / "bivo-bench")) / "trajdata-venv"
TRAJDATA_PINS = ["trajdata[nusc]==1.4.0", "nuscenes-devkit==1.1.9", "numpy<2", "zarr<3", "matplotlib<3.8", "pyarrow<17",
                 "pandas<2.3"]

TRAJDATA_BUILD = """
import sys, time
t0 = time.perf_counter()
from trajdata import UnifiedDataset
root, cache, workers, env = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
ds = UnifiedDataset(desired_data=[env], data_dirs={env: root}, cache_location=cache, rebuild_cache=True,
                    rebuild_maps=True, num_workers=workers, verbose=False)
print("TRAJDATA", len(ds), time.perf_counter() - t0)
"""


def load() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def trajdata_python() -> Path:
    """The trajdata venv's python, made (once) if missing."""
    py = VENV / "bin" / "python"
    if py.exists() and subprocess.run([str(py), "-c", "import trajdata"], capture_output=True).returncode == 0:
        return py
    print(f"installing trajdata into {VENV} (once) ...", flush=True)
    VENV.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "venv", "--clear", str(VENV)], check=True)
    # The torch of bivo's own environment (e.g. a CPU build found through PIP_FIND_LINKS), so
    # that pip does not pull the default CUDA build for trajdata.
    torch = f"torch=={importlib.metadata.version('torch')}"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--only-binary=:all:", torch, *TRAJDATA_PINS], check=True)
    return py


def timed(cmd: list[str], env: dict | None = None) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return wall, r.stdout


def with_cam_front(root: Path, version: str, tmp: Path) -> Path:
    """`root`, or a copy of its tables with a CAM_FRONT keyframe record per sample.

    trajdata takes the ego pose from each sample's CAM_FRONT record; `bivo synth` writes
    LIDAR_TOP records only. The copy adds, per keyframe, a CAM_FRONT record with the LIDAR_TOP
    record's ego pose (and one calibrated sensor), links everything else, and is what every
    contender reads, so all read the same dataroot.
    """
    tables = root / version
    sensors = {r["token"]: r["channel"] for r in json.loads((tables / "sensor.json").read_text())}
    calib = json.loads((tables / "calibrated_sensor.json").read_text())
    if any(sensors.get(c["sensor_token"]) == "CAM_FRONT" for c in calib):
        return root
    out = tmp / "dataroot"
    (out / version).mkdir(parents=True)
    for p in root.iterdir():
        if p.name != version:
            os.symlink(p.resolve(), out / p.name)
    for p in tables.iterdir():
        if p.name not in ("sample_data.json", "calibrated_sensor.json"):
            os.symlink(p.resolve(), out / version / p.name)
    cam = next(t for t, ch in sensors.items() if ch == "CAM_FRONT")
    cal_tok = hashlib.md5(b"bench-cam-front").hexdigest()
    calib.append({"token": cal_tok, "sensor_token": cam, "translation": [1.7, 0.0, 1.5],
                  "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1266.0, 0, 816.0], [0, 1266.0, 491.0],
                                                                           [0, 0, 1]]})
    data = json.loads((tables / "sample_data.json").read_text())
    lidar = {c["token"] for c in calib if sensors.get(c["sensor_token"]) == "LIDAR_TOP"}
    added = []
    for r in data:
        if r["is_key_frame"] and r["calibrated_sensor_token"] in lidar:
            added.append({**r, "token": hashlib.md5(r["token"].encode() + b"cam").hexdigest(),
                          "calibrated_sensor_token": cal_tok, "fileformat": "jpg", "height": 900, "width": 1600,
                          "filename": r["filename"].replace("LIDAR_TOP", "CAM_FRONT"), "prev": "", "next": ""})
    (out / version / "calibrated_sensor.json").write_text(json.dumps(calib))
    (out / version / "sample_data.json").write_text(json.dumps(data + added))
    return out


def run_bivo(exe: str, root: Path, version: str, workers: int, out: Path) -> float:
    shutil.rmtree(out, ignore_errors=True)
    wall, _ = timed([exe, "preprocess", "--dataroot", str(root), "--version", version, "--out", str(out),
                     "--workers", str(workers), "--quiet"])
    shutil.rmtree(out, ignore_errors=True)
    return wall


def run_trajdata(root: Path, version: str, workers: int, tmp: Path) -> float:
    py = trajdata_python()
    env_name = {"v1.0-trainval": "nusc_trainval", "v1.0-mini": "nusc_mini", "v1.0-test": "nusc_test"}[version]
    cache = tmp / "trajdata-cache"
    shutil.rmtree(cache, ignore_errors=True)
    wall, out = timed([str(py), "-c", TRAJDATA_BUILD, str(root), str(cache), str(workers), env_name])
    shutil.rmtree(cache, ignore_errors=True)
    return wall


def stage_breakdown(root: Path, version: str, n_scenes: int) -> None:
    from bivo.data import preprocess as P
    from bivo.data.config import PreprocessConfig

    times: dict[str, float] = {}
    jobs, _ = P.prepare(root, version, PreprocessConfig(), timings=times)
    n_frames = sum(j.n_frames for j in jobs)
    st = P.StageTimes()
    sub = jobs[:n_scenes]
    t0 = time.perf_counter()
    for j in sub:
        P.process_scene(j, timings=st)
    wall = time.perf_counter() - t0
    f = sum(j.n_frames for j in sub)
    print(f"\nbivo stages (this process): devkit load {times['devkit_load_s']:.1f} s for {n_frames} frames, "
          f"map build {times['map_build_s']:.1f} s")
    parts = {"agent states": st.states, "occlusion": st.occlusion, "rasters + lanes": st.rasters,
             "drivers": st.drivers}
    for name, s in parts.items():
        print(f"  {name + ':':<18}{s:7.2f} s per {f} frames ({1e3 * s / f:.2f} ms/frame)")
    print(f"  {'all four:':<18}{wall:7.2f} s per {f} frames ({1e3 * wall / f:.2f} ms/frame)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenes", type=int, default=40, help="scenes of the synthetic dataset made without --dataroot")
    ap.add_argument("--peer", choices=["trajdata", "none"], default="trajdata")
    ap.add_argument("--baseline-bivo", help="another bivo executable to time in the same run")
    ap.add_argument("--stages", type=int, default=40, help="scenes for the stage breakdown (0: none)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each contender (the best counts)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bivo-bench-"))
    try:
        root = Path(args.dataroot) if args.dataroot else tmp / "synth"
        if not args.dataroot:
            from bivo.synth.dataset import SynthConfig, synthesize

            synthesize(root, SynthConfig(scenes=args.scenes), workers=args.workers, progress=False)
        n_scenes = len(json.loads((root / args.version / "scene.json").read_text()))
        if args.peer == "trajdata":
            root = with_cam_front(root, args.version, tmp)
        bivo_exe = str(Path(sys.executable).with_name("bivo"))
        contenders = {"bivo": lambda: run_bivo(bivo_exe, root, args.version, args.workers, tmp / "c.zarr")}
        if args.baseline_bivo:
            contenders["baseline"] = lambda: run_bivo(args.baseline_bivo, root, args.version, args.workers,
                                                      tmp / "b.zarr")
        if args.peer == "trajdata":
            trajdata_python()  # install first, outside the timings
            contenders["trajdata"] = lambda: run_trajdata(root, args.version, args.workers, tmp)
        print(f"preprocess, whole processes: {n_scenes} scenes of {root} ({args.version}), {args.workers} workers, "
              f"{os.cpu_count()} cores; load average before: {load()}", flush=True)
        best: dict[str, float] = {}
        for _ in range(args.repeat):
            for name, fn in contenders.items():
                best[name] = min(best.get(name, float("inf")), fn())
                print(f"  {name:<10}{best[name]:8.1f} s   (load {load()})", flush=True)
        print(f"\n{'contender':<12}{'seconds':>9}{'vs bivo':>9}")
        for name, s in best.items():
            print(f"{name:<12}{s:9.1f}{s / best['bivo']:8.2f}x")
        if "trajdata" in best:
            print(f"bivo / trajdata = {best['bivo'] / best['trajdata']:.2f} (at or below 1 is the target)")
        print(f"load average after: {load()}")
        if args.stages:
            stage_breakdown(root, args.version, args.stages)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
