"""``calib energy``: joules per local inference, per cloud request and per byte, and idle power.

    python -m calib energy --profile cars/red/car.toml --power-source ina3221 --seconds 20

Four phases of ``--seconds`` each, with the power meter sampled throughout (calib/power.py):

1. idle: nothing runs; its mean power is ``idle_W``;
2. local: the profile's local head (ONNX, its providers and threads) back to back on an
   agent-shaped input; ``local_J`` = mean power x duration / inferences;
3. cloud FP16 and 4. cloud FP32: requests back to back to the profile's server through the
   car's cloud client. A request's energy is mean power x its duration; the part spent waiting
   for the reply is booked by the agent as idle power x wait (``EnergyModel.wait_J``), so it is
   taken out: request energy - ``idle_W`` x (duration - CPU time). The two payload sizes give
   ``per_byte_J`` (the radio's cost per byte: energy difference / byte difference), and
   ``cloud_J`` is the FP16 request's energy moved to the model's reference payload
   (``EnergyModel.reference_bytes``), so that ``step_J(cloud=True, bytes)`` reproduces it.

Written to the profile's ``[energy]`` section, which the agent's metrics and the router's reward
read. Decisions, documented:
- With ``--power-source constant`` the power is the same in every phase, so the radio's extra
  power cannot be seen: ``per_byte_J`` is left as it is (and said so), and a request costs its
  CPU time x the wattage.
- A per-byte difference below zero (measurement noise on a fast link) is written as 0.
- ``energy.idle_W`` is written when the profile schema has it; an older schema gets the other
  three values and a note.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from calib.common import CalibError, print_json, progress, progress_enabled, rounded
from calib.power import Integrator, PowerMeter, open_meter

REFERENCE_BYTES = 24 * 24 * 2  # onboard.score.energy.EMBEDDING_BYTES_FP16
SOURCES = ("ina3221", "tegrastats", "constant")


@dataclass(frozen=True)
class Phase:
    name: str
    seconds: float
    count: int  # operations completed (inferences, replies); 0 for idle
    mean_W: float
    cpu_s: float  # process CPU time used
    bytes_per_op: float = 0.0

    @property
    def energy_J(self) -> float:
        return self.mean_W * self.seconds

    @property
    def per_op_s(self) -> float:
        return self.seconds / self.count if self.count else float("nan")

    def to_json(self) -> dict:
        d = {k: rounded(v, 6) if isinstance(v, float) else v for k, v in asdict(self).items()}
        d["energy_J"] = rounded(self.energy_J, 6)
        if self.count:
            d["per_op_s"] = rounded(self.per_op_s, 6)
        return d


def run_phase(name: str, work: Callable[[], float | None] | None, seconds: float,
              integrator: Integrator, show: bool = False,
              sleep: Callable[[float], None] = time.sleep) -> Phase:
    """Call ``work()`` back to back for ``seconds`` (None: idle); it returns the bytes it sent
    (0 for a local inference) or None when it failed, which does not count. Time is the
    integrator's clock."""
    bar = progress(total=seconds, desc=f"energy: {name}", enabled=show, unit="s")
    count, nbytes = 0, 0.0
    cpu0, t0 = time.process_time(), integrator.clock()
    end, shown = t0 + seconds, t0
    while (now := integrator.clock()) < end:
        if work is None:
            sleep(min(0.05, end - now))
        else:
            sent = work()
            if sent is not None:
                count += 1
                nbytes += sent
        now = integrator.clock()
        bar.update(max(min(now - shown, seconds - bar.n), 0.0))
        shown = now
    t1 = integrator.clock()
    bar.close()
    if work is not None and count == 0:
        raise CalibError(f"energy: no {name} operation succeeded in {seconds:g} s")
    return Phase(name, t1 - t0, count, integrator.mean_W(t0, t1), time.process_time() - cpu0,
                 nbytes / count if count else 0.0)


def request_energy_J(phase: Phase, idle_W: float) -> float:
    """A request's energy without its wait for the reply (booked as idle power by the agent)."""
    per_s, cpu = phase.per_op_s, min(phase.cpu_s / phase.count, phase.per_op_s)
    return phase.mean_W * per_s - idle_W * (per_s - cpu)


