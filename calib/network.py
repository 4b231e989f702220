"""``calib network``: round trips to the cloud server, measured with the car's own cloud client.

    python -m calib network --address 10.0.0.5:8001 --token-file token.txt --seconds 60 \\
        --rate 20 --out cars/red/rtt.txt --profile cars/red/car.toml

Requests go out at ``--rate`` Hz through ``onboard.cloud.client.CloudClient.infer`` (blocking,
the embedding and goal shapes the agent sends, FP16 or FP32 as the profile says); each round
trip is timed on the monotonic clock around the call, so it includes everything the car waits
for: serialisation, the radio, the server's queue and compute. A request without a reply within
``--timeout-ms`` is lost. From the samples: p50/p99, the loss rate, and fits of the two families
``onboard/cloud/netem/`` emulates, each with its Kolmogorov-Smirnov goodness of fit:

- Gaussian by its moments (mean, standard deviation), written ``gaussian:mean=M,std=S``;
- Pareto by maximum likelihood (scale = the smallest round trip, shape from the log spacing,
  both bias-corrected), written ``pareto:SHAPE,SCALE``.

``--out`` receives the samples as a ``trace:`` file (one round trip per line in seconds, ``lost``
for a lost request), which the twin replays. With ``--profile``, ``cloud.measured_latency`` is set
to the family chosen by ``--model`` (``best`` = the smaller KS distance; ``trace`` = the file
itself), plus ``loss=P`` when requests were lost: what the twin and router training emulate for
this car (``offboard train-router --profile``). ``cloud.latency`` (emulation added on top of the
real link) is set too in a twin profile, and in a car's only with ``--set-latency``: on a car the
measured delay would otherwise count twice.

Decisions, documented:
- One request at a time: the next one leaves at its slot or, if the previous reply came later,
  as soon as it came. A slow link therefore lowers the achieved rate instead of queueing
  requests behind each other, which would measure the queue, not the link.
- The first ``--warmup`` requests (channel set-up, TCP/TLS handshakes) are not counted.
- A server that never answers is said within seconds, not after SECONDS x HZ lost requests
  (60 s at 20 Hz with the 2 s timeout: 40 minutes): when no request has had a reply
  ``--connect-timeout-ms`` (default 10000) after the first was sent, the measurement stops with
  one line naming the address. Once one reply has come, lost requests are measured as loss.
- The KS p-value is computed with parameters fitted to the same data, so it is optimistic
  (Lilliefors); it ranks the two families, it does not prove either.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.common import CalibError, print_json, progress, progress_enabled, rounded
from firmware_bridge.schedule import Deadlines

JSON_KEYS = ("p50_ms", "p99_ms", "loss", "gaussian", "pareto", "samples")
MODELS = ("best", "gaussian", "pareto", "trace")


@dataclass(frozen=True)
class Fit:
    family: str
    params: dict[str, float]
    ks: float  # Kolmogorov-Smirnov distance between the samples and the fitted CDF
    p_value: float

    def to_json(self) -> dict[str, float]:
        return {**{k: rounded(v, 6) for k, v in self.params.items()},
                "ks": rounded(self.ks, 6), "p_value": rounded(self.p_value, 6)}


@dataclass(frozen=True)
class Measurement:
    samples: tuple[float | None, ...]  # round trips, seconds; None = lost
    rate_hz: float
    seconds: float

    @property
    def replies(self) -> np.ndarray:
        return np.array([s for s in self.samples if s is not None], float)

    @property
    def loss(self) -> float:
        return 1.0 - len(self.replies) / len(self.samples) if self.samples else 1.0


# -- measuring ------------------------------------------------------------------------------

class NoReply(CalibError):
    """No request got a reply within the first-reply deadline."""


def measure(infer: Callable[[], bool], seconds: float, rate_hz: float, warmup: int = 10,
            show: bool = False, clock: Callable[[], float] = time.monotonic,
            sleep: Callable[[float], None] = time.sleep,
            first_reply_s: float | None = None) -> Measurement:
    """Call ``infer()`` (True: a reply came) ``seconds`` x ``rate_hz`` times, one per slot of
    1/rate_hz (or at once when the previous reply came after the slot), timing each call; the
    first ``warmup`` calls are not counted. Raises ``NoReply`` when no call has had a reply
    ``first_reply_s`` after the first one started."""
    period = 1.0 / rate_hz
    deadline = FirstReply(clock, first_reply_s)
    for _ in range(warmup):
        deadline.check(infer())
    samples: list[float | None] = []
    planned = max(1, round(seconds * rate_hz))
    slots = Deadlines(period, clock())
    bar = progress(total=planned, desc="round trips", enabled=show, unit="req")
    try:
        for _ in range(planned):
            wait = slots.next_t - clock()
            if wait > 0:
                sleep(wait)
            t0 = clock()
            ok = infer()
            samples.append(clock() - t0 if ok else None)
            slots.advance(clock())
            deadline.check(ok)
            bar.update(1)
    finally:
        bar.close()
    return Measurement(tuple(samples), rate_hz, seconds)


class FirstReply:
    """Raises ``NoReply`` once ``limit_s`` has passed since the start without any reply."""

    def __init__(self, clock: Callable[[], float], limit_s: float | None) -> None:
        self.clock, self.limit_s = clock, limit_s
        self.start = clock()
        self.replied = limit_s is None
        self.sent = 0

    def check(self, ok: bool) -> None:
        self.sent += 1
        self.replied = self.replied or ok
        if not self.replied and self.clock() - self.start >= self.limit_s:
            raise NoReply(f"no reply within {self.limit_s:g} s ({self.sent} requests sent)")


def cloud_infer(address: str, token_file: Path | None, tls_ca: Path | None, fp16: bool,
                timeout_s: float, seed: int = 0) -> tuple[Callable[[], bool], Callable[[], None]]:
    """``infer()`` through the car's CloudClient with an agent-shaped request, and ``close()``."""
    from onboard.cloud.client import CloudClient

    client = CloudClient(address, token_file=token_file, tls_ca=tls_ca, fp16=fp16,
                         default_deadline_s=timeout_s)
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((1, 1, 24, 24)).astype(np.float32)
    goal = np.array([2.0, 0.5], np.float32)

    def infer() -> bool:
        return client.infer(x, goal, timeout_s) is not None

    return infer, client.close


