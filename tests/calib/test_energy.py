"""calib energy: power meters read the rails right, and phases of known power give the
expected joules."""

from __future__ import annotations

import stat
import sys
from pathlib import Path

import pytest

from calib.common import CalibError
from calib.energy import REFERENCE_BYTES, constants, run_phase
from calib.power import (
    Ina3221Meter,
    Integrator,
    TegrastatsMeter,
    find_ina3221_rails,
    open_meter,
    parse_tegrastats,
)
from onboard.profile import load_profile
from tests.calib.conftest import one_line_error, run_cli, within

ORIN = ("RAM 2206/7620MB (lfb 1x4MB) SWAP 0/3810MB (cached 0MB) CPU [1%@729,0%@729] "
        "EMC_FREQ 0% GR3D_FREQ 0% cpu@47.5C VDD_IN 5035mW/5035mW VDD_CPU_GPU_CV 763mW/763mW "
        "VDD_SOC 1406mW/1406mW")
NANO = ("RAM 1830/3964MB (lfb 97x4MB) IRAM 0/252kB(lfb 252kB) CPU [9%@102,6%@102] "
        "EMC_FREQ 3%@1600 GR3D_FREQ 0%@76 APE 25 PLL@27C POM_5V_IN 2335/2335 "
        "POM_5V_GPU 0/0 POM_5V_CPU 419/419")


def fake_hwmon(root: Path, rails: dict[str, tuple[int, int]]) -> Path:
    """A Jetson's INA3221 under ``root``: rail -> (bus mV, mA), as the hwmon driver has it."""
    d = root / "bus/i2c/drivers/ina3221/1-0040/hwmon/hwmon3"
    d.mkdir(parents=True)
    (d / "name").write_text("ina3221\n")
    for n, (name, (mv, ma)) in enumerate(rails.items(), 1):
        (d / f"in{n}_label").write_text(f"{name}\n")
        (d / f"in{n}_input").write_text(f"{mv}\n")
        (d / f"curr{n}_input").write_text(f"{ma}\n")
    return d


def set_current(d: Path, channel: int, ma: int) -> None:
    tmp = d / f".curr{channel}"
    tmp.write_text(f"{ma}\n")
    tmp.replace(d / f"curr{channel}_input")


def test_rails_are_found_and_the_input_rail_is_chosen(tmp_path):
    fake_hwmon(tmp_path, {"VDD_IN": (5000, 1000), "VDD_CPU_GPU_CV": (5000, 200),
                          "VDD_SOC": (5000, 300)})
    rails = find_ina3221_rails(tmp_path)
    assert sorted(rails) == ["VDD_CPU_GPU_CV", "VDD_IN", "VDD_SOC"]
    assert Ina3221Meter(tmp_path).watts() == pytest.approx(5.0)  # VDD_IN holds the others
    both = Ina3221Meter(tmp_path, ["VDD_CPU_GPU_CV", "VDD_SOC"])
    assert both.watts() == pytest.approx(2.5)
    with pytest.raises(CalibError, match="no rail VDD_GPU"):
        Ina3221Meter(tmp_path, ["VDD_GPU"])
    with pytest.raises(CalibError, match="no INA3221 rails"):
        Ina3221Meter(tmp_path / "elsewhere")


def test_legacy_iio_rails(tmp_path):
    d = tmp_path / "bus/i2c/drivers/ina3221x/6-0040/iio:device0"
    d.mkdir(parents=True)
    for n, (name, mw) in enumerate((("POM_5V_IN", 2335), ("POM_5V_GPU", 0),
                                    ("POM_5V_CPU", 419))):
        (d / f"rail_name_{n}").write_text(name)
        (d / f"in_power{n}_input").write_text(str(mw))
    assert Ina3221Meter(tmp_path).watts() == pytest.approx(2.335)


def test_tegrastats_lines_and_program(tmp_path):
    assert parse_tegrastats(ORIN) == {"VDD_IN": 5.035, "VDD_CPU_GPU_CV": 0.763,
                                      "VDD_SOC": 1.406}
    assert parse_tegrastats(NANO) == {"POM_5V_IN": 2.335, "POM_5V_GPU": 0.0,
                                      "POM_5V_CPU": 0.419}
    prog = tmp_path / "tegrastats"
    prog.write_text(f"#!{sys.executable}\nimport sys, time\n"
                    f"while True:\n    print({ORIN!r}, flush=True)\n    time.sleep(0.05)\n")
    prog.chmod(prog.stat().st_mode | stat.S_IEXEC)
    meter = TegrastatsMeter(str(prog))
    try:
        assert meter.watts() == pytest.approx(5.035) and "VDD_IN" in meter.description
    finally:
        meter.close()
    assert "not found" in str(pytest.raises(CalibError, TegrastatsMeter,
                                            str(tmp_path / "none")).value)


