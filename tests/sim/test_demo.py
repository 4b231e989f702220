"""`sim demo`: routers driven at once on lanes of their own give the table one lane gives."""

from __future__ import annotations

import json
import subprocess
import sys

PY = sys.executable


def demo(bundle, out, parallel: int) -> dict:
    r = subprocess.run([PY, "-m", "sim", "demo", "--models", str(bundle), "--density", "low",
                        "--episodes", "1", "--routers", "local,periodic", "--parallel",
                        str(parallel), "--out", str(out),
                        # a starved agent (the suite beside, two lanes) must not lose lockstep:
                        # its late command would be a barrier timeout and another trajectory
                        "--barrier-s", "60"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    table = r.stdout[r.stdout.index("method"):]
    return {"table": table.splitlines()[2:4],
            "runs": {k: (json.loads((out / k / "summary.json").read_text()),
                         (out / k / "trajectories.json").read_bytes())
                     for k in ("local", "periodic")}}


def test_two_lanes_drive_as_one(exported_bundle, tmp_path):
    one, two = demo(exported_bundle, tmp_path / "one", 1), demo(exported_bundle, tmp_path / "two", 2)
    assert (tmp_path / "two" / "twin-2.toml").is_file()  # two lanes did run
    for router in ("local", "periodic"):
        (a, ta), (b, tb) = one["runs"][router], two["runs"][router]
        strip = [{k: v for k, v in e.items() if k != "fps"} for e in a["episodes"]]
        assert strip == [{k: v for k, v in e.items() if k != "fps"} for e in b["episodes"]]
        assert ta == tb  # every tick where it was, byte for byte
        assert a["summary"]["barrier_timeouts"] == b["summary"]["barrier_timeouts"] == 0
    # the rows in the order asked, whatever lane finished first
    assert [row.split()[2] for row in two["table"]] == ["local", "periodic"]


def test_processes_stop_every_child_while_lanes_start_and_forget_theirs():
    """Lanes start and forget children from their own threads while stop_all runs: every
    child started is stopped or forgotten, and a forget after stop_all is not an error."""
    import threading

    from sim.demo import Processes

    procs = Processes()
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    started: list[subprocess.Popen] = []
    go = threading.Event()

    def lane() -> None:
        go.wait()
        for _ in range(3):
            p = procs.start(sleeper)
            started.append(p)
    lanes = [threading.Thread(target=lane) for _ in range(2)]
    for t in lanes:
        t.start()
    go.set()
    for t in lanes:
        t.join()
    procs.forget(started[0])  # the lane's agent finished first
    started[0].kill()
    started[0].wait()
    procs.stop_all()
    procs.forget(started[1])  # a lane forgetting its agent after a Ctrl-C's stop
    assert all(p.poll() is not None for p in started)
    assert procs.procs == []
