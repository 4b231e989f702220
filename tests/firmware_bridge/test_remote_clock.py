"""The autopilot's clock on the host's (firmware_bridge.schedule.RemoteClock), over random
links: latency with jitter and stalls that deliver a backlog at one instant, a peer clock that
drifts or runs slow, reboots. Stamped on arrival, a burst squeezes 20 ms samples into one
instant and a rate fitted to them comes out steep; the peer's stamps keep the spacing."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.mavlink_backend import MavlinkLink
from firmware_bridge.schedule import RemoteClock

PERIOD, LATENCY = 0.02, 0.004  # s: a 50 Hz stream, the link's best latency


def link_walk(seed: int, n: int = 3000, rate: float = 1.0, boot: float = 37.0):
    """(remote stamp, host send time, arrival) for a stream whose samples queue behind stalls:
    jitter on most, and now and then a stall that releases its backlog at once. ``rate`` is
    the peer clock's speed against the host's."""
    rng = np.random.default_rng(seed)
    free_at = 0.0  # when the link delivers again
    for k in range(n):
        sent = 100.0 + k * PERIOD
        if rng.random() < 0.01:
            free_at = sent + rng.uniform(0.05, 0.5)  # a stall: everything waits for it
        jitter = 0.0 if rng.random() < 0.3 else rng.exponential(0.003)
        arrival = max(sent + LATENCY + jitter, free_at)
        yield boot + (sent - 100.0) * rate, sent, arrival


@pytest.mark.parametrize("seed", range(12))
def test_stamps_keep_the_peers_spacing_through_stalls(seed):
    clock, last, bunched = RemoteClock(), -np.inf, 0
    for i, (remote, sent, arrival) in enumerate(link_walk(seed)):
        t = clock.stamp(remote, arrival)
        assert t <= arrival + 1e-12  # never later than it arrived
        assert t >= last  # never backwards
        last = t
        if i > 50:  # a fastest message has been seen: the sample time, off by the best latency
            assert t - sent == pytest.approx(LATENCY, abs=1e-9)
        bunched += arrival - sent > LATENCY + 0.05
    assert bunched > 20  # the walk did hold messages back
    assert clock.resyncs == 0


@pytest.mark.parametrize("rate", [0.9, 0.9999, 1.0001, 1.1])
def test_a_peer_clock_that_drifts_or_runs_slow_is_followed(rate):
    """A crystal 100 ppm off, or SITL at 90 % or 110 % of real time: the error stays within
    what the window lets the peer drift, and no stamp is later than its arrival."""
    clock = RemoteClock(window_s=2.0)
    for i, (remote, sent, arrival) in enumerate(link_walk(3, rate=rate)):
        t = clock.stamp(remote, arrival)
        assert t <= arrival + 1e-12
        if i > 150:
            assert abs(t - sent - LATENCY) <= abs(1.0 - rate) * 2.0 * 1.2 + 0.5 * PERIOD


def test_a_reboot_or_wrap_starts_afresh():
    clock = RemoteClock()
    for k in range(100):
        clock.stamp(3600.0 + k * PERIOD, 10.0 + k * PERIOD + LATENCY)
    t = clock.stamp(0.5, 12.1)  # time_boot_ms back near zero
    assert clock.resyncs == 1 and t == pytest.approx(12.1)
    assert clock.stamp(0.52, 12.1 + PERIOD) == pytest.approx(12.1 + PERIOD)
    clock.stamp(0.53, 12.2)  # a little jitter backwards in the peer's time is not a reboot
    assert clock.resyncs == 1


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def telemetry(kind: str, ms: int, x: float = 0.0, vx: float = 0.0):
    """A real ATTITUDE or LOCAL_POSITION_NED message: encoded by pymavlink, parsed back."""
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = (sender.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) if kind == "ATTITUDE" else
           sender.local_position_ned_encode(ms, x, 0.0, 0.0, vx, 0.0, 0.0))
    return mavlink.MAVLink(None).parse_buffer(bytearray(msg.pack(sender)))[0]


def test_the_links_poses_carry_the_autopilots_sample_times():
    """Five poses 20 ms apart read from the socket in one burst, after a 100 ms stall: their
    stamps are 20 ms apart, the last one 4 ms (the best latency) before it arrived."""
    clock = Clock()
    link = MavlinkLink(clock=clock)
    link._handle(telemetry("ATTITUDE", 1000))
    for k in range(10):  # on time
        clock.t = 100.0 + k * PERIOD + LATENCY
        link._handle(telemetry("LOCAL_POSITION_NED", 1000 + 20 * k, x=0.02 * k, vx=1.0))
    clock.t = 100.0 + 14 * PERIOD + LATENCY + 0.1
    stamps = []
    for k in range(10, 15):
        link._handle(telemetry("LOCAL_POSITION_NED", 1000 + 20 * k, x=0.02 * k, vx=1.0))
        stamps.append(link.state().pose.t)
    assert np.diff(stamps) == pytest.approx([PERIOD] * 4, abs=1e-9)
    assert stamps[-1] == pytest.approx(100.0 + 14 * PERIOD + LATENCY, abs=1e-9)
    assert link.state().speed_t == stamps[-1]


def test_the_vescs_speed_carries_the_frames_receive_stamps():
    """SocketCAN stamps each frame as the kernel received it (wall-clock seconds): five STATUS
    frames 20 ms apart handled in one burst after a stall keep that spacing on the link's
    clock."""
    import can

    from firmware_bridge import vesc_codec as codec
    from firmware_bridge.can_backend import VescCanLink

    clock = Clock()
    link = VescCanLink(clock=clock)
    wall0 = 1.7e9

    def frame(k: int):
        f = codec.encode_status1(link.cfg.vesc_id, erpm=1000.0 + k, current_a=0.0, duty=0.1)
        return can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True,
                           timestamp=wall0 + k * PERIOD)

    for k in range(10):
        clock.t = 100.0 + k * PERIOD + LATENCY
        link._on_frame(frame(k))
    clock.t = 100.0 + 14 * PERIOD + LATENCY + 0.1
    stamps = []
    for k in range(10, 15):
        link._on_frame(frame(k))
        stamps.append(link.state().speed_t)
    assert np.diff(stamps) == pytest.approx([PERIOD] * 4, abs=1e-6)
    assert stamps[-1] == pytest.approx(100.0 + 14 * PERIOD + LATENCY, abs=1e-6)
