"""Pure codec for the VESC CAN protocol (no I/O), from vedderb/bldc ``documentation/comm_can.md``,
``comm/comm_can.c`` and ``datatypes.h``.

Frames use 29-bit extended ids: ``id = (command << 8) | vesc_id`` (bits 28-16 unused); a VESC acts
on frames addressed to its id or to 255 (broadcast). Every field is big-endian. Simple commands
carry one int32 = value x scale. The steering servo has no simple command: it is the UART command
``COMM_SET_SERVO_POS`` (12 in ``datatypes.h`` COMM_PACKET_ID; older firmware had 11, before
COMM_SET_HANDBRAKE was inserted) wrapped in ``CAN_PACKET_PROCESS_SHORT_BUFFER`` as
``[sender_id, send_flag, COMM id, int16 pos x 1000]`` (send_flag 2: process, no reply).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

BROADCAST_ID = 255
ID_MASK = 0x1FFFFFFF


class CanPacket(IntEnum):
    """``CAN_PACKET_ID`` values used here (datatypes.h)."""

    SET_DUTY = 0
    SET_CURRENT = 1
    SET_CURRENT_BRAKE = 2
    SET_RPM = 3
    SET_POS = 4
    PROCESS_SHORT_BUFFER = 8
    STATUS = 9
    STATUS_2 = 14
    STATUS_3 = 15
    STATUS_4 = 16
    STATUS_5 = 27
    STATUS_6 = 58  # datatypes.h; comm_can.md's table says 28, which is POLL_TS5700N8501_STATUS


class Comm(IntEnum):
    """``COMM_PACKET_ID`` values used here (datatypes.h)."""

    SET_SERVO_POS = 12


SEND_PROCESS_NO_REPLY = 2
STATUS_PACKETS = frozenset({CanPacket.STATUS, CanPacket.STATUS_2, CanPacket.STATUS_3,
                            CanPacket.STATUS_4, CanPacket.STATUS_5, CanPacket.STATUS_6})

# simple command -> scale of its int32 (comm_can.c comm_can_set_*; SET_RPM is ERPM, scale 1)
SCALES = {CanPacket.SET_DUTY: 100000.0, CanPacket.SET_CURRENT: 1000.0,
          CanPacket.SET_CURRENT_BRAKE: 1000.0, CanPacket.SET_RPM: 1.0, CanPacket.SET_POS: 1e6}

_I32 = struct.Struct(">i")
_STATUS1 = struct.Struct(">ihh")
_STATUS4 = struct.Struct(">hhhh")
_STATUS5 = struct.Struct(">ihh")
_SERVO = struct.Struct(">BBBh")


class CodecError(ValueError):
    """A frame that is not a valid VESC frame of the kind it claims to be."""


@dataclass(frozen=True)
class Frame:
    """One extended CAN frame: what goes to ``can.Message(arbitration_id, data, extended)``."""

    arbitration_id: int
    data: bytes


@dataclass(frozen=True)
class MotorCommand:
    """A decoded simple command: ``packet`` and its value in physical units (duty, A, ERPM)."""

    packet: CanPacket
    value: float
    off_delay_s: float | None = None  # SET_CURRENT's optional 6-byte form


@dataclass(frozen=True)
class ServoCommand:
    position: float  # 0..1
    sender_id: int


@dataclass(frozen=True)
class Status1:
    erpm: float
    current_a: float
    duty: float


@dataclass(frozen=True)
class Status4:
    temp_fet_c: float
    temp_motor_c: float
    current_in_a: float
    pid_pos_deg: float


@dataclass(frozen=True)
class Status5:
    tachometer: int  # raw steps, 6 per electrical revolution
    v_in: float


def frame_id(packet: int, vesc_id: int) -> int:
    if not 0 <= vesc_id <= 255:
        raise ValueError(f"vesc_id must be 0..255, got {vesc_id}")
    return ((int(packet) & 0xFF) << 8) | vesc_id


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(packet, vesc_id) of an extended id; bits 28-16 are ignored like the firmware does."""
    return (arbitration_id >> 8) & 0xFF, arbitration_id & 0xFF


def _scaled(value: float, scale: float, lo: int, hi: int, what: str) -> int:
    raw = round(value * scale)
    if not lo <= raw <= hi:
        raise ValueError(f"{what} {value} out of range for its field")
    return raw


def encode_simple(packet: CanPacket, vesc_id: int, value: float) -> Frame:
    """SET_DUTY (-1..1), SET_CURRENT / SET_CURRENT_BRAKE (A), SET_RPM (ERPM), SET_POS (deg)."""
    scale = SCALES[CanPacket(packet)]
    raw = _scaled(value, scale, -(2**31), 2**31 - 1, CanPacket(packet).name)
    return Frame(frame_id(packet, vesc_id), _I32.pack(raw))


def set_duty(vesc_id: int, duty: float) -> Frame:
    return encode_simple(CanPacket.SET_DUTY, vesc_id, duty)


def set_current(vesc_id: int, current_a: float) -> Frame:
    return encode_simple(CanPacket.SET_CURRENT, vesc_id, current_a)


def set_current_brake(vesc_id: int, current_a: float) -> Frame:
    return encode_simple(CanPacket.SET_CURRENT_BRAKE, vesc_id, current_a)


