"""From recorded step tests to actuator parameters: windows of held commands, then fits.

A *window* is a stretch where the command is held; after ``settle_s`` the car is in steady state
and one window gives one point: the raw actuator value the command became (through the bridge
configuration it was sent with) against what was measured:

- wheel angle, from the path's curvature: heading change per metre travelled (kappa, a ratio
  of two pose measurements, so no clock is involved), then delta = atan(kappa L) (bicycle
  model, L the wheelbase). The heading change is a least-squares slope over the window, the
  distance the chord between the mean positions of its first and last fifth lengthened to an
  arc: summing sample-to-sample steps would add up the tracker's noise instead;
- ground speed: the independent speed if the source gives one (an autopilot's EKF), else that
  arc over its duration.

A *step* is a change of the speed command between two held values: the rate of the ramp
(hold, constant rate from some instant, hold) that fits the step best is an acceleration (the
magnitude grew) or a deceleration (it shrank). With poses, the model's distance is fitted to
the distance travelled along the heading; with an independent speed (a Rover), to that speed.

Fits (``fit_vesc``, ``fit_rc``, ``fit_guided``):
- VESC steering: delta is linear in the servo position until the mechanism stops it. Points are
  *linear* when a neighbouring segment has the median slope (within 15 %); a line through them
  gives ``servo_gain`` (servo per rad) and ``servo_offset`` (the position for delta = 0); points
  beyond it at either end are the stop, whose angle is that side's limit. ``steering_max_rad``
  is the smaller of the two, and ``servo_min``/``servo_max`` the positions of +-that angle, so
  the bridge never drives the servo into a stop. An end the sweep did not reach saturation at
  is reported (``saturated``) and limited to the largest angle seen.
- VESC speed: ERPM against ground speed on nearly straight windows, least squares through 0
  (``erpm_per_mps``); in duty mode also ``speed_at_full_duty_mps``.
- ArduPilot RC: Rover normalises a pulse around RCn_TRIM to -1..1 past RCn_DZ, with the MIN and
  MAX of each side, and scales it to full steering; the fit searches the trim (1 us steps) and
  takes the full-stick angle by least squares (``rc_steering.trim``, ``rc_full_steering_rad``);
  the throttle likewise gives ``rc_full_throttle_mps``. GUIDED: speed against thrust gives
  ``wp_speed_mps``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from calib.common import CalibError, rounded
from calib.recording import Sample, Timeline
from firmware_bridge.config import BridgeConfig, RcChannel
from firmware_bridge.geometry import steering_for_curvature

MIN_SPEED_MPS = 0.15  # slower windows say nothing about the steering
STRAIGHT_RAD = 0.25  # |delta| below: gentle enough for the speed map (a pose point within
# half a wheelbase of the rear axle moves < 1 % faster than the axle on such a curve)
MIN_STEP_MPS = 0.25  # a smaller change of the speed command is not a usable step


@dataclass(frozen=True)
class Window:
    steering_cmd: float
    speed_cmd: float
    t0: float
    t1: float
    n: int
    speed: float  # measured ground speed, m/s
    delta: float | None  # measured wheel angle, rad (None: no poses or too slow)
    motor_speed: float | None  # mean of the bridge's speed telemetry
    steady: bool = True  # the speed did not drift within the window (the car had settled)


@dataclass(frozen=True)
class Step:
    kind: str  # "accel" or "decel"
    rate: float  # m/s^2, positive
    from_cmd: float
    to_cmd: float


@dataclass
class Result:
    updates: dict[str, dict[str, float | int]]  # table -> key -> value, the profile's names
    details: dict[str, object] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# -- windows and steps ----------------------------------------------------------------------

def _held(samples: Sequence[Sample], tol: float = 1e-4) -> list[tuple[int, int]]:
    """Index ranges [i, j) over which the command stays the same."""
    runs, i = [], 0
    for j in range(1, len(samples) + 1):
        if j == len(samples) or not (
                abs(samples[j].steering_cmd - samples[i].steering_cmd) <= tol
                and abs(samples[j].speed_cmd - samples[i].speed_cmd) <= tol):
            runs.append((i, j))
            i = j
    return runs


def _poses(samples: Sequence[Sample]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Times, positions (n, 2) and unwrapped headings of the samples that have a pose."""
    pts = [(s.t, s.x, s.y, s.yaw) for s in samples if None not in (s.x, s.y, s.yaw)]
    if len(pts) < 3:
        return None
    a = np.array(pts, float)
    return a[:, 0], a[:, 1:3], np.unwrap(a[:, 3])


