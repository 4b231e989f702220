"""A YDLIDAR X2(L) driver on pyserial: packet parser, revolution assembler, reader thread.

The X2 is "single channel": it takes no commands and streams packets at 115200 baud (8N1) as
soon as it is powered (YDLidar-SDK ``doc/YDLidar-SDK-Communication-Protocol.md``)::

    offset 0  PH   2 B  AA 55              packet header (0x55AA little-endian)
           2  CT   1 B  bit0 = 1: zero packet (start of a revolution); CT >> 1 = scan Hz x 10
           3  LSN  1 B  number of samples
           4  FSA  2 B  start angle: (FSA >> 1) / 64 degrees; bit0 is a check bit (1)
           6  LSA  2 B  end angle, same encoding
           8  CS   2 B  XOR of every other 16-bit little-endian word of the packet
          10  Si   2 B  x LSN: distance = Si / 4 mm, 0 = no return

Angles are interpolated from FSA to LSA (adding 360 when LSA < FSA), then each sample with a
distance d > 0 mm is corrected by ``atan(21.8 * (155.3 - d) / (155.3 * d))`` (in degrees): the
X2 is a triangulation sensor whose laser and lens sit apart.

Decisions, documented:
- The X2 measures angles **clockwise** (seen from above) from its 0 degree mark. The scans this
  module produces are counter-clockwise like the twin's LiDAR and ROS: the sensor-frame bearing is
  ``-angle_cw``, binned into ``beams`` beams from -pi (beam k looks along -pi + k * 2 pi / beams).
  The sensor's +x axis is its 0 degree mark; ``[car.lidar_mount] yaw`` places it on the car.
- A bin takes the *nearest* valid sample that falls in it (the X2 gives ~430 samples per
  revolution at 7 Hz, more than 360 bins): conservative for the safety supervisor.
- 0.0 means no valid return: distance 0, or outside [range_min, range_max] (the X2 is rated
  0.10-8 m; the SDK's own examples use a lower minimum, which lets near-field junk through).
- A revolution ends at the next zero packet; if a zero packet is lost (bad checksum), the angle
  wrapping back past 0 ends it instead. Samples before the first zero packet are discarded.
- A scan is stamped with ``time.monotonic()`` when its last packet arrived, i.e. when it became
  available; it spans the preceding ~1/7 s.
- The parser resynchronises on the next ``AA 55`` after garbage or a bad checksum, dropping one
  byte at a time so that a real header inside a false packet is never lost. The X2's power-on
  messages (``A5 5A ...``: scan start, device information) are skipped that way too.
- Only 2-byte samples (no intensity byte), as the X2 sends them.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from onboard.sensors.latest import Latest
from onboard.types import LaserScan

if TYPE_CHECKING:
    from onboard.profile import LidarConfig

HEADER = b"\xaa\x55"
HEADER_BYTES = 10
BAUDRATE = 115200
RANGE_MIN_M = 0.10
RANGE_MAX_M = 8.0


class LidarError(OSError):
    """The LiDAR's port cannot be opened or read; the message says what to check."""


@dataclass(frozen=True)
class X2Packet:
    """One checksum-correct packet, decoded (angles clockwise, as the X2 measures them)."""

    zero: bool  # CT bit0: the first packet of a revolution
    scan_hz: float  # (CT >> 1) / 10 on a zero packet: the previous revolution's rate; 0 = none
    start_deg: float  # FSA, uncorrected
    end_deg: float  # LSA, uncorrected
    raw: np.ndarray  # uint16 Si, LSN samples

    @property
    def distances_mm(self) -> np.ndarray:
        return self.raw.astype(np.float64) / 4.0

    def angles_deg(self) -> np.ndarray:
        """Corrected clockwise angle of each sample, degrees in [0, 360)."""
        return (sample_angles_deg(self.start_deg, self.end_deg, len(self.raw))
                + angle_correction_deg(self.distances_mm)) % 360.0