# -- fitting --------------------------------------------------------------------------------

def fit_gaussian(x: np.ndarray) -> Fit:
    mean, std = float(np.mean(x)), float(np.std(x, ddof=1))
    cdf = [0.5 * (1.0 + math.erf((v - mean) / (std * math.sqrt(2.0)))) if std > 0
           else float(v >= mean) for v in np.sort(x)]
    ks = _ks(np.array(cdf))
    return Fit("gaussian", {"mean_s": mean, "std_s": std}, ks, ks_p_value(ks, len(x)))


def fit_pareto(x: np.ndarray) -> Fit:
    """Pareto type I by maximum likelihood, bias-corrected (shape: (n-2)/n; scale: 1 - 1/(n a))."""
    n = len(x)
    lo = float(np.min(x))
    logs = float(np.sum(np.log(x / lo)))
    if logs <= 0:
        raise CalibError("every round trip is the same: no Pareto tail to fit")
    shape = (n - 2) / logs if n > 2 else n / logs
    scale = lo * (1.0 - 1.0 / (n * shape))
    cdf = 1.0 - (scale / np.maximum(np.sort(x), scale)) ** shape
    ks = _ks(cdf)
    return Fit("pareto", {"shape": shape, "scale_s": scale}, ks, ks_p_value(ks, n))


def _ks(cdf_sorted: np.ndarray) -> float:
    """KS distance of the fitted CDF evaluated at the sorted samples from the empirical one."""
    n = len(cdf_sorted)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - cdf_sorted), np.max(cdf_sorted - (i - 1) / n)))


