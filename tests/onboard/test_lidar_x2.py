"""The YDLIDAR X2 driver: packets, checksums, resync, angle correction, binning, loop://."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from onboard.profile.schema import LidarConfig
from onboard.sensors.lidar_x2 import (
    LidarError,
    ScanAssembler,
    X2Lidar,
    X2Parser,
    angle_correction_deg,
    bin_scan,
    checksum,
    encode_packet,
    encode_revolution,
    open_lidar,
)
from onboard.types import LaserScan

# The zero packet of the SDK protocol document, byte for byte.
DOC_ZERO = bytes([0xAA, 0x55, 0x01, 0x01, 0x53, 0xAE, 0x53, 0xAE, 0xAB, 0x54, 0x00, 0x00])


def doc_packet(distances_mm: list[int]) -> bytes:
    """The document's 40-sample example header (FSA 0x6FE5, LSA 0x79BD), checksum by hand."""
    samples = [int(d * 4) for d in distances_mm]
    words = [0x55AA, 0x6FE5, 0x79BD, (40 << 8) | 0x00, *samples]
    cs = 0
    for w in words:
        cs ^= w
    head = bytes([0xAA, 0x55, 0x00, 40, 0xE5, 0x6F, 0xBD, 0x79]) + cs.to_bytes(2, "little")
    return head + b"".join(s.to_bytes(2, "little") for s in samples)


# -- the parser -----------------------------------------------------------------------------

def test_document_zero_packet_parses_and_encodes_identically():
    parser = X2Parser()
    (pkt,) = parser.feed(DOC_ZERO)
    assert pkt.zero and len(pkt.raw) == 1 and pkt.raw[0] == 0
    assert pkt.start_deg == pytest.approx(348.640625)
    assert checksum(DOC_ZERO) == 0x54AB
    assert encode_packet([0.0], 348.640625, 348.640625, zero=True) == DOC_ZERO
    assert parser.stats.packets == 1 and parser.stats.bad_checksum == 0


def test_document_example_angles_and_correction():
    d = [1000] + [2000] * 38 + [8000]
    (pkt,) = X2Parser().feed(doc_packet(d))
    assert not pkt.zero
    assert pkt.start_deg == pytest.approx(223.78, abs=0.01)
    assert pkt.end_deg == pytest.approx(243.47, abs=0.01)
    np.testing.assert_allclose(pkt.distances_mm, d)
    angles = pkt.angles_deg()
    assert angles[0] == pytest.approx(217.0178, abs=0.01)  # the document's figures
    assert angles[-1] == pytest.approx(235.6326, abs=0.01)


def test_angle_correction_formula():
    np.testing.assert_allclose(angle_correction_deg([1000.0, 8000.0]), [-6.7622, -7.8374],
                               atol=1e-4)
    d = 155.3  # the correction vanishes at the baseline distance
    assert angle_correction_deg(d) == pytest.approx(0.0, abs=1e-12)
    assert angle_correction_deg(0.0) == 0.0  # no return: no correction
    assert angle_correction_deg(50.0) == pytest.approx(
        math.degrees(math.atan(21.8 * (155.3 - 50) / (155.3 * 50))))


def test_bad_checksum_is_rejected_and_counted():
    good = encode_packet([1000, 1100, 1200], 10.0, 12.0)
    bad = bytearray(good)
    bad[12] ^= 0x04  # one distance bit flipped
    parser = X2Parser()
    assert parser.feed(bytes(bad)) == []
    assert parser.stats.bad_checksum == 1 and parser.stats.packets == 0
    (pkt,) = parser.feed(good)  # and the stream recovers
    np.testing.assert_allclose(pkt.distances_mm, [1000, 1100, 1200])


def test_garbage_between_packets_is_skipped_and_counted():
    a = encode_packet([500, 600], 0.0, 1.0, zero=True, scan_hz=7.2)
    b = encode_packet([700, 800, 900], 2.0, 4.0)
    junk = bytes([0x00, 0xAA, 0x13, 0x55, 0xFF, 0xAA])  # includes lone header halves
    parser = X2Parser()
    pkts = parser.feed(junk + a + junk + b + junk)
    assert [len(p.raw) for p in pkts] == [2, 3]
    assert pkts[0].zero and pkts[0].scan_hz == pytest.approx(7.2)
    assert parser.stats.packets == 2
    assert parser.stats.garbage_bytes == 2 * len(junk) + len(junk) - 1  # last 0xAA kept