def constants(idle: Phase, local: Phase | None, cloud16: Phase | None, cloud32: Phase | None,
              per_byte_measurable: bool, reference_bytes: int = REFERENCE_BYTES
              ) -> tuple[dict[str, float], list[str]]:
    """The energy section's values from the phases, and notes on what was not measured."""
    out: dict[str, float] = {"idle_W": idle.mean_W}
    notes: list[str] = []
    if local is not None:
        out["local_J"] = local.mean_W * local.per_op_s
    if cloud16 is not None:
        e16 = request_energy_J(cloud16, idle.mean_W)
        per_byte = None
        if cloud32 is not None and per_byte_measurable:
            db = cloud32.bytes_per_op - cloud16.bytes_per_op
            if db > 0:
                per_byte = (request_energy_J(cloud32, idle.mean_W) - e16) / db
                if per_byte < 0:
                    notes.append(f"per-byte energy came out negative ({per_byte:.3g} J): noise "
                                 "on a fast link; written as 0")
                    per_byte = 0.0
                out["per_byte_J"] = per_byte
        if per_byte is None:
            notes.append("per_byte_J not measured (a constant power source cannot see the "
                         "radio); left as it was")
        pb = out.get("per_byte_J", 0.0)
        out["cloud_J"] = max(e16 - pb * (cloud16.bytes_per_op - reference_bytes), 0.0)
    return out, notes


# -- workloads ------------------------------------------------------------------------------

