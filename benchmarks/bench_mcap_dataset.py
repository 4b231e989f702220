"""Throughput of ``offboard dataset --from-mcap``: recorded frames converted per second.

    python benchmarks/bench_mcap_dataset.py [--seconds 120] [--workers 2] [--json]

Records drives with the car's own recorder (onboard.telemetry.Recorder, through
tests/offboard/mcap_drives.py), then times ``offboard.mcap_dataset.convert`` on them (reading,
lag estimation, alignment, JPEG decoding, the agent's camera processing, compressed episode
writing; the report's plot is timed apart). Two cases:

- ``agent``: 96x96 frames, what ``onboard drive`` records today (the agent's processed view);
- ``raw``: 640x480 frames from a calibrated camera: undistortion + resize to 96x96 per frame
  (``FrameProcessor`` undistorts at 320x240 after an integer area average; see its docstring).

Target (issue 26): >= 200 frames/s on 2 cores. The load average is printed with the figures:
on a shared machine it is what other work took; the CPU time the conversion used (all its
threads, report plot included) is printed too, which other work does not inflate.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calib.profile_edit import update_profile  # noqa: E402
from offboard.mcap_dataset import Settings, convert  # noqa: E402
from onboard.profile import init_profile  # noqa: E402
from tests.offboard.mcap_drives import DriveSpec, record_drive  # noqa: E402

CASES = {"agent": (96, 96), "raw": (640, 480)}


def calibrated_profile(folder: Path, size: tuple[int, int]) -> Path:
    path = init_profile(folder, "mavlink")
    w, h = size
    update_profile(path, {"camera": {"distortion": [-0.25, 0.06, 0.0, 0.0, 0.0]},
                          "camera.intrinsics": {"fx": 0.8 * w, "fy": 0.8 * w, "cx": w / 2,
                                                "cy": h / 2, "width": w, "height": h}})
    return path


def run_case(name: str, seconds: float, workers: int, tmp: Path) -> dict:
    size = CASES[name]
    folder = tmp / name
    drives = [record_drive(folder / f"drive{k}.mcap",
                           DriveSpec(seconds=seconds / 2, seed=k, image_size=size, stop=None))
              for k in range(2)]
    profile = calibrated_profile(folder / "car", size)
    files = [folder / f"drive{k}.mcap" for k in range(len(drives))]
    start, cpu = time.perf_counter(), time.process_time()
    report = convert(files, profile, folder / "ds", Settings(workers=workers), log=lambda _: None)
    total, cpu_s = time.perf_counter() - start, time.process_time() - cpu
    mb = sum(f.stat().st_size for f in files) / 1e6
    return {"case": name, "frame_size": list(size), "frames_read": report["frames_read"],
            "frames_written": report["frames"], "recording_MB": round(mb, 1),
            "convert_s": report["wall_s"], "frames_per_s": report["frames_per_s"],
            "with_report_s": round(total, 3), "cpu_s": round(cpu_s, 3),
            "frames_per_cpu_s": round(report["frames_read"] / cpu_s, 1), "workers": workers}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=120.0,
                    help="seconds of driving per case (two drives of half that; 20 Hz)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cases", default="agent,raw")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-mcap-"))
    try:
        results = [run_case(c, args.seconds, args.workers, tmp) for c in args.cases.split(",")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load = os.getloadavg()
    summary = {"cpus": os.cpu_count(), "loadavg_1m": round(load[0], 2), "results": results}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"offboard dataset --from-mcap, {os.cpu_count()} CPUs, load average {load[0]:.2f}")
    for r in results:
        print(f"  {r['case']:5s} {r['frame_size'][0]}x{r['frame_size'][1]}: "
              f"{r['frames_read']} frames ({r['recording_MB']} MB) in {r['convert_s']:.2f} s = "
              f"{r['frames_per_s']:.0f} frames/s (with the report plot {r['with_report_s']:.2f} s); "
              f"CPU {r['cpu_s']:.2f} s = {r['frames_per_cpu_s']:.0f} frames per CPU-second")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