def test_power_on_messages_are_skipped():
    start_scan = bytes([0xA5, 0x5A, 0x05, 0x00, 0x00, 0x40, 0x81])
    device_info = bytes([0xA5, 0x5A, 0x14, 0x00, 0x00, 0x00, 0x04, 0x04, 0x01, 0x00, 0x03])
    device_info += bytes(range(16))  # model 4 (X2), firmware, hardware, serial number
    parser = X2Parser()
    (pkt,) = parser.feed(start_scan + device_info + DOC_ZERO)
    assert pkt.zero and parser.stats.garbage_bytes == len(start_scan) + len(device_info)


def test_false_header_inside_garbage_does_not_swallow_a_real_packet():
    real = encode_packet([1234.5, 2000], 90.0, 91.0)
    # A false header announcing 3 samples, whose "body" overlaps the real packet.
    false = bytes([0xAA, 0x55, 0x00, 0x03, 0x01, 0x00, 0x01, 0x00, 0x00, 0x00])
    parser = X2Parser()
    (pkt,) = parser.feed(false + real)
    np.testing.assert_allclose(pkt.distances_mm, [1234.5, 2000])
    assert parser.stats.bad_checksum == 1


def test_packets_split_across_reads_at_every_byte():
    stream = encode_packet([100, 200], 0.0, 1.0, zero=True) + encode_packet([300] * 40, 1.0, 30.0)
    parser = X2Parser()
    out = []
    for i in range(len(stream)):
        out += parser.feed(stream[i:i + 1])
    assert [len(p.raw) for p in out] == [2, 40]
    assert parser.stats.garbage_bytes == 0 and parser.stats.bad_checksum == 0


def test_zero_length_packet_is_malformed():
    parser = X2Parser()
    junk = bytes([0xAA, 0x55, 0x00, 0x00, 0, 0, 0, 0, 0, 0])
    (pkt,) = parser.feed(junk + DOC_ZERO)
    assert pkt.zero and parser.stats.malformed == 1


def test_encode_rejects_what_the_format_cannot_hold():
    with pytest.raises(ValueError, match="1..255 samples"):
        encode_packet([], 0, 0)
    with pytest.raises(ValueError, match="scan_hz"):
        encode_packet([1.0], 0, 0, scan_hz=20.0)


# -- binning and assembly -------------------------------------------------------------------

def test_clockwise_angles_become_ccw_bins_from_minus_pi():
    # X2 clockwise 90 deg = the sensor's right = CCW -90 deg = bin 90 of 360 (-pi + 90 deg).
    # X2 clockwise 270 deg = left = CCW +90 deg = bin 270; 0 deg = ahead = bin 180.
    ranges = bin_scan(np.array([90.0, 270.0, 0.0]), np.array([1000.0, 2000.0, 3000.0]), 360,
                      0.1, 8.0)
    assert ranges.dtype == np.float32 and ranges.shape == (360,)
    assert ranges[90] == pytest.approx(1.0) and ranges[270] == pytest.approx(2.0)
    assert ranges[180] == pytest.approx(3.0)
    assert np.count_nonzero(ranges) == 3


def test_invalid_short_and_far_samples_are_zero_and_bins_take_the_nearest():
    angles = np.array([10.0, 10.2, 20.0, 30.0, 40.0])
    d = np.array([2000.0, 1500.0, 0.0, 50.0, 9000.0])  # two in one bin, none, too near, too far
    ranges = bin_scan(angles, d, 360, 0.1, 8.0)
    assert ranges[170] == pytest.approx(1.5)  # -10 deg -> bin 170
    assert np.count_nonzero(ranges) == 1


def test_assembler_emits_one_scan_per_revolution_at_the_zero_packet():
    parser, asm = X2Parser(), ScanAssembler(beams=360)
    scans = []
    first = encode_packet([1000.0] * 10, 300.0, 310.0)  # before any zero packet: discarded
    rev = [encode_packet([0.0], 0.0, 0.0, zero=True, scan_hz=7.0)]
    rev += [encode_packet([2000.0] * 40, a, a + 39.0) for a in np.arange(1.0, 320.0, 40.0)]
    for t, pkt in enumerate(parser.feed(first + b"".join(rev) + b"".join(rev))):
        scan = asm.add(pkt, float(t))
        if scan is not None:
            scans.append(scan)
    assert len(scans) == 1  # the second revolution is complete only at the next zero packet
    scan = scans[0]
    assert isinstance(scan, LaserScan)
    assert scan.angle_min == pytest.approx(-math.pi)
    assert scan.angle_increment == pytest.approx(2 * math.pi / 360)
    assert (scan.range_min, scan.range_max) == (0.1, 8.0)
    assert scan.t == float(len(rev))  # the last packet of the revolution (index 1 + 8)
    valid = scan.ranges[scan.ranges > 0]
    np.testing.assert_allclose(valid, 2.0)
    assert len(valid) > 300
    assert asm.stats.discarded_samples == 10 and asm.stats.scan_hz == 7.0


