"""Power meters for ``calib energy``: a Jetson's INA3221 rails, tegrastats, or a given wattage.

- ``ina3221``: the rails in sysfs. Current L4T (hwmon driver): ``.../ina3221/*/hwmon/hwmon*/``
  with ``inN_label`` (rail name), ``inN_input`` (bus mV) and ``currN_input`` (mA), power = V x I.
  Older L4T (Nano, TX2; iio driver ``ina3221x``): ``rail_name_N`` and ``in_powerN_input`` (mW).
- ``tegrastats``: runs ``tegrastats --interval MS`` and reads the rails it prints, e.g.
  ``VDD_IN 4706mW/4706mW`` (Orin) or ``POM_5V_IN 2335/2335`` (Nano): the first number is now.
- ``constant``: a fixed wattage (``--watts``) for a computer without a meter.

Rails: by default the board's input rail when there is one (``VDD_IN``, ``POM_5V_IN``, ...: it
already contains the others, summing would count them twice), else the sum of every rail;
``--rails A,B`` picks them. ``Integrator`` samples a meter on a thread and gives the mean power
of an interval, so a phase's energy is mean power x duration.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from calib.common import CalibError

TOTAL_RAILS = ("VDD_IN", "POM_5V_IN", "VIN_SYS_5V0", "VDD_IN_SYS", "VIN")
_TEGRA = re.compile(r"\b([A-Z][A-Z0-9_]*) (\d+)(?:mW)?/(\d+)(?:mW)?(?=\s|$)")


class PowerMeter(Protocol):
    description: str

    def watts(self) -> float: ...

    def close(self) -> None: ...


def choose_rails(available: Sequence[str], wanted: Sequence[str] | None) -> list[str]:
    """The rails to sum: ``wanted`` (checked), else the input rail, else all of them."""
    if wanted:
        missing = [r for r in wanted if r not in available]
        if missing:
            raise CalibError(f"no rail {', '.join(missing)}; this board has "
                             f"{', '.join(available) or 'none'}")
        return list(wanted)
    total = [r for r in TOTAL_RAILS if r in available]
    return total[:1] or list(available)


# -- INA3221 in sysfs -----------------------------------------------------------------------

@dataclass(frozen=True)
class Rail:
    name: str
    read_w: Callable[[], float]


def _read_number(path: Path) -> float:
    return float(path.read_text().strip())


def find_ina3221_rails(root: Path = Path("/sys")) -> dict[str, Rail]:
    """Every INA3221 rail under ``root`` (a sysfs tree), by name."""
    rails: dict[str, Rail] = {}
    hwmons = list(root.glob("bus/i2c/drivers/ina3221/*/hwmon/hwmon*"))
    hwmons += [d for d in root.glob("class/hwmon/hwmon*")
               if (d / "name").is_file() and (d / "name").read_text().strip() == "ina3221"]
    for d in sorted(set(p.resolve() for p in hwmons)):
        for label in sorted(d.glob("in[0-9]*_label")):
            n = label.name[2:-len("_label")]
            volt, curr = d / f"in{n}_input", d / f"curr{n}_input"
            if not (volt.is_file() and curr.is_file()):
                continue
            if (d / f"in{n}_enable").is_file() and _read_number(d / f"in{n}_enable") == 0:
                continue
            name = label.read_text().strip()
            rails[name] = Rail(name, lambda v=volt, c=curr: _read_number(v) * _read_number(c)
                               / 1e6)
    for d in sorted(root.glob("bus/i2c/drivers/ina3221x/*/iio:device*")):
        for label in sorted(d.glob("rail_name_[0-9]*")):
            n = label.name.rsplit("_", 1)[1]
            power = d / f"in_power{n}_input"
            if power.is_file():
                name = label.read_text().strip()
                rails[name] = Rail(name, lambda p=power: _read_number(p) / 1e3)
    return rails


class Ina3221Meter:
    def __init__(self, root: Path = Path("/sys"), rails: Sequence[str] | None = None) -> None:
        found = find_ina3221_rails(root)
        if not found:
            raise CalibError(f"no INA3221 rails under {root} (not a Jetson, or the driver is "
                             "not loaded): use --power-source tegrastats or constant --watts W")
        names = choose_rails(sorted(found), rails)
        self.rails = [found[n] for n in names]
        self.description = f"ina3221 {'+'.join(names)}"
        self.watts()  # readable now, or a clear error now

    def watts(self) -> float:
        try:
            return sum(r.read_w() for r in self.rails)
        except (OSError, ValueError) as e:
            raise CalibError(f"cannot read the INA3221 rails: {e}") from None

    def close(self) -> None:
        pass


# -- tegrastats -----------------------------------------------------------------------------

def parse_tegrastats(line: str) -> dict[str, float]:
    """Rail name -> current power in W from one tegrastats line."""
    return {m.group(1): int(m.group(2)) / 1e3 for m in _TEGRA.finditer(line)}


class TegrastatsMeter:
    """Reads a ``tegrastats`` process's lines on a thread; ``watts()`` is the newest total."""

    def __init__(self, command: str = "tegrastats", rails: Sequence[str] | None = None,
                 interval_ms: int = 100, first_line_s: float = 5.0) -> None:
        exe = shutil.which(command) or (command if Path(command).is_file() else None)
        if exe is None:
            raise CalibError(f"{command} not found (it ships with JetPack): use --power-source "
                             "ina3221 or constant --watts W")
        self._proc = subprocess.Popen([exe, "--interval", str(interval_ms)],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                      text=True)
        self._latest: dict[str, float] = {}
        self._ready = threading.Event()
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(first_line_s):
            self.close()
            raise CalibError(f"{command} printed no rail power within {first_line_s:g} s")
        self.names = choose_rails(sorted(self._latest), rails)
        self.description = f"tegrastats {'+'.join(self.names)}"

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            rails = parse_tegrastats(line)
            if rails:
                with self._lock:
                    self._latest = rails
                self._ready.set()

    def watts(self) -> float:
        with self._lock:
            return sum(self._latest.get(n, 0.0) for n in self.names)

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()