def local_head_work(bundle: Path, providers: tuple[str, ...], threads: int
                    ) -> Callable[[], float]:
    """One inference of the bundle's local head per call, on zero inputs of its shapes."""
    import onnxruntime as ort

    try:
        manifest = json.loads((bundle / "manifest.json").read_text())
        spec = manifest["models"]["local_head"]
        path = bundle / spec["file"]
        inputs = spec["inputs"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CalibError(f"models.bundle {bundle}: no usable manifest.json with a local_head "
                         f"({e})") from None
    names = {"tensorrt": "TensorrtExecutionProvider", "cuda": "CUDAExecutionProvider",
             "cpu": "CPUExecutionProvider"}
    available = set(ort.get_available_providers())
    chosen = [names[p] for p in providers if names.get(p) in available]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    try:
        session = ort.InferenceSession(str(path), opts, providers=chosen or
                                       ["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises private exception types
        raise CalibError(f"cannot load the local head {path}: {e}") from None
    feeds = {i["name"]: np.zeros([d if d > 0 else 1 for d in i["shape"]], np.float32)
             for i in inputs}

    def work() -> float:
        session.run(None, feeds)
        return 0.0

    return work


def cloud_work(address: str, token_file: Path | None, tls_ca: Path | None, fp16: bool,
               timeout_s: float = 2.0) -> tuple[Callable[[], float | None], Callable[[], None]]:
    """One blocking request per call through the car's cloud client; returns bytes sent."""
    from onboard.cloud.client import CloudClient

    client = CloudClient(address, token_file=token_file, tls_ca=tls_ca, fp16=fp16,
                         default_deadline_s=timeout_s)
    x = np.random.default_rng(0).standard_normal((1, 1, 24, 24)).astype(np.float32)
    goal = np.array([2.0, 0.5], np.float32)
    itemsize = 2 if fp16 else 4

    def work() -> float | None:
        reply = client.infer(x, goal, timeout_s)
        if reply is None:
            return None
        return float(getattr(reply, "bytes_sent", (24 * 24 + 2) * itemsize))

    return work, client.close


def _check_reachable(work: Callable[[], float | None], address: str) -> None:
    for _ in range(3):
        if work() is not None:
            return
    raise CalibError(f"the cloud server {address} does not answer: start it (python -m "
                     "offboard serve), fix cloud.address, or pass --skip-cloud")


# -- command --------------------------------------------------------------------------------

def schema_has_idle_W() -> bool:
    from onboard.profile import ProfileError, profile_from_dict

    try:
        profile_from_dict({"energy": {"idle_W": 0.0}})
        return True
    except ProfileError:
        return False



def register(sub) -> None:
    from calib.args import add_progress_flags
    from calib.common import summary
    from onboard.argtypes import positive_float

    p = sub.add_parser("energy", help="joules per local inference, per cloud request and byte; "
                       "idle power", description=summary(__doc__) + " Writes [energy].")
    p.add_argument("--profile", type=Path, required=True, metavar="FILE",
                   help="the car profile (its models, cloud server; [energy] is written)")
    p.add_argument("--power-source", choices=SOURCES, default="ina3221",
                   help="ina3221 (Jetson rails in sysfs, default), tegrastats, or constant")
    p.add_argument("--watts", type=positive_float, metavar="W",
                   help="--power-source constant: the board's power draw")
    p.add_argument("--seconds", type=positive_float, required=True, metavar="S",
                   help="length of each of the four phases")
    p.add_argument("--rails", help="rails to sum, comma-separated (default: the input rail)")
    p.add_argument("--sysfs", type=Path, default=Path("/sys"), metavar="DIR",
                   help="where sysfs is mounted (default /sys)")
    p.add_argument("--tegrastats", default="tegrastats", help="the tegrastats program")
    p.add_argument("--address", help="cloud server HOST:PORT (default: the profile's)")
    p.add_argument("--timeout-ms", type=positive_float, default=2000.0,
                   help="a cloud reply later than this is a failed request (default 2000)")
    p.add_argument("--skip-cloud", action="store_true",
                   help="measure idle and local only (cloud_J, per_byte_J left as they are)")
    p.add_argument("--json", action="store_true", help="print the values and phases as JSON")
    add_progress_flags(p)
    p.set_defaults(func=run)


def measure_all(profile, meter: PowerMeter, seconds: float, address: str | None,
                skip_cloud: bool, show: bool, timeout_s: float = 2.0) -> dict[str, Phase]:
    local = local_head_work(profile.models.bundle, tuple(profile.models.providers),
                            profile.models.threads)
    cloud = {}
    closers = []
    try:
        if not skip_cloud:
            addr = address or profile.cloud.address
            for name, fp16 in (("cloud_fp16", True), ("cloud_fp32", False)):
                work, close = cloud_work(addr, profile.cloud.token_file, profile.cloud.tls_ca,
                                         fp16, timeout_s)
                closers.append(close)
                _check_reachable(work, addr)
                cloud[name] = work
        phases = {}
        with Integrator(meter) as integ:
            phases["idle"] = run_phase("idle", None, seconds, integ, show)
            phases["local"] = run_phase("local", local, seconds, integ, show)
            for name, work in cloud.items():
                phases[name] = run_phase(name, work, seconds, integ, show)
        return phases
    finally:
        for close in closers:
            close()


def run(args: argparse.Namespace) -> int:
    from calib.common import load
    from calib.profile_edit import update_profile

    profile = load(args.profile)
    rails = [r.strip() for r in args.rails.split(",") if r.strip()] if args.rails else None
    meter = open_meter(args.power_source, args.watts, args.sysfs, rails, args.tegrastats)
    try:
        phases = measure_all(profile, meter, args.seconds, args.address, args.skip_cloud,
                             progress_enabled(args.progress), args.timeout_ms / 1000.0)
    finally:
        meter.close()
    values, notes = constants(phases["idle"], phases["local"], phases.get("cloud_fp16"),
                              phases.get("cloud_fp32"), args.power_source != "constant")
    if not schema_has_idle_W():
        notes.append(f"idle_W {values.pop('idle_W'):.4g} W measured but this profile schema "
                     "has no energy.idle_W yet; not written")
    values = {k: rounded(v, 6) for k, v in values.items()}
    written = update_profile(args.profile, {"energy": values})
    if args.json:
        print_json({**values, "power_source": meter.description,
                    "phases": {k: p.to_json() for k, p in phases.items()}, "notes": notes})
        return 0
    print(f"energy: {meter.description}, {args.seconds:g} s per phase")
    for p in phases.values():
        per = f", {p.count} ops, {p.per_op_s * 1e3:.3f} ms each" if p.count else ""
        print(f"  {p.name:10s} {p.mean_W:8.3f} W{per}")
    print("  " + "  ".join(f"{k} {v:.4g}" for k, v in values.items()))
    for n in notes:
        print(f"  note: {n}")
    print(f"wrote energy.{', energy.'.join(values)} to {written.path} "
          f"(backup {written.backup.name})")
    return 0
