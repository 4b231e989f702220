"""`offboard teleop-roundtrip`, tiny: sim serve + scripted teleop over MAVLink -> dataset ->
train-policies -> export -> verify-models -> NS against models/default (opt-in, ~4 min)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

KEYS = {"minutes", "frames", "ns_local", "ns_cloud", "ns_local_default", "ns_cloud_default",
        "wall_s"}


@pytest.mark.roundtrip
@pytest.mark.timeout(900)
def test_a_tiny_round_trip_trains_a_bundle_that_verifies_and_is_evaluated(tmp_path):
    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "offboard", "teleop-roundtrip", "--minutes", "0.3",
                        "--drives", "2", "--epochs-cloud", "1", "--epochs-local", "1",
                        "--episodes", "1", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=880)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(got) == KEYS
    assert got["minutes"] == pytest.approx(0.3, abs=0.01) and got["frames"] > 200
    assert all(0 <= got[k] <= 100 for k in KEYS if k.startswith("ns_"))
    assert "verify-models done" in r.stderr and "drive 2/2 done" in r.stderr
    report = json.loads((out / "data" / "report.json").read_text())
    assert report["split"]["val"] > 0 and report["split"]["train"] > 0  # split by drive
    assert (out / "models" / "manifest.json").is_file()
    assert json.loads((out / "roundtrip.json").read_text()) == got