class ConstantMeter:
    def __init__(self, watts: float) -> None:
        if not watts > 0:
            raise CalibError(f"--watts must be > 0, got {watts}")
        self.value = float(watts)
        self.description = f"constant {watts:g} W"

    def watts(self) -> float:
        return self.value

    def close(self) -> None:
        pass


def open_meter(source: str, watts: float | None = None, sysfs: Path = Path("/sys"),
               rails: Sequence[str] | None = None, tegrastats: str = "tegrastats") -> PowerMeter:
    if source == "constant":
        if watts is None:
            raise CalibError("--power-source constant needs --watts W (the board's power draw)")
        return ConstantMeter(watts)
    if watts is not None:
        raise CalibError(f"--watts is for --power-source constant, not {source}")
    if source == "ina3221":
        return Ina3221Meter(sysfs, rails)
    if source == "tegrastats":
        return TegrastatsMeter(tegrastats, rails)
    raise CalibError(f"unknown power source {source!r}: ina3221, tegrastats or constant")


# -- integration ----------------------------------------------------------------------------

class Integrator:
    """Samples ``meter.watts()`` at ``rate_hz`` on a thread; ``mean_W`` of a time interval."""

    def __init__(self, meter: PowerMeter, rate_hz: float = 200.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.meter, self.period, self.clock = meter, 1.0 / rate_hz, clock
        self._samples: list[tuple[float, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Integrator:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set() and self.sample():
            self._stop.wait(self.period)

    def sample(self) -> bool:
        """Read the meter once, stamped by ``clock``; False (and the error kept for
        ``mean_W``) when it failed. The thread calls it; a test on a fake clock can."""
        try:
            w = self.meter.watts()
        except Exception as e:  # reported by mean_W, in the caller's thread
            self._error = e
            return False
        with self._lock:
            self._samples.append((self.clock(), w))
        return True

    def mean_W(self, t0: float, t1: float) -> float:
        """Time-weighted mean power over [t0, t1] (samples held until the next one)."""
        if self._error is not None:
            raise self._error
        with self._lock:
            pts = [(t, w) for t, w in self._samples if t0 <= t <= t1]
            before = [(t, w) for t, w in self._samples if t < t0][-1:]
        pts = before + pts
        if not pts:
            raise CalibError("the power meter gave no reading in a phase: is it too slow?")
        total, span = 0.0, 0.0
        for i, (t, w) in enumerate(pts):
            start = max(t, t0)
            end = pts[i + 1][0] if i + 1 < len(pts) else t1
            end = min(max(end, start), t1)
            total += w * (end - start)
            span += end - start
        return total / span if span > 0 else pts[-1][1]
