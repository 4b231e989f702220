"""Install the deadman script (deadman.lua) on an ArduPilot Rover autopilot over MAVLink.

The script stops the car when the companion's heartbeat has been silent for ``silence_ms``,
whatever happened to the companion's process (SIGKILL, a crash, a power cut). Installing it:
upload with MAVFTP into the autopilot's scripts folder (``APM/scripts`` on a flight controller's
SD card, ``scripts`` in SITL's run folder), read it back byte for byte, make sure SCR_ENABLE is 1,
restart the scripting engine (or reboot when SCR_ENABLE had to be turned on), and wait for the
script to say it is watching. Every step that fails says which, in one line.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from importlib import resources

from pymavlink import mavutil
from pymavlink.mavftp import MAVFTP, FtpError

from firmware_bridge.errors import BridgeError, SilentVehicleError
from firmware_bridge.mavlink_backend import check_url

mavlink = mavutil.mavlink
REMOTE_NAME = "unilcd_deadman.lua"
SCRIPT_CONSTANTS = ("SILENCE_MS", "STOP_MPS", "BRAKE_MAX_MS")
SCRIPTING_CMD_STOP_AND_RESTART = 3  # MAV_CMD_SCRIPTING param1


class DeadmanError(BridgeError):
    """The deadman script could not be installed or did not start; the message says where."""


@dataclass(frozen=True)
class DeadmanSettings:
    silence_ms: int = 500
    stop_mps: float = 0.2
    brake_max_ms: int = 3000

    def __post_init__(self) -> None:
        if not 100 <= self.silence_ms <= 5000:
            raise DeadmanError(f"--silence-ms {self.silence_ms}: use 100..5000 ms")
        if self.stop_mps <= 0 or self.brake_max_ms <= 0:
            raise DeadmanError("stop speed and brake time must be positive")


def render_script(settings: DeadmanSettings) -> str:
    """deadman.lua with its constants set; fails loudly if the template lost one of them."""
    text = resources.files("firmware_bridge").joinpath("deadman.lua").read_text()
    values = {"SILENCE_MS": str(settings.silence_ms), "STOP_MPS": f"{settings.stop_mps:g}",
              "BRAKE_MAX_MS": str(settings.brake_max_ms)}
    for name, value in values.items():
        text, n = re.subn(rf"^local {name} = [0-9.]+$", f"local {name} = {value}", text,
                          count=1, flags=re.M)
        if n != 1:
            raise DeadmanError(f"deadman.lua has no 'local {name} = ...' line to set")
    return text


def _param_reply(conn, name: str, send, timeout: float = 3.0) -> float | None:
    """Send a parameter request and wait for that name's PARAM_VALUE (None: none came)."""
    send()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m is not None and str(m.param_id).rstrip("\x00") == name:
            return float(m.param_value)
    return None


def _param(conn, name: str) -> float | None:
    return _param_reply(conn, name, lambda: conn.mav.param_request_read_send(
        conn.target_system, conn.target_component, name.encode(), -1))


def _set_param(conn, name: str, value: float) -> float | None:
    return _param_reply(conn, name, lambda: conn.mav.param_set_send(
        conn.target_system, conn.target_component, name.encode(), float(value),
        mavlink.MAV_PARAM_TYPE_REAL32))


def _command(conn, command: int, *params: float, timeout: float = 3.0) -> int | None:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(conn.target_system, conn.target_component, command, 0, *p)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return int(m.result)
    return None


def remote_dir(conn, choice: str) -> str:
    """``auto``: SITL keeps its scripts in ./scripts (it has SIM_* parameters), a flight
    controller in APM/scripts on its SD card."""
    if choice != "auto":
        return choice.rstrip("/")
    return "scripts" if _param(conn, "SIM_SPEEDUP") is not None else "APM/scripts"


def _upload(conn, text: str, path: str) -> None:
    import io

    ftp = MAVFTP(conn, conn.target_system, conn.target_component)
    folder = path.rsplit("/", 1)[0]
    ftp.cmd_mkdir([folder])  # exists already: a NACK we can ignore
    ret = ftp.cmd_put([REMOTE_NAME, path], fh=io.BytesIO(text.encode()))
    if ret.error_code == FtpError.Success:
        ret = ftp.process_ftp_reply("CreateFile", timeout=20)
    if ret.error_code != FtpError.Success:
        raise DeadmanError(f"MAVFTP upload to {path} failed: {ret.error_code.name} "
                           "(is there an SD card, and is MAVFTP enabled on this link?)")
    back = ftp.read(path, len(text.encode()))
    if back != text.encode():
        raise DeadmanError(f"MAVFTP read-back of {path} differs from what was sent")


def _wait_running(conn, silence_ms: int, timeout: float) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type=["STATUSTEXT", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.2)
        if m is None:
            continue
        if m.get_type() == "NAMED_VALUE_FLOAT" and str(m.name).rstrip("\x00") == "DEADMAN":
            return "running"
        text = str(m.text).rstrip("\x00")
        if text.startswith("deadman: watching"):
            if f"silence {silence_ms} ms" not in text:
                raise DeadmanError(f"an old deadman script is running: {text!r}")
            return "running"
        if text.startswith("Lua:") and "deadman" in text:
            raise DeadmanError(f"the autopilot's Lua engine rejected the script: {text}")
    raise DeadmanError(f"the deadman script did not report within {timeout:g} s: is Lua "
                       "scripting compiled into this firmware (SCR_ENABLE exists)?")


def install(url: str, settings: DeadmanSettings, folder: str = "auto", reboot: bool = True,
            source_system: int = 255, timeout: float = 20.0) -> dict:
    """Upload, verify, enable and start the deadman; returns what was done."""
    check_url(url)
    conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=191,
                                      dialect="ardupilotmega")
    try:
        hb = conn.wait_heartbeat(timeout=10)
        if hb is None:
            raise SilentVehicleError(f"no HEARTBEAT from a vehicle on {url} within 10 s")
        text = render_script(settings)
        path = f"{remote_dir(conn, folder)}/{REMOTE_NAME}"
        _upload(conn, text, path)
        enabled = _param(conn, "SCR_ENABLE")
        if enabled is None:
            raise DeadmanError("the vehicle has no SCR_ENABLE: this firmware has no Lua scripting")
        rebooted = False
        if enabled != 1:
            if _set_param(conn, "SCR_ENABLE", 1) != 1:
                raise DeadmanError("the vehicle did not confirm SCR_ENABLE=1")
            if not reboot:
                return {"installed": path, "silence_ms": settings.silence_ms, "running": False,
                        "note": "SCR_ENABLE set to 1: reboot the autopilot to start scripting"}
            _command(conn, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
            rebooted = True
            conn.close()
            time.sleep(3.0)
            conn = mavutil.mavlink_connection(url, source_system=source_system,
                                              source_component=191, dialect="ardupilotmega")
            if conn.wait_heartbeat(timeout=60) is None:
                raise DeadmanError(f"the vehicle did not come back on {url} after the reboot")
        else:
            r = _command(conn, mavlink.MAV_CMD_SCRIPTING, SCRIPTING_CMD_STOP_AND_RESTART)
            if r != mavlink.MAV_RESULT_ACCEPTED:
                raise DeadmanError(f"MAV_CMD_SCRIPTING restart was not accepted (result {r})")
        state = _wait_running(conn, settings.silence_ms, timeout)
        return {"installed": path, "silence_ms": settings.silence_ms, "running": state == "running",
                "rebooted": rebooted}
    finally:
        conn.close()