def angle_correction_deg(distance_mm: np.ndarray | float) -> np.ndarray:
    """The X2's triangulation correction in degrees; 0 where the distance is 0 (no return)."""
    d = np.asarray(distance_mm, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.degrees(np.arctan(21.8 * (155.3 - d) / (155.3 * d)))
    return np.where(d > 0, corr, 0.0)


def sample_angles_deg(start_deg: float, end_deg: float, n: int) -> np.ndarray:
    """Uncorrected angles of ``n`` samples, evenly from start to end going clockwise."""
    if n <= 1:
        return np.full(max(n, 0), start_deg, dtype=np.float64)
    diff = end_deg - start_deg
    if diff < 0:
        diff += 360.0
    return start_deg + diff * np.arange(n, dtype=np.float64) / (n - 1)


def checksum(packet: bytes | bytearray | memoryview) -> int:
    """XOR of the packet's 16-bit little-endian words, the CS word (bytes 8-9) left out."""
    words = np.frombuffer(bytes(packet[:8]) + bytes(packet[HEADER_BYTES:]), dtype="<u2")
    return int(np.bitwise_xor.reduce(words)) if len(words) else 0


def _angle_word(deg: float) -> int:
    q6 = int(round((deg % 360.0) * 64)) % (360 * 64)
    return (q6 << 1) | 1  # bit0: the check bit


def encode_packet(distances_mm: Sequence[float] | np.ndarray, start_deg: float, end_deg: float,
                  *, zero: bool = False, scan_hz: float = 0.0) -> bytes:
    """A checksum-correct X2 packet (for tests, and for the twin to emulate an X2 on a pty).

    ``distances_mm`` are quantised to the X2's quarter millimetres (0 = no return); angles are
    the *uncorrected* clockwise FSA/LSA, quantised to 1/64 degree.
    """
    d = np.asarray(distances_mm, dtype=np.float64).ravel()
    if not 1 <= len(d) <= 255:
        raise ValueError(f"an X2 packet holds 1..255 samples, got {len(d)}")
    raw = np.clip(np.round(d * 4.0), 0, 0xFFFF).astype("<u2")
    hz = int(round(scan_hz * 10))
    if not 0 <= hz <= 127:
        raise ValueError(f"scan_hz must be within 0..12.7, got {scan_hz}")
    ct = (hz << 1) | int(bool(zero))
    head = bytearray(HEADER + bytes([ct, len(d)]))
    head += _angle_word(start_deg).to_bytes(2, "little")
    head += _angle_word(end_deg).to_bytes(2, "little")
    head += b"\x00\x00"
    body = raw.tobytes()
    head[8:10] = checksum(head + body).to_bytes(2, "little")
    return bytes(head + body)


def encode_revolution(scan: LaserScan, *, samples: int | None = None,
                      samples_per_packet: int = 40, scan_hz: float = 7.0) -> list[bytes]:
    """The packets an X2 would send for one revolution that sees ``scan`` (CCW, sensor frame).

    Starts with a zero packet. Sample i is taken at the uncorrected clockwise angle
    ``360 * i / samples`` and measures along the *corrected* direction (found by fixed-point
    steps from a typical correction), so that a parser applying the correction recovers the scan. ``samples`` defaults to
    the X2's 3000 samples/s at ``scan_hz``.
    """
    n = samples or int(round(3000 / scan_hz))
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    beams = len(ranges)

    def lookup_mm(cw_deg: np.ndarray) -> np.ndarray:
        ccw = -np.radians(cw_deg)
        k = np.round((ccw - scan.angle_min) / scan.angle_increment).astype(np.int64) % beams
        return ranges[k] * 1000.0

    raw_deg = 360.0 * np.arange(n) / n
    d = lookup_mm(raw_deg + angle_correction_deg(1000.0))  # seed: a typical correction
    for _ in range(2):  # solve direction = raw + correction(range(direction))
        d = lookup_mm(raw_deg + angle_correction_deg(d))
    packets = [encode_packet(d[:1], raw_deg[0], raw_deg[0], zero=True, scan_hz=scan_hz)]
    for i in range(1, n, samples_per_packet):
        j = min(i + samples_per_packet, n)
        packets.append(encode_packet(d[i:j], raw_deg[i], raw_deg[j - 1]))
    return packets


@dataclass
class ParserStats:
    packets: int = 0  # checksum-correct packets decoded
    bad_checksum: int = 0  # headers whose packet failed the checksum
    garbage_bytes: int = 0  # bytes skipped while looking for a header
    malformed: int = 0  # headers with LSN = 0


class X2Parser:
    """Incremental: ``feed(bytes)`` returns the packets completed so far, in order. Pure."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = ParserStats()

    def feed(self, data: bytes | bytearray) -> list[X2Packet]:
        buf = self._buf
        buf += data
        out: list[X2Packet] = []
        pos = 0
        while True:
            i = buf.find(HEADER, pos)
            if i < 0:
                keep = 1 if len(buf) > pos and buf[-1] == HEADER[0] else 0  # half a header
                self.stats.garbage_bytes += len(buf) - pos - keep
                pos = len(buf) - keep
                break
            self.stats.garbage_bytes += i - pos
            pos = i
            if len(buf) - pos < HEADER_BYTES:
                break
            lsn = buf[pos + 3]
            if lsn == 0:
                self.stats.malformed += 1
                pos += 1
                continue
            end = pos + HEADER_BYTES + 2 * lsn
            if len(buf) < end:
                break
            packet = memoryview(buf)[pos:end]
            cs = int.from_bytes(packet[8:10], "little")
            if checksum(packet) != cs:
                packet.release()
                self.stats.bad_checksum += 1
                pos += 1  # resync: a real header may sit inside this false packet
                continue
            out.append(self._decode(packet, lsn))
            packet.release()
            self.stats.packets += 1
            pos = end
        del buf[:pos]
        return out

    @staticmethod
    def _decode(packet: memoryview, lsn: int) -> X2Packet:
        ct = packet[2]
        zero = bool(ct & 1)
        fsa = int.from_bytes(packet[4:6], "little")
        lsa = int.from_bytes(packet[6:8], "little")
        raw = np.frombuffer(bytes(packet[HEADER_BYTES:HEADER_BYTES + 2 * lsn]), dtype="<u2")
        return X2Packet(zero=zero, scan_hz=(ct >> 1) / 10.0 if zero else 0.0,
                        start_deg=(fsa >> 1) / 64.0, end_deg=(lsa >> 1) / 64.0, raw=raw)


def bin_scan(angles_cw_deg: np.ndarray, distances_mm: np.ndarray, beams: int, range_min_m: float,
             range_max_m: float) -> np.ndarray:
    """Samples (clockwise degrees, mm) -> float32 ranges of ``beams`` CCW beams from -pi.

    A beam takes the nearest valid sample within half a beam of it; 0.0 where there is none.
    """
    r = np.asarray(distances_mm, dtype=np.float64) / 1000.0
    valid = (r > 0) & (r >= range_min_m) & (r <= range_max_m)
    ccw = -np.radians(np.asarray(angles_cw_deg, dtype=np.float64))
    k = np.round((ccw + math.pi) / (2 * math.pi / beams)).astype(np.int64) % beams
    out = np.full(beams, np.inf)
    np.minimum.at(out, k[valid], r[valid])
    out[np.isinf(out)] = 0.0
    return out.astype(np.float32)


@dataclass
class AssemblerStats:
    scans: int = 0
    discarded_samples: int = 0  # before the first zero packet
    missed_zero: int = 0  # revolutions ended by the angle wrapping, not a zero packet
    scan_hz: float = 0.0  # the X2's own report, from the latest zero packet


@dataclass
class ScanAssembler:
    """Packets -> one ``LaserScan`` per revolution (see the module docstring)."""

    beams: int = 360
    range_min_m: float = RANGE_MIN_M
    range_max_m: float = RANGE_MAX_M
    stats: AssemblerStats = field(default_factory=AssemblerStats)

    def __post_init__(self) -> None:
        if self.beams < 1 or not 0 <= self.range_min_m < self.range_max_m:
            raise ValueError(f"need beams >= 1 and 0 <= range_min < range_max, got {self.beams}, "
                             f"{self.range_min_m}, {self.range_max_m}")
        self._angles: list[np.ndarray] = []
        self._dists: list[np.ndarray] = []
        self._started = False
        self._last_start = 0.0
        self._last_t = 0.0

    def add(self, packet: X2Packet, t: float) -> LaserScan | None:
        """Add a packet that arrived at ``t``; returns the revolution it completes, if any."""
        wrapped = (self._started and not packet.zero
                   and packet.start_deg < self._last_start - 180.0)
        scan = None
        if packet.zero or wrapped:
            if packet.zero and packet.scan_hz > 0:
                self.stats.scan_hz = packet.scan_hz
            if self._started and self._angles:
                scan = self._emit()
                self.stats.missed_zero += int(wrapped)
            self._started = True
            self._angles, self._dists = [], []
        if not self._started:
            self.stats.discarded_samples += len(packet.raw)
            return None
        self._angles.append(packet.angles_deg())
        self._dists.append(packet.distances_mm)
        self._last_start = packet.start_deg
        self._last_t = t
        return scan

    def _emit(self) -> LaserScan:
        ranges = bin_scan(np.concatenate(self._angles), np.concatenate(self._dists), self.beams,
                          self.range_min_m, self.range_max_m)
        self.stats.scans += 1
        return LaserScan(t=self._last_t, angle_min=-math.pi,
                         angle_increment=2 * math.pi / self.beams, range_min=self.range_min_m,
                         range_max=self.range_max_m, ranges=ranges)


class X2Lidar:
    """Reads an X2 on a background thread; ``read()`` returns the newest scan, never blocks.

    ``port`` is anything ``serial.serial_for_url`` opens: ``/dev/ttyUSB0``, a pty, ``loop://``
    (tests write packets into ``lidar.serial``), ``socket://host:port``.
    """

    def __init__(self, port: str, baudrate: int = BAUDRATE, *, beams: int = 360,
                 range_min_m: float = RANGE_MIN_M, range_max_m: float = RANGE_MAX_M,
                 clock: Callable[[], float] = time.monotonic) -> None:
        import serial

        self.port = port
        try:
            self.serial = serial.serial_for_url(port, baudrate=baudrate, timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LidarError(
                f"LiDAR port {port} could not be opened ({_reason(e)}): is the X2 plugged in "
                "(its USB adapter shows up as /dev/ttyUSB0; try ls /dev/ttyUSB*), is [lidar] "
                "source right, and may this user open it (group dialout)?") from None
        self.parser = X2Parser()
        self.assembler = ScanAssembler(beams, range_min_m, range_max_m)
        self._clock = clock
        self._latest: Latest[LaserScan] = Latest()
        self._stop = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"x2-{port}", daemon=True)
        self._thread.start()

    def read(self) -> LaserScan | None:
        """The newest complete revolution (None before the first); check its ``t``."""
        return self._latest.get()

    def wait(self, timeout: float, after: float | None = None) -> LaserScan | None:
        """Block up to ``timeout`` s for a scan stamped later than ``after`` (for start-up)."""
        return self._latest.wait(timeout, after, self._thread.is_alive)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> dict:
        p, a = self.parser.stats, self.assembler.stats
        return {"packets": p.packets, "bad_checksum": p.bad_checksum,
                "garbage_bytes": p.garbage_bytes, "malformed": p.malformed, "scans": a.scans,
                "missed_zero": a.missed_zero, "scan_hz": a.scan_hz, "error": self.error}

    def _run(self) -> None:
        ser = self.serial
        while not self._stop.is_set():
            try:
                data = ser.read(ser.in_waiting or 1)
            except Exception as e:  # unplugged: keep the last scan, which goes stale
                if not self._stop.is_set():
                    self.error = f"LiDAR {self.port} stopped: {_reason(e)}"
                break
            if not data:
                continue
            t = self._clock()
            for packet in self.parser.feed(data):
                scan = self.assembler.add(packet, t)
                if scan is not None:
                    self._latest.put(scan)
        self._latest.wake()

    def close(self) -> None:
        """Stop the reader and close the port (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        with contextlib.suppress(Exception):  # a port that vanished may fail to close
            self.serial.close()

    def __enter__(self) -> X2Lidar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_lidar(cfg: LidarConfig) -> X2Lidar:
    """An ``X2Lidar`` from a profile's ``[lidar]`` section (``onboard.profile.LidarConfig``)."""
    if cfg.source == "twin":
        raise ValueError('lidar.source is "twin": use the twin\'s LiDAR adapter, not the X2 driver')
    return X2Lidar(cfg.source, cfg.baudrate, beams=cfg.beams, range_min_m=cfg.range_min_m,
                   range_max_m=cfg.range_max_m)


def _reason(e: BaseException) -> str:
    text = getattr(e, "strerror", None) or str(e) or type(e).__name__
    return " ".join(str(text).split())