class SampledTime:
    """A fake clock whose sleeps advance it in steps of the integrator's period, sampling the
    meter at each: a sampler that never falls behind, whatever the machine's load."""

    def __init__(self, period: float) -> None:
        self.t, self.period = 0.0, period
        self.integrator: Integrator | None = None

    def clock(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        end = self.t + seconds
        while self.t < end:
            self.t = min(self.t + self.period, end)
            self.integrator.sample()


def test_phases_of_known_power_give_the_expected_joules(tmp_path):
    """idle 5 W; local inferences at 8 W; FP16 requests at 7 W, FP32 at 7.5 W (the radio
    sending twice the bytes): each workload switches the fake rail when it starts."""
    d = fake_hwmon(tmp_path, {"VDD_IN": (5000, 1000)})
    time_ = SampledTime(period=0.002)
    integ = time_.integrator = Integrator(Ina3221Meter(tmp_path), clock=time_.clock)
    integ.sample()

    def workload(ma: int, seconds: float, nbytes: float):
        def work():
            set_current(d, 1, ma)
            time_.sleep(seconds)
            return nbytes
        return work

    def phase(name, work):
        return run_phase(name, work, 0.3, integ, sleep=time_.sleep)

    idle = phase("idle", None)
    local = phase("local", workload(1600, 0.004, 0.0))
    c16 = phase("cloud_fp16", workload(1400, 0.010, 1200.0))
    c32 = phase("cloud_fp32", workload(1500, 0.010, 2400.0))
    assert idle.mean_W == pytest.approx(5.0, rel=1e-6)
    assert within(local.mean_W, 8.0, 0.02) and within(c16.mean_W, 7.0, 0.02)
    values, notes = constants(idle, local, c16, c32, per_byte_measurable=True)
    assert values["idle_W"] == pytest.approx(5.0)
    assert within(values["local_J"], 8.0 * local.per_op_s, 0.02)
    # a request's energy, without its wait (booked by the agent as idle power x wait)
    e16 = 7.0 * c16.per_op_s - 5.0 * (c16.per_op_s - c16.cpu_s / c16.count)
    e32 = 7.5 * c32.per_op_s - 5.0 * (c32.per_op_s - c32.cpu_s / c32.count)
    per_byte = (e32 - e16) / 1200.0
    assert within(values["per_byte_J"], per_byte, 0.10)
    assert within(values["cloud_J"], e16 - per_byte * (1200 - REFERENCE_BYTES), 0.05)
    assert values["per_byte_J"] > 0 and not notes
    # a constant source cannot see the radio: the per-byte term is not claimed
    flat, notes = constants(idle, local, c16, c32, per_byte_measurable=False)
    assert "per_byte_J" not in flat and any("per_byte_J not measured" in n for n in notes)


def test_energy_command_writes_the_section(tmp_path, can_profile, cloud_server, capsys):
    fake_hwmon(tmp_path / "sys", {"VDD_IN": (5000, 1200), "VDD_SOC": (5000, 300)})
    before = can_profile.read_text()
    code, out, _ = run_cli(capsys, "energy", "--profile", can_profile, "--power-source",
                           "ina3221", "--sysfs", tmp_path / "sys", "--seconds", 0.3,
                           "--address", cloud_server, "--json")
    assert code == 0
    ph = out["phases"]
    assert out["idle_W"] == pytest.approx(6.0) and out["power_source"] == "ina3221 VDD_IN"
    assert ph["local"]["count"] > 10 and ph["cloud_fp16"]["count"] > 5
    assert out["local_J"] == pytest.approx(6.0 * ph["local"]["per_op_s"], rel=1e-3)
    assert ph["cloud_fp32"]["bytes_per_op"] > ph["cloud_fp16"]["bytes_per_op"] > REFERENCE_BYTES
    e = load_profile(can_profile).energy
    assert e.local_J == pytest.approx(out["local_J"]) and e.cloud_J == pytest.approx(
        out["cloud_J"])
    if "idle_W" in type(e).model_fields:  # the schema's energy.idle_W
        assert e.idle_W == pytest.approx(6.0)
    # only [energy] changed
    assert before.split("\n[energy]\n")[0] == can_profile.read_text().split("\n[energy]\n")[0]


def test_energy_user_errors(tmp_path, can_profile, capsys):
    assert "needs --watts" in one_line_error(capsys, "energy", "--profile", can_profile,
                                             "--power-source", "constant", "--seconds", 1)
    assert "no INA3221 rails" in one_line_error(capsys, "energy", "--profile", can_profile,
                                                "--sysfs", tmp_path, "--seconds", 1)
    assert "does not answer" in one_line_error(capsys, "energy", "--profile", can_profile,
                                               "--power-source", "constant", "--watts", 10,
                                               "--seconds", 0.1, "--address", "127.0.0.1:9",
                                               "--timeout-ms", 100)
    with pytest.raises(CalibError, match="for --power-source constant"):
        open_meter("ina3221", watts=5.0)


def test_constant_source_skipping_the_cloud(can_profile, capsys):
    code, out, err = run_cli(capsys, "energy", "--profile", can_profile, "--power-source",
                             "constant", "--watts", 10, "--seconds", 0.2, "--skip-cloud",
                             "--progress", "--json")
    assert code == 0
    assert "energy: idle" in err and "energy: local" in err  # the progress display
    assert out["idle_W"] == 10.0 and "cloud_J" not in out
    assert out["local_J"] == pytest.approx(10.0 * out["phases"]["local"]["per_op_s"], rel=1e-3)
    assert load_profile(can_profile).energy.cloud_J == 1.5  # not measured: left as it was
