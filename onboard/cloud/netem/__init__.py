"""Network emulation for the twin: latency profiles, packet loss and bandwidth.

A profile is written as one string (a ``--latency`` flag, or the car profile's network entry)::

    KIND[:ARG,ARG,...]      positional numbers first, then key=value options

    none                         no delay
    const:0.05                   always 50 ms            (const:50ms is the same)
    uniform:0,0.2                uniform in [0, 0.2] s   (the official UniLCD code's U(0, 0.2))
    gaussian:0.5,0.1             the paper: mean 0.5 s, VARIANCE 0.1 s^2 (std 0.316 s)
    gaussian:mean=0.5,std=0.1    the same family by standard deviation instead
    pareto                       Pareto with the paper Gaussian's mean and variance (0.5 s, 0.1 s^2):
                                 shape 2.871, scale 0.326 s
    pareto:3,0.25                Pareto by shape and scale (scale = the minimum delay, in s)
    pareto:mean=0.5,shape=3      Pareto by mean and shape (also: mean=..,var=..)
    trace:rtt.txt                replay measured round-trip times, in order, wrapping around
    trace:rtt.txt,order=random   draw from them with the emulator's rng (an empirical law)

Options valid for every kind: ``loss=P`` (probability 0 <= P < 1 that the reply never comes),
``bw=RATE`` (bytes per second, suffix k/M/G for 1e3/1e6/1e9, or kbit/Mbit/Gbit for bits: a
request of B bytes takes an extra B / RATE seconds, so a raw image is slower than an embedding).
Example: ``gaussian:0.5,0.1,loss=0.02,bw=2M``.

Decisions, documented:
- The paper says "Gaussian with an average time of 0.5 s and variance of 0.1 s". Its second number
  is taken at its word, as a variance (s^2): ``gaussian:0.5,0.1`` has a standard deviation of
  sqrt(0.1) = 0.316 s. Use ``std=`` to give a standard deviation instead.
- A delay cannot be negative: Gaussian samples below ``min`` (default 0) are redrawn, i.e. the
  distribution is truncated, not clipped (no point mass at 0). For the paper's profile this makes
  the realised mean 0.538 s, not 0.5 s (``LatencyProfile.mean()`` gives it).
- The paper's Pareto variant gives no parameters; the default has the same mean and variance as
  its Gaussian, and a heavy tail (P(delay > x) = (scale / x) ** shape).
- Time values take an optional unit suffix, ``s`` or ``ms`` (``const:50ms``); a variance is
  always in s^2. A trace file holds one round-trip time per line: seconds by default, or with an
  ``ms``/``s`` suffix per line, or all lines in ms with ``trace:FILE,unit=ms``; a line reading
  ``lost`` is a lost reply; blank lines and ``#`` comments are skipped.

Modules: ``distributions`` (the delay families), ``spec`` (this grammar, trace files, the
``LatencyProfile``), ``emulator`` (a profile with its own seeded Generator). One emulator serves
both clocks:
- simulated time (the twin's lockstep clock): ``onboard.cloud.link.EmulatedCloud`` delays the
  in-process cloud head's reply in the caller's clock; the same Generator state gives the same
  delays (trace profiles also advance their own cursor);
- real time: ``onboard.cloud.client.CloudClient(..., emulate=NetworkEmulator(...))`` holds each
  real reply back by a sampled delay on top of its real round trip (or drops it), on the wall
  clock (the car profile's ``cloud.latency``).
"""

from onboard.cloud.netem.distributions import (
    Constant,
    Distribution,
    Gaussian,
    Pareto,
    Trace,
    Uniform,
)
from onboard.cloud.netem.emulator import NetworkEmulator
from onboard.cloud.netem.spec import (
    PAPER_MEAN_S,
    PAPER_VARIANCE_S2,
    SYNTAX,
    LatencyProfile,
    LatencySpecError,
    load_trace,
    parse_latency,
)

__all__ = ["PAPER_MEAN_S", "PAPER_VARIANCE_S2", "SYNTAX", "Constant", "Distribution", "Gaussian",
           "LatencyProfile", "LatencySpecError", "NetworkEmulator", "Pareto", "Trace", "Uniform",
           "load_trace", "parse_latency"]