def set_rpm(vesc_id: int, erpm: float) -> Frame:
    return encode_simple(CanPacket.SET_RPM, vesc_id, erpm)


def set_servo(vesc_id: int, position: float, sender_id: int = 254) -> Frame:
    """Servo position 0..1 as PROCESS_SHORT_BUFFER(COMM_SET_SERVO_POS), no reply requested."""
    if not 0.0 <= position <= 1.0:
        raise ValueError(f"servo position must be in [0, 1], got {position}")
    data = _SERVO.pack(sender_id, SEND_PROCESS_NO_REPLY, Comm.SET_SERVO_POS, round(position * 1000))
    return Frame(frame_id(CanPacket.PROCESS_SHORT_BUFFER, vesc_id), data)


def decode_command(arbitration_id: int, data: bytes) -> MotorCommand | ServoCommand:
    """Decode a frame sent *to* a VESC; CodecError for anything else or a wrong length."""
    packet, _ = split_id(arbitration_id)
    data = bytes(data)
    if packet in SCALES:
        p = CanPacket(packet)
        if len(data) == 6 and p is CanPacket.SET_CURRENT:
            (raw,) = _I32.unpack_from(data)
            (delay,) = struct.unpack_from(">h", data, 4)
            return MotorCommand(p, raw / SCALES[p], delay / 1e3)
        if len(data) != 4:
            raise CodecError(f"{p.name} needs 4 data bytes, got {len(data)}")
        return MotorCommand(p, _I32.unpack(data)[0] / SCALES[p])
    if packet == CanPacket.PROCESS_SHORT_BUFFER:
        if len(data) < 3:
            raise CodecError(f"PROCESS_SHORT_BUFFER needs >= 3 bytes, got {len(data)}")
        if data[2] != Comm.SET_SERVO_POS:
            raise CodecError(f"PROCESS_SHORT_BUFFER carries COMM id {data[2]}, not SET_SERVO_POS")
        if len(data) != _SERVO.size:
            raise CodecError(f"COMM_SET_SERVO_POS needs 5 bytes, got {len(data)}")
        sender, _flag, _comm, raw = _SERVO.unpack(data)
        return ServoCommand(raw / 1000.0, sender)
    raise CodecError(f"CAN packet {packet} is not a command this codec decodes")


def encode_status1(vesc_id: int, erpm: float, current_a: float, duty: float) -> Frame:
    data = _STATUS1.pack(_scaled(erpm, 1, -(2**31), 2**31 - 1, "erpm"),
                         _scaled(current_a, 10, -32768, 32767, "current"),
                         _scaled(duty, 1000, -32768, 32767, "duty"))
    return Frame(frame_id(CanPacket.STATUS, vesc_id), data)


def encode_status4(vesc_id: int, temp_fet_c: float, temp_motor_c: float, current_in_a: float,
                   pid_pos_deg: float) -> Frame:
    data = _STATUS4.pack(*(_scaled(v, s, -32768, 32767, n) for v, s, n in (
        (temp_fet_c, 10, "temp_fet"), (temp_motor_c, 10, "temp_motor"),
        (current_in_a, 10, "current_in"), (pid_pos_deg, 50, "pid_pos"))))
    return Frame(frame_id(CanPacket.STATUS_4, vesc_id), data)


def encode_status5(vesc_id: int, tachometer: int, v_in: float) -> Frame:
    """Tachometer int32, V_in int16 x10, then 2 reserved zero bytes (comm_can_send_status5)."""
    data = _STATUS5.pack(int(tachometer), _scaled(v_in, 10, -32768, 32767, "v_in"), 0)
    return Frame(frame_id(CanPacket.STATUS_5, vesc_id), data)


def decode_status(arbitration_id: int, data: bytes) -> Status1 | Status4 | Status5:
    packet, _ = split_id(arbitration_id)
    data = bytes(data)
    if packet == CanPacket.STATUS:
        if len(data) != 8:
            raise CodecError(f"STATUS needs 8 bytes, got {len(data)}")
        erpm, cur, duty = _STATUS1.unpack(data)
        return Status1(float(erpm), cur / 10.0, duty / 1000.0)
    if packet == CanPacket.STATUS_4:
        if len(data) != 8:
            raise CodecError(f"STATUS_4 needs 8 bytes, got {len(data)}")
        a, b, c, d = _STATUS4.unpack(data)
        return Status4(a / 10.0, b / 10.0, c / 10.0, d / 50.0)
    if packet == CanPacket.STATUS_5:
        if len(data) < 6:  # some firmware sends 6 bytes, current firmware 8 (2 reserved)
            raise CodecError(f"STATUS_5 needs 6 or 8 bytes, got {len(data)}")
        tach, vin = struct.unpack_from(">ih", data)
        return Status5(tach, vin / 10.0)
    raise CodecError(f"CAN packet {packet} is not STATUS, STATUS_4 or STATUS_5")


DBC_PATH = Path(__file__).with_name("vesc.dbc")


def load_dbc(vesc_id: int = 0):
    """The shipped DBC (written for VESC id 0) with every frame id moved to ``vesc_id``."""
    import cantools  # imported lazily: the codec itself needs only struct

    db = cantools.database.load_file(str(DBC_PATH))
    for msg in db.messages:
        msg.frame_id = frame_id(msg.frame_id >> 8, vesc_id)
    db.refresh()
    return db