def test_lost_zero_packet_still_ends_the_revolution_at_the_wrap():
    parser, asm = X2Parser(), ScanAssembler()
    pkts = [encode_packet([0.0], 0.0, 0.0, zero=True)]
    pkts += [encode_packet([1000.0] * 40, a, a + 39.0) for a in np.arange(1.0, 350.0, 40.0)]
    again = [encode_packet([1000.0] * 40, a, a + 39.0) for a in np.arange(1.0, 80.0, 40.0)]
    out = [asm.add(p, 0.0) for p in parser.feed(b"".join(pkts + again))]
    assert sum(s is not None for s in out) == 1 and asm.stats.missed_zero == 1


def test_encode_revolution_round_trips_a_scan_through_the_correction():
    beams = 360
    ranges = np.full(beams, 3.0, dtype=np.float32)
    ranges[260:281] = 1.0  # an object on the left, around +90 deg
    ranges[40:50] = 0.0  # no return
    truth = LaserScan(t=0.0, angle_min=-math.pi, angle_increment=2 * math.pi / beams,
                      range_min=0.1, range_max=8.0, ranges=ranges)
    stream = b"".join(encode_revolution(truth) + encode_revolution(truth))
    parser, asm = X2Parser(), ScanAssembler(beams=beams)
    scans = [s for p in parser.feed(stream) if (s := asm.add(p, 1.0)) is not None]
    assert len(scans) == 1
    got = scans[0].ranges
    assert got[270] == pytest.approx(1.0, abs=0.001)
    assert got[180] == pytest.approx(3.0, abs=0.001)
    assert np.all(got[42:48] == 0.0)
    far = np.r_[0:38, 52:258, 283:360]  # away from the edges, where bins may mix
    np.testing.assert_allclose(got[far], 3.0, atol=0.001)


# -- the serial reader ----------------------------------------------------------------------

def test_loop_url_end_to_end():
    beams = 180
    ranges = np.linspace(0.5, 6.0, beams).astype(np.float32)
    truth = LaserScan(t=0.0, angle_min=-math.pi, angle_increment=2 * math.pi / beams,
                      range_min=0.1, range_max=8.0, ranges=ranges)
    with X2Lidar("loop://", beams=beams) as lidar:
        assert lidar.read() is None
        before = time.monotonic()
        lidar.serial.write(b"\x00\x13" + b"".join(encode_revolution(truth, samples=600) * 2)
                           + encode_packet([0.0], 0.0, 0.0, zero=True))
        scan = lidar.wait(5.0)
        assert scan is not None
        deadline = time.monotonic() + 5.0
        while lidar.stats()["scans"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = lidar.stats()
        assert stats["scans"] == 2 and stats["bad_checksum"] == 0
        assert stats["garbage_bytes"] == 2 and stats["error"] is None
        scan = lidar.read()
        assert before <= scan.t <= time.monotonic()  # stamped on the monotonic clock
        assert scan.ranges.shape == (beams,) and scan.ranges.dtype == np.float32
        inner = np.r_[2:beams - 2]  # away from the 0.5/6.0 seam at -pi
        np.testing.assert_allclose(scan.ranges[inner], ranges[inner], atol=0.04)
        assert lidar.alive
    assert not lidar.alive


def test_absent_port_is_a_clear_lidar_error():
    with pytest.raises(LidarError) as e:
        X2Lidar("/dev/ttyUSB_unilcd_absent")
    msg = str(e.value)
    assert isinstance(e.value, OSError)
    assert "/dev/ttyUSB_unilcd_absent could not be opened" in msg and "plugged in" in msg
    assert "\n" not in msg


def test_open_lidar_from_profile_section():
    with pytest.raises(ValueError, match="twin"):
        open_lidar(LidarConfig(source="twin"))
    with pytest.raises(LidarError):
        open_lidar(LidarConfig(source="/dev/ttyUSB_unilcd_absent"))
    lidar = open_lidar(LidarConfig(source="loop://", beams=90))
    try:
        assert lidar.assembler.beams == 90 and lidar.assembler.range_min_m == 0.1
    finally:
        lidar.close()