def ks_p_value(d: float, n: int) -> float:
    """Asymptotic Kolmogorov p-value with Stephens' small-sample correction."""
    lam = (math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d
    if lam < 0.2:
        return 1.0
    total = sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))
    return float(min(max(2.0 * total, 0.0), 1.0))


def summarize(m: Measurement) -> dict:
    """The JSON result: percentiles, loss, both fits, the number of requests."""
    x = m.replies
    if len(x) < 10:
        raise CalibError(f"only {len(x)} of {len(m.samples)} requests got a reply; need at "
                         "least 10 to fit (is the server up, the address right, the timeout "
                         "long enough?)")
    g, p = fit_gaussian(x), fit_pareto(x)
    return {"p50_ms": rounded(float(np.percentile(x, 50)) * 1e3, 6),
            "p99_ms": rounded(float(np.percentile(x, 99)) * 1e3, 6),
            "loss": rounded(m.loss, 6), "gaussian": g.to_json(), "pareto": p.to_json(),
            "samples": len(m.samples)}


def latency_spec(result: dict, model: str, trace: Path, profile_dir: Path) -> str:
    """The ``cloud.latency`` string for the chosen family (netem grammar)."""
    if model == "best":
        model = "gaussian" if result["gaussian"]["ks"] <= result["pareto"]["ks"] else "pareto"
    loss = f",loss={result['loss']:.6g}" if result["loss"] > 0 else ""
    if model == "gaussian":
        g = result["gaussian"]
        return f"gaussian:mean={g['mean_s']:.6g},std={g['std_s']:.6g}{loss}"
    if model == "pareto":
        p = result["pareto"]
        return f"pareto:{p['shape']:.6g},{p['scale_s']:.6g}{loss}"
    path = trace.resolve()
    rel = os.path.relpath(path, profile_dir.resolve())
    return f"trace:{rel if not rel.startswith('..') else path}"


def write_trace(path: Path, m: Measurement, address: str) -> None:
    lines = [f"# calib network: {address}, {len(m.samples)} requests at {m.rate_hz:g} Hz, "
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}; round trips in seconds, 'lost' = no reply"]
    lines += ["lost" if s is None else f"{s:.6f}" for s in m.samples]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines) + "\n")
    except OSError as e:
        raise CalibError(f"cannot write --out {path}: {e.strerror or e}") from None


# -- command --------------------------------------------------------------------------------


def _count(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"want a whole number >= 0, got {text!r}")
    return int(text)


