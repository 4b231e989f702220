"""How good the VESC actuator calibration is against pose-tracker noise, on the twin.

    .venv/bin/python benchmarks/bench_calib_actuators.py [--seeds 3]

The default step-test plan of ``calib actuators`` (calib/stepdrive.py, 2 s holds, 1 s settling)
drives the twin's mock VESC in lockstep (tests/calib/twin_rigs.py: a car whose servo offset,
gain, motor constant, steering stop and acceleration differ from the profile's defaults); the
poses the fit sees get Gaussian noise per sample at 100 Hz (position sigma, heading sigma), as a
motion-capture or SLAM tracker would add. Prints one JSON line per noise level: the worst
relative error of each recovered value over the seeds, the plan's length and how far the car
went from its start.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.actuator_fit import fit_all  # noqa: E402
from calib.recording import Sample, Timeline  # noqa: E402
from calib.stepdrive import PlanSettings, plan_seconds, vesc_plan  # noqa: E402
from firmware_bridge.config import BridgeConfig  # noqa: E402
from tests.calib.twin_rigs import (  # noqa: E402
    PERIOD_S,
    TRUE_SERVO_RANGE,
    TRUE_TWIN,
    TRUE_VESC,
    LockstepVesc,
)

TRUTH = {"servo_gain": TRUE_VESC.servo_gain, "servo_offset": TRUE_VESC.servo_offset,
         "servo_min": TRUE_SERVO_RANGE[0], "servo_max": TRUE_SERVO_RANGE[1],
         "erpm_per_mps": TRUE_VESC.erpm_per_mps, "steering_max_rad": TRUE_VESC.steering_max_rad,
         "accel_mps2": TRUE_TWIN["accel_mps2"], "decel_mps2": TRUE_TWIN["decel_mps2"]}
NOISE = [(0.0, 0.0), (0.002, 0.002), (0.005, 0.005), (0.01, 0.01), (0.02, 0.02)]


def drive_plan(pos_sigma: float, yaw_sigma: float, seed: int) -> tuple[Timeline, float, float]:
    phase = vesc_plan(BridgeConfig(link="can"), (0.1, 0.9), PlanSettings())
    car = LockstepVesc(phase.config)
    rng = np.random.default_rng(seed)
    tl = Timeline("vesc", phase.config)
    reach = 0.0
    for seg in phase.segments:
        for _ in range(int(round(seg.seconds / PERIOD_S))):
            s = car.step(seg.steering, seg.speed)
            reach = max(reach, float(np.hypot(s.pose.x, s.pose.y)))
            nx, ny = rng.normal(0.0, pos_sigma, 2)
            tl.samples.append(Sample(s.t, seg.steering, seg.speed, s.pose.x + nx, s.pose.y + ny,
                                     s.pose.yaw + rng.normal(0.0, yaw_sigma), None,
                                     car.erpm / phase.config.vesc.erpm_per_mps))
    car.close()
    return tl, plan_seconds(phase), reach


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    for pos, yaw in NOISE:
        worst: dict[str, float] = {}
        failed = 0
        for seed in range(args.seeds):
            tl, seconds, reach = drive_plan(pos, yaw, seed)
            try:
                r = fit_all([tl], settle_s=1.0, wheelbase_m=0.325)
            except ValueError:
                failed += 1
                continue
            got = {**r.updates.get("vehicle.vesc", {}), **r.updates.get("vehicle.limits", {})}
            for k, truth in TRUTH.items():
                if k in got:
                    err = abs(got[k] - truth) / abs(truth)
                    worst[k] = max(worst.get(k, 0.0), err)
        print(json.dumps({"pos_sigma_m": pos, "yaw_sigma_rad": yaw, "plan_s": seconds,
                          "reach_m": round(reach, 2), "failed_fits": failed,
                          "worst_rel_error": {k: round(v, 4) for k, v in worst.items()}}))


if __name__ == "__main__":
    main()