def _arc(t: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> tuple[float, float, float]:
    """(arc length, heading change, duration) of a steady stretch, robust to tracker noise:
    the heading's rate is a least-squares slope over every sample, the distance the chord
    between the mean positions of the first and last fifth, lengthened to the arc that this
    heading change subtends."""
    k = max(1, len(t) // 5)
    ta, tb = float(np.mean(t[:k])), float(np.mean(t[-k:]))
    chord = float(np.linalg.norm(np.mean(xy[-k:], axis=0) - np.mean(xy[:k], axis=0)))
    theta = float(np.polyfit(t, yaw, 1)[0]) * (tb - ta)
    half = abs(theta) / 2
    arc = chord * (half / math.sin(half) if half > 1e-6 else 1.0)
    return arc, theta, tb - ta


def windows(samples: Sequence[Sample], settle_s: float, wheelbase_m: float,
            min_measure_s: float = 0.15) -> list[Window]:
    """One window per held command, measured after ``settle_s``."""
    out = []
    for i, j in _held(samples):
        run = samples[i:j]
        start = run[0].t + settle_s
        part = [s for s in run if s.t >= start]
        if len(part) < 5 or part[-1].t - part[0].t < min_measure_s:
            continue
        out.append(_measure(part, wheelbase_m))
    return out


def _measure(part: Sequence[Sample], wheelbase_m: float) -> Window:
    t0, t1 = part[0].t, part[-1].t
    poses = _poses(part)
    speeds = [s.speed for s in part if s.speed is not None]
    direction = float(np.sign(np.mean([s.speed_cmd for s in part])) or 1.0)
    arc = _arc(*poses) if poses is not None else None
    if speeds:
        speed = float(np.mean(speeds))
    elif arc is not None and arc[2] > 0:
        speed = direction * arc[0] / arc[2]
    else:
        speed = float("nan")
    delta = None
    if arc is not None and arc[0] > 0.05 and abs(speed) >= MIN_SPEED_MPS:
        kappa = arc[1] / arc[0] * direction  # heading change per metre: no clock involved
        delta = steering_for_curvature(kappa, wheelbase_m)
    motor = [s.motor_speed for s in part if s.motor_speed is not None]
    return Window(part[0].steering_cmd, part[0].speed_cmd, t0, t1, len(part), speed, delta,
                  float(np.mean(motor)) if motor else None, _steady(part, speed))


def _steady(part: Sequence[Sample], speed: float) -> bool:
    """False when the speed still changes by more than 5 % (+2 cm/s) across the window."""
    series = _speed_series(part)
    if series is None or len(series[0]) < 3 or not math.isfinite(speed):
        return True
    t, v = series
    drift = abs(float(np.polyfit(t, v, 1)[0])) * (t[-1] - t[0])
    return drift <= 0.05 * abs(speed) + 0.02


def _speed_series(samples: Sequence[Sample], span_s: float = 0.1
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, v): the independent speed, else the speed of the poses: the least-squares velocity
    of x and y over a sliding ``span_s`` (a Savitzky-Golay derivative, so tracker noise
    averages out instead of adding up)."""
    direct = [(s.t, s.speed) for s in samples if s.speed is not None]
    if len(direct) >= 5:
        a = np.array(direct, float)
        return a[:, 0], a[:, 1]
    poses = _poses(samples)
    if poses is None:
        return None
    t, xy, yaw = poses
    dt = max(float(np.median(np.diff(t))), 1e-4)
    h = max(2, int(round(span_s / dt / 2)))
    if len(t) <= 2 * h:
        return None
    w = np.arange(-h, h + 1, dtype=float)
    kernel = w / (w @ w)  # the LS slope per sample of a window, as a convolution
    vx = np.convolve(xy[:, 0], kernel[::-1], "valid") / dt
    vy = np.convolve(xy[:, 1], kernel[::-1], "valid") / dt
    heading = yaw[h:-h]  # along the heading: signed, and unbiased near standstill
    return t[h:-h], vx * np.cos(heading) + vy * np.sin(heading)


def steps(samples: Sequence[Sample], settle_s: float) -> list[Step]:
    """Acceleration and braking rates at every change of a held speed command."""
    runs = _held(samples)
    out = []
    for (i0, _), (i1, j1) in zip(runs, runs[1:], strict=False):
        a, b = samples[i0], samples[i1]
        if abs(b.speed_cmd - a.speed_cmd) < MIN_STEP_MPS or \
                abs(b.steering_cmd - a.steering_cmd) > 1e-4 or \
                samples[j1 - 1].t - b.t < settle_s or a.speed_cmd * b.speed_cmd < 0:
            continue
        rate = _ramp_rate(samples[i0:j1], b.t, settle_s)
        if rate is not None:
            kind = "accel" if abs(b.speed_cmd) > abs(a.speed_cmd) else "decel"
            out.append(Step(kind, rate, a.speed_cmd, b.speed_cmd))
    return out


RAMP_COARSE = np.geomspace(0.02, 6.0, 61)  # s: ramp durations searched first (10 % apart)


def _along_track(samples: Sequence[Sample]) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, distance along the heading): each step projected on the heading, so the tracker's
    noise telescopes away instead of adding up as it does in a sum of step lengths."""
    poses = _poses(samples)
    if poses is None:
        return None
    t, xy, yaw = poses
    mid = (yaw[1:] + yaw[:-1]) / 2
    d = np.diff(xy, axis=0)
    return t, np.concatenate([[0.0], np.cumsum(d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid))])


def _ramp_rate(span: Sequence[Sample], t_step: float, settle_s: float) -> float | None:
    """The rate of the ramp (hold v0, linear from an instant t0 for T seconds, hold v1) that
    best fits the step in least squares: the distance travelled when the car has poses, else
    the independent speed. v0 and v1 are fitted too (the model is linear in them), so every
    sample counts and tracker noise averages out. None when the step cannot be measured."""
    direct = [(s.t, s.speed) for s in span if s.speed is not None]
    if len(direct) >= 5:
        a = np.array(direct, float)
        t, y, distance = a[:, 0], a[:, 1], False
    else:
        track = _along_track(span)
        if track is None:
            return None
        (t, y), distance = track, True
    sel = t >= t_step - settle_s
    t, y = t[sel], y[sel]
    if len(t) < 10 or t[-1] - t_step < 2 * settle_s / 3:
        return None
    # the ramp may start a little before the command's stamp (a tracker's latency) or after
    # it (the drive's own): search -0.15 .. +0.5 s around it, coarse then fine
    starts = np.arange(t_step - 0.15, t_step + min(0.5, (t[-1] - t_step) / 2), 0.02)
    t0, T, _, _ = _best(t, y, distance, starts, RAMP_COARSE)
    t0, T, v0, v1 = _best(t, y, distance, np.arange(t0 - 0.02, t0 + 0.0201, 0.002),
                          T * np.geomspace(0.9, 1.1, 41))
    dv = abs(v1 - v0)
    if dv < MIN_STEP_MPS / 2 or not RAMP_COARSE[0] < T < RAMP_COARSE[-1]:
        return None  # no step, or a ramp at the edge of the search: not identified
    return dv / T


def _best(t: np.ndarray, y: np.ndarray, distance: bool, starts: np.ndarray,
          ramps: np.ndarray) -> tuple[float, float, float, float]:
    """(t0, T, v0, v1) of the least-squares ramp over the grid ``starts`` x ``ramps``."""
    best = (math.inf, 0.0, 0.0, 0.0, 0.0)
    for t0 in starts:
        sse, v0, v1 = _ramp_fits(t, y, float(t0), distance, ramps)
        k = int(np.argmin(sse))
        if sse[k] < best[0]:
            best = (float(sse[k]), float(t0), float(ramps[k]), float(v0[k]), float(v1[k]))
    return best[1:]


def _ramp_fits(t: np.ndarray, y: np.ndarray, t0: float, distance: bool, ramps: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For a ramp starting at ``t0`` and each duration in ``ramps``: (squared error, v0, v1)
    of the least-squares fit. The model is v0 * f0 + v1 * f1 (+ an offset for a distance)."""
    T = ramps[:, None]
    tau = t[None, :] - t0
    c = np.clip(tau, 0.0, T)
    if distance:  # the integrals of the speed's two basis functions, from t0
        f1 = c * c / (2 * T) + np.maximum(tau - T, 0.0)
        f0 = np.minimum(tau, 0.0) + c - c * c / (2 * T)
        cols = [np.ones_like(f0), f0, f1]
    else:
        f1 = c / T
        cols = [1.0 - f1, f1]
    X = np.stack(cols, axis=-1)  # (ramps, samples, parameters)
    gram = np.einsum("rsi,rsj->rij", X, X) + 1e-12 * np.eye(len(cols))
    coef = np.linalg.solve(gram, np.einsum("rsi,s->ri", X, y)[..., None])[..., 0]
    resid = np.einsum("rsi,ri->rs", X, coef) - y[None, :]
    sse = np.sum(resid ** 2, axis=1)
    return sse, coef[:, -2], coef[:, -1]


# -- VESC -----------------------------------------------------------------------------------

def servo_position(cfg: BridgeConfig, steering_cmd: float) -> float:
    """The servo position the bridge sent for a command (its clamps included)."""
    lim, v = cfg.limits, cfg.vesc
    steer = min(max(steering_cmd, -lim.steering_max_rad), lim.steering_max_rad)
    return min(max(v.servo_gain * steer + v.servo_offset, v.servo_min), v.servo_max)


def clamped_speed(cfg: BridgeConfig, speed_cmd: float) -> float:
    lim = cfg.limits
    return min(max(speed_cmd, lim.speed_min_mps), lim.speed_max_mps)


@dataclass(frozen=True)
class SteeringFit:
    gain: float  # raw units per rad
    offset: float  # raw value for delta = 0
    limit_low: float | None  # stop angle reached at the low raw end (None: not reached)
    limit_high: float | None
    extreme: float  # largest |delta| measured
    rms_rad: float
    points: int


def fit_linear_with_stops(raw: np.ndarray, delta: np.ndarray) -> SteeringFit:
    """delta linear in raw between mechanical stops (see the module docstring)."""
    keys = np.round(raw, 6)
    raw = np.unique(keys)  # windows at the same raw value: one point, their mean
    delta = np.array([float(np.mean(delta[keys == r])) for r in raw])
    if len(raw) < 3:
        raise CalibError(f"only {len(raw)} steering points; need at least 3 (a longer --hold, "
                         "a faster --sweep-speed, or poses in the log)")
    slopes = np.diff(delta) / np.diff(raw)
    mid = float(np.median(slopes))
    if mid == 0:
        raise CalibError("the heading never changed with the steering: no pose source, or "
                         "the servo is not connected")
    good = np.abs(slopes - mid) <= 0.15 * abs(mid)
    linear = np.zeros(len(raw), bool)
    linear[:-1] |= good
    linear[1:] |= good
    if linear.sum() < 3:
        raise CalibError("fewer than 3 steering points lie on a line: the measurement is too "
                         "noisy (longer --hold) or the sweep is all in the stops (--servo-range)")
    idx = np.flatnonzero(linear)
    lo_i, hi_i = idx[0], idx[-1]
    a, b = np.polyfit(raw[lo_i:hi_i + 1], delta[lo_i:hi_i + 1], 1)
    resid = delta[lo_i:hi_i + 1] - (a * raw[lo_i:hi_i + 1] + b)
    low = float(np.mean(delta[:lo_i])) if lo_i > 0 else None
    high = float(np.mean(delta[hi_i + 1:])) if hi_i < len(raw) - 1 else None
    return SteeringFit(1.0 / a, -b / a, low, high, float(np.max(np.abs(delta))),
                       float(np.sqrt(np.mean(resid ** 2))), int(hi_i - lo_i + 1))


def _turning_windows(ws: Sequence[Window]) -> list[Window]:
    """The steering points: windows with a wheel angle whose speed had settled. The heading
    often comes a little older than the position (a separate message, ATTITUDE on a Rover);
    at a steady speed that lag cancels in heading per metre, but in a window still
    accelerating the heading covers less of the arc than the distance does, and the angle read
    3-8 % small on the twin's speed steps (the trim 3-5 us off)."""
    return [w for w in ws if w.delta is not None and w.steady]


def _speed_windows(ws: Sequence[Window]) -> list[Window]:
    out = [w for w in ws if w.delta is not None and abs(w.delta) < STRAIGHT_RAD
           and abs(w.speed) >= MIN_SPEED_MPS and w.steady]
    if not out:
        raise CalibError("no steady, nearly straight window with speed: the speed map needs "
                         "some (a longer --hold or --settle lets the car reach its speed)")
    return out


def fit_vesc(tl: Timeline, settle_s: float, wheelbase_m: float) -> Result:
    cfg = tl.config
    ws = windows(tl.samples, settle_s, wheelbase_m)
    turning = _turning_windows(ws)
    raw = np.array([servo_position(cfg, w.steering_cmd) for w in turning])
    st = fit_linear_with_stops(raw, np.array([w.delta for w in turning]))
    notes = []
    ends = []
    for name, value, edge in (("low", st.limit_low, raw.min()), ("high", st.limit_high,
                                                                 raw.max())):
        if value is None:
            ends.append(abs((edge - st.offset) / st.gain))
            notes.append(f"the steering did not reach its stop at the {name} servo end "
                         f"({edge:.3f}); the limit there is what the sweep reached")
        else:
            ends.append(abs(value))
    steer_max = min(ends)
    s_a, s_b = st.offset + st.gain * steer_max, st.offset - st.gain * steer_max
    vesc = {"servo_gain": rounded(st.gain), "servo_offset": rounded(st.offset),
            "servo_min": rounded(max(min(s_a, s_b), 0.0)),
            "servo_max": rounded(min(max(s_a, s_b), 1.0))}
    straight = _speed_windows(ws)
    erpm = np.array([(w.motor_speed if w.motor_speed is not None
                      else clamped_speed(cfg, w.speed_cmd)) * cfg.vesc.erpm_per_mps
                     for w in straight])
    v = np.array([w.speed for w in straight])
    vesc["erpm_per_mps"] = rounded(float(erpm @ v / (v @ v)))
    if cfg.vesc.motor_mode == "duty":
        duty = np.array([clamped_speed(cfg, w.speed_cmd) / cfg.vesc.speed_at_full_duty_mps
                         for w in straight])
        vesc["speed_at_full_duty_mps"] = rounded(float(duty @ v / (duty @ duty)))
    limits = {"steering_max_rad": rounded(min(steer_max, 1.0))}
    details = {"steering_rms_rad": st.rms_rad, "steering_points": st.points,
               "saturated": {"low": st.limit_low is not None,
                             "high": st.limit_high is not None},
               "speed_points": len(straight), "windows": len(ws)}
    return Result({"vehicle.vesc": vesc, "vehicle.limits": limits}, details, notes)


# -- ArduPilot Rover ------------------------------------------------------------------------

def steering_pulse(cfg: BridgeConfig, steering_cmd: float) -> int:
    lim, m = cfg.limits, cfg.mavlink
    steer = min(max(steering_cmd, -lim.steering_max_rad), lim.steering_max_rad)
    return m.rc_steering.pulse(-steer / m.rc_full_steering_rad)


def throttle_norm(cfg: BridgeConfig, speed_cmd: float) -> float:
    m = cfg.mavlink
    stick = m.throttle_stick(clamped_speed(cfg, speed_cmd), cfg.limits.speed_max_mps)
    return m.rc_throttle.norm(m.rc_throttle.pulse(stick, m.throttle_steps),
                              steps=m.throttle_steps)


def fit_trim(pwm: np.ndarray, delta: np.ndarray, ch: RcChannel) -> tuple[int, float, float]:
    """(trim, full-stick angle, rms) minimising the error of delta = -full * norm(pwm, trim)."""
    best = None
    for trim in range(ch.min + ch.dead_zone + 25, ch.max - ch.dead_zone - 24):
        n = np.array([ch.norm(p, trim) for p in pwm])
        if not n.any():
            continue
        full = float(-(n @ delta) / (n @ n))
        err = float(np.mean((delta + full * n) ** 2))
        if best is None or err < best[2]:
            best = (trim, full, err)
    if best is None:
        raise CalibError("cannot fit the steering trim: no pulse away from the centre")
    return best[0], best[1], math.sqrt(best[2])


def fit_rc(tl: Timeline, settle_s: float, wheelbase_m: float) -> Result:
    cfg, m = tl.config, tl.config.mavlink
    ws = windows(tl.samples, settle_s, wheelbase_m)
    turning = _turning_windows(ws)
    if len(turning) < 3:
        raise CalibError(f"only {len(turning)} steady steering points with speed and a heading; "
                         "need at least 3")
    pwm = np.array([steering_pulse(cfg, w.steering_cmd) for w in turning], float)
    trim, full, rms = fit_trim(pwm, np.array([w.delta for w in turning]), m.rc_steering)
    if full <= 0:
        raise CalibError("the car steers the wrong way for the pulses sent: check the servo "
                         "reversal (SERVO1_REVERSED) on the autopilot")
    straight = _speed_windows(ws)
    n = np.array([throttle_norm(cfg, w.speed_cmd) for w in straight])
    v = np.array([w.speed for w in straight])
    updates = {"vehicle.mavlink": {"rc_full_steering_rad": rounded(full),
                                   "rc_full_throttle_mps": rounded(float(n @ v / (n @ n)))},
               "vehicle.mavlink.rc_steering": {"trim": int(trim)},
               "vehicle.limits": {"steering_max_rad": rounded(min(full, 1.0))}}
    details = {"steering_rms_rad": rms, "steering_points": len(turning),
               "speed_points": len(straight), "windows": len(ws)}
    return Result(updates, details)


def fit_guided(tl: Timeline, settle_s: float, wheelbase_m: float) -> Result:
    cfg = tl.config
    ws = [w for w in windows(tl.samples, settle_s, wheelbase_m)
          if abs(w.speed) >= MIN_SPEED_MPS and w.steady]
    if not ws:
        raise CalibError("no GUIDED window with speed: WP_SPEED cannot be measured")
    thrust = np.array([clamped_speed(cfg, w.speed_cmd) / cfg.mavlink.wp_speed_mps for w in ws])
    v = np.array([w.speed for w in ws])
    wp = float(thrust @ v / (thrust @ thrust))
    notes = []
    if wp < cfg.limits.speed_max_mps:
        notes.append(f"measured WP_SPEED {wp:.3g} m/s is below limits.speed_max_mps: the "
                     "attitude style refuses that; lower the limit or raise WP_SPEED")
    return Result({"vehicle.mavlink": {"wp_speed_mps": rounded(wp)}}, {"guided_points": len(ws)},
                  notes)


def fit_limits(timelines: Sequence[Timeline], settle_s: float) -> Result:
    """Acceleration and braking limits from every speed step of every phase."""
    found = [s for tl in timelines for s in steps(tl.samples, settle_s)]
    accel = [s.rate for s in found if s.kind == "accel"]
    decel = [s.rate for s in found if s.kind == "decel"]
    updates: dict[str, float] = {}
    notes = []
    if accel:
        updates["accel_mps2"] = rounded(float(np.median(accel)))
    else:
        notes.append("no usable acceleration step: accel_mps2 left as it was")
    if decel:
        updates["decel_mps2"] = rounded(float(np.median(decel)))
    else:
        notes.append("no usable braking step: decel_mps2 left as it was")
    return Result({"vehicle.limits": updates} if updates else {},
                  {"accel_steps": accel, "decel_steps": decel}, notes)


def merge(results: Sequence[Result]) -> Result:
    out = Result({})
    for r in results:
        for table, values in r.updates.items():
            out.updates.setdefault(table, {}).update(values)
        out.details.update(r.details)
        out.notes.extend(r.notes)
    return out


FITS = {"vesc": fit_vesc, "rc": fit_rc, "guided": fit_guided}


def fit_all(timelines: Sequence[Timeline], settle_s: float, wheelbase_m: float) -> Result:
    """Every phase's fit plus the acceleration limits, as one set of profile updates."""
    results = []
    for tl in timelines:
        if tl.phase not in FITS:
            raise CalibError(f"unknown phase {tl.phase!r} in the recording")
        results.append(FITS[tl.phase](tl, settle_s, wheelbase_m))
    results.append(fit_limits(timelines, settle_s))
    return merge(results)