def register(sub) -> None:
    from calib.args import add_progress_flags
    from calib.common import summary
    from onboard.argtypes import positive_float

    p = sub.add_parser("network", help="round trips to the cloud; its latency profile",
                       description=summary(__doc__) + " Writes a trace file and, with "
                       "--profile, cloud.latency.")
    p.add_argument("--address", help="the server, HOST:PORT (default: the profile's)")
    p.add_argument("--token-file", type=Path, metavar="F", help="bearer token file (default: "
                   "the profile's)")
    p.add_argument("--tls-ca", type=Path, metavar="F", help="CA of the server (default: the "
                   "profile's)")
    p.add_argument("--seconds", type=positive_float, required=True,
                   help="how long to measure: SECONDS x HZ requests")
    p.add_argument("--rate", type=positive_float, required=True, metavar="HZ",
                   help="requests per second (the car sends at its control rate)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="the trace file to write (trace: format of onboard/cloud/netem/)")
    p.add_argument("--profile", type=Path, metavar="FILE",
                   help="the profile: its [cloud] settings are the defaults, and its "
                        "cloud.measured_latency is set (and cloud.latency, see --set-latency)")
    p.add_argument("--set-latency", action="store_true",
                   help="set cloud.latency even in a car's profile (default: only in a twin "
                        "profile; on a car it would add emulated delay to the real link)")
    p.add_argument("--model", choices=MODELS, default="best",
                   help="what cloud.latency becomes (default best: the closer fit by KS)")
    p.add_argument("--timeout-ms", type=positive_float, default=2000.0,
                   help="a reply later than this counts as lost (default 2000)")
    p.add_argument("--connect-timeout-ms", type=positive_float, default=10000.0,
                   help="stop when no request has had a reply this long after the first was "
                        "sent (default 10000): a server that is not there is said at once")
    p.add_argument("--warmup", type=_count, default=10, metavar="N",
                   help="requests sent first and not counted (default 10)")
    p.add_argument("--fp32", action="store_true", help="send FP32 (default: the profile's "
                   "payload, else FP16)")
    p.add_argument("--json", action="store_true", help=f"print one JSON object {JSON_KEYS}")
    add_progress_flags(p)
    p.set_defaults(func=run)


def _client_settings(args: argparse.Namespace):
    """Address, token, CA and payload: the flags first, then the profile's cloud section."""
    address, token, ca, fp16 = args.address, args.token_file, args.tls_ca, not args.fp32
    if args.profile is not None:
        from calib.common import load

        cloud = load(args.profile).cloud
        address = address or cloud.address
        token = token or cloud.token_file
        ca = ca or cloud.tls_ca
        fp16 = fp16 and cloud.payload == "fp16"
    if not address:
        raise CalibError("give --address HOST:PORT (or --profile, whose cloud.address is used)")
    for flag, f in (("--token-file", token), ("--tls-ca", ca)):
        if f is not None and not Path(f).is_file():
            raise CalibError(f"{flag} {f}: no such file")
    return address, token, ca, fp16


def run(args: argparse.Namespace) -> int:
    from calib.common import load, profile_file
    from calib.profile_edit import update_profile

    address, token, ca, fp16 = _client_settings(args)
    infer, close = cloud_infer(address, token, ca, fp16, args.timeout_ms / 1000.0)
    try:
        m = measure(infer, args.seconds, args.rate, args.warmup, progress_enabled(args.progress),
                    first_reply_s=args.connect_timeout_ms / 1000.0)
    except NoReply as e:
        raise CalibError(f"{address}: {e}: is `python -m offboard serve` running there, the "
                         "address and port right, and --tls-ca/--token-file what the server "
                         "wants? (nothing written)") from None
    finally:
        close()
    write_trace(args.out, m, address)
    result = summarize(m)
    written = note = None
    if args.profile is not None:
        folder = profile_file(args.profile).parent
        spec = latency_spec(result, args.model, args.out, folder)
        values = {"measured_latency": spec}
        if args.set_latency or getattr(load(args.profile), "is_twin", False):
            values["latency"] = spec
        else:
            note = ("note: cloud.latency not set: on a car it is emulated on top of the real "
                    "link (the delay would count twice); cloud.measured_latency holds it for "
                    "the twin and router training (or pass --set-latency)")
            print(note, file=sys.stderr)
        written = update_profile(args.profile, {"cloud": values})
    if args.json:
        print_json({k: result[k] for k in JSON_KEYS})
        return 0
    g, p = result["gaussian"], result["pareto"]
    print(f"network: {address}, {result['samples']} requests at {args.rate:g} Hz, "
          f"loss {100 * result['loss']:.2f} %")
    print(f"  p50 {result['p50_ms']:.2f} ms  p99 {result['p99_ms']:.2f} ms")
    print(f"  gaussian mean {g['mean_s'] * 1e3:.2f} ms std {g['std_s'] * 1e3:.2f} ms "
          f"(KS {g['ks']:.3f}, p {g['p_value']:.3f})")
    print(f"  pareto shape {p['shape']:.3f} scale {p['scale_s'] * 1e3:.2f} ms "
          f"(KS {p['ks']:.3f}, p {p['p_value']:.3f})")
    print(f"wrote the trace {args.out}")
    if written is not None:
        cloud = written.profile.cloud
        print(f"set cloud.measured_latency = {cloud.measured_latency!r}"
              + (f" and cloud.latency = {cloud.latency!r}" if "latency" in values else "")
              + f" in {written.path} (backup {written.backup.name})")
    return 0


__all__: Sequence[str] = ("Fit", "Measurement", "fit_gaussian", "fit_pareto", "ks_p_value",
                          "latency_spec", "measure", "summarize", "write_trace")
