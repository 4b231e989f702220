"""The car profile: one TOML file per car, typed (pydantic v2) and validated when it is loaded.

Everything the agent needs to know about one car lives in ``car.toml``: the vehicle link and the
bridge's limits, the camera and LiDAR ports and calibration, the cloud address and credentials,
the network and energy profile, the model bundle, the router and the control rate, the safety
supervisor and telemetry. ``python -m onboard init DIR`` writes a commented one; ``calib`` fills
the calibration in; ``python -m onboard drive --profile DIR/car.toml`` uses it.

Decisions, documented:
- Plain data, never executed: TOML parsed by ``tomllib``, every section a frozen pydantic model
  with ``extra="forbid"``, so a misspelt key is an error instead of a silently ignored setting.
- A bad profile fails at load with one line per problem, naming the file, the field path, the
  value and what is accepted (``ProfileError``, a ``ValueError``: the CLI prints it, exit 2).
- The bridge's own models (``firmware_bridge.config``) are embedded, not redefined: ``[vehicle]``
  *is* a ``BridgeConfig`` whose ``link`` is spelt ``backend`` plus one ``url`` for the car, and
  ``Profile.vehicle.bridge_config()`` hands the bridge exactly what it validates itself.
- Relative paths resolve against the profile file's folder (against the working directory for a
  profile built in code), so a car folder can be moved as a whole.
- Field defaults describe a real car (camera ``0``, LiDAR ``/dev/ttyUSB0``, odometry from the
  vehicle); ``twin_profile()`` switches every source to the twin.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from firmware_bridge.config import BridgeConfig, MavlinkConfig, VescConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

PROFILE_NAME = "car.toml"
PACKAGE_ROOT = Path(__file__).resolve().parent.parent
SHIPPED_BUNDLE = PACKAGE_ROOT / "models" / "default"
BACKENDS = ("mavlink", "can")
CAR_URLS = {"mavlink": "/dev/ttyACM0,115200", "can": "can:socketcan:can0"}
TWIN_URLS = {"mavlink": MavlinkConfig().url, "can": VescConfig().url}
TWIN = "twin"

_MAVLINK_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):[^:\s]+:\d{1,5}$|^(/dev/\S+|COM\d+)(,\d+)?$")
_CAN_URL = re.compile(r"^(can:)?[A-Za-z0-9_]+:[^\s?]+(\?\S*)?$")
_ADDRESS = re.compile(r"^([^\s:/]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})$")


class ProfileError(ValueError):
    """A profile that cannot be used; ``str()`` is one line per problem, ``problems`` lists them."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = problems or [message]


# -- path handling --------------------------------------------------------------------------

def _base_dir(info: ValidationInfo) -> Path:
    base = (info.context or {}).get("base_dir")
    return Path(base) if base is not None else Path.cwd()


def _absolute(path: str | Path, base: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(os.path.normpath(base / p))


def _resolve_path(value: Path, info: ValidationInfo) -> Path:
    return _absolute(value, _base_dir(info))


ProfilePath = Annotated[Path, AfterValidator(_resolve_path)]
"""A path in the profile: relative ones resolve against the profile file's folder."""


def _int_to_str(value: Any) -> Any:
    """``source = 0`` (a TOML integer) means the device index "0"."""
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


SourceStr = Annotated[str, BeforeValidator(_int_to_str)]


def camera_source_kind(source: str) -> str:
    """What a camera source string names: twin, device, pipeline, url or file."""
    s = source.strip()
    if s == TWIN:
        return "twin"
    if s.isdigit():
        return "device"
    if "!" in s:
        return "pipeline"
    if "://" in s:
        return "url"
    return "file"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# -- sections -------------------------------------------------------------------------------

class VehicleConfig(BridgeConfig):
    """The bridge's own settings plus which backend and which one URL this car uses."""

    link: Literal["mavlink", "can"] = Field(
        "mavlink", alias="backend",
        description='vehicle link: "mavlink" (ArduPilot Rover autopilot) or "can" (VESC)')
    url: str = Field(
        CAR_URLS["mavlink"],
        description="link URL: /dev/ttyACM0,115200 or udpout:HOST:PORT (mavlink); "
                    "can:socketcan:can0 (can)")

    @model_validator(mode="before")
    @classmethod
    def _default_url(cls, data: Any) -> Any:
        if isinstance(data, dict) and "url" not in data:
            backend = data.get("backend", "mavlink")
            if backend in CAR_URLS:
                data = {**data, "url": CAR_URLS[backend]}
        return data

    @model_validator(mode="after")
    def _one_url(self) -> VehicleConfig:
        for name in ("mavlink", "vesc"):
            if "url" in getattr(self, name).model_fields_set:
                raise ValueError(f"vehicle.{name}.url is not used: give the link URL as "
                                 "vehicle.url (one URL per car)")
        url = self.url.strip()
        if self.link == "mavlink" and not _MAVLINK_URL.match(url):
            raise ValueError(f"vehicle.url {url!r} is not a MAVLink URL: use a serial device "
                             "like /dev/ttyACM0,115200, udpout:HOST:PORT, udpin:HOST:PORT or "
                             "tcp:HOST:PORT")
        if self.link == "can" and not _CAN_URL.match(url):
            raise ValueError(f"vehicle.url {url!r} is not a CAN URL: use can:INTERFACE:CHANNEL, "
                             "e.g. can:socketcan:can0")
        return self

    @property
    def backend(self) -> str:
        return self.link

    def bridge_config(self) -> BridgeConfig:
        """The plain ``BridgeConfig`` for ``firmware_bridge.connect.open_vehicle``."""
        data = self.model_dump(exclude={"url"})
        return BridgeConfig.model_validate(data).with_url(self.link, self.url)


class Intrinsics(_Model):
    """Pinhole intrinsics of the frames the camera delivers (before any resize), in pixels."""

    fx: float = Field(gt=0, description="focal length along x, pixels")
    fy: float = Field(gt=0, description="focal length along y, pixels")
    cx: float = Field(ge=0, description="principal point x, pixels")
    cy: float = Field(ge=0, description="principal point y, pixels")
    width: int | None = Field(
        None, gt=0, description="frame width the calibration was made at (scaled if different)")
    height: int | None = Field(None, gt=0, description="frame height the calibration was made at")

    @model_validator(mode="after")
    def _size(self) -> Intrinsics:
        if (self.width is None) != (self.height is None):
            raise ValueError("give both intrinsics.width and intrinsics.height, or neither")
        return self

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)


class CameraConfig(_Model):
    """Where frames come from and how they are corrected before the model sees them."""

    source: SourceStr = Field(
        "0", description='"twin", a device index ("0" = /dev/video0), a video file, a URL, or '
                         'a GStreamer pipeline ending in appsink')
    width: int = Field(96, ge=8, le=4096, description="width of the frames handed to the agent")
    height: int = Field(96, ge=8, le=4096, description="height of the frames handed to the agent")
    fps: float = Field(30.0, gt=0, le=240, description="capture rate asked of the device (and the "
                                                       "replay rate of a video file)")
    capture_width: int | None = Field(
        None, ge=8, le=8192, description="frame width asked of the device (unset: its default)")
    capture_height: int | None = Field(
        None, ge=8, le=8192, description="frame height asked of the device (unset: its default)")
    intrinsics: Intrinsics | None = Field(
        None, description="pinhole intrinsics from calibration; needed to undistort")
    distortion: tuple[float, ...] | None = Field(
        None, description="OpenCV distortion coefficients k1, k2, p1, p2[, k3...]; frames are "
                          "undistorted when given")
    stale_after_s: float = Field(0.25, gt=0, description="a frame older than this stops the car")

    @field_validator("source", mode="after")
    @classmethod
    def _source(cls, value: str, info: ValidationInfo) -> str:
        value = value.strip()
        if not value:
            raise ValueError('empty camera source: use "twin", a device index, a file or a '
                             "GStreamer pipeline")
        if camera_source_kind(value) == "file":
            return str(_absolute(value, _base_dir(info)))
        return value

    @field_validator("distortion")
    @classmethod
    def _distortion(cls, value: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if value is not None and len(value) not in (4, 5, 8, 12, 14):
            raise ValueError(f"OpenCV takes 4, 5, 8, 12 or 14 distortion coefficients, got "
                             f"{len(value)}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> CameraConfig:
        if self.distortion is not None and self.intrinsics is None:
            raise ValueError("camera.distortion needs camera.intrinsics (fx, fy, cx, cy) too")
        if (self.capture_width is None) != (self.capture_height is None):
            raise ValueError("give both camera.capture_width and camera.capture_height, or "
                             "neither")
        return self

    @property
    def kind(self) -> str:
        return camera_source_kind(self.source)


class Mount(_Model):
    """Where a sensor sits on the car: body frame, x forward, y left, yaw counter-clockwise."""

    x: float = Field(0.265, description="forward of the rear axle, m")
    y: float = Field(0.0, description="left of the centre line, m")
    yaw: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi,
                       description="direction of the sensor's 0 degree mark in the car, rad CCW")


class LidarConfig(_Model):
    """A YDLIDAR X2-class 2-D scanner on a serial port, or the twin's."""

    source: SourceStr = Field(
        "/dev/ttyUSB0", description='"twin" or the serial port (any pyserial URL, e.g. '
                                    "/dev/ttyUSB0, socket://HOST:PORT)")
    baudrate: int = Field(115200, gt=0, description="serial speed; the X2 talks at 115200")
    range_min_m: float = Field(0.10, ge=0, description="closer returns are invalid (0.0)")
    range_max_m: float = Field(8.0, gt=0, description="farther returns are invalid (0.0)")
    beams: int = Field(360, ge=8, le=4096, description="bins of one revolution, CCW from -pi")
    mount: Mount = Field(Mount(), description="where the LiDAR sits on the car")
    stale_after_s: float = Field(0.5, gt=0, description="a scan older than this stops the car")

    @field_validator("source", mode="after")
    @classmethod
    def _source(cls, value: str, info: ValidationInfo) -> str:
        value = value.strip()
        if not value:
            raise ValueError('empty LiDAR source: use "twin" or a serial port like /dev/ttyUSB0')
        if "/" in value and "://" not in value and not value.startswith(("/", "~")):
            return str(_absolute(value, _base_dir(info)))  # e.g. ./x2.pty next to the profile
        return value

    @model_validator(mode="after")
    def _ranges(self) -> LidarConfig:
        if not self.range_min_m < self.range_max_m:
            raise ValueError(f"need lidar.range_min_m < lidar.range_max_m, got "
                             f"{self.range_min_m} and {self.range_max_m}")
        return self


class OdometryConfig(_Model):
    source: Literal["vehicle", "twin"] = Field(
        "vehicle", description='"vehicle" (the bridge\'s telemetry) or "twin"')
    stale_after_s: float = Field(0.25, gt=0, description="odometry older than this stops the car")


class CloudConfig(_Model):
    """The offboard cloud head: address, credentials, deadline and the network profile."""

    address: str = Field("127.0.0.1:8001", description="gRPC HOST:PORT of the offboard server")
    token_file: ProfilePath | None = Field(
        None, description="file with the bearer token (first non-comment line)")
    tls: bool = Field(False, description="use TLS with the system's roots (implied by tls_ca)")
    tls_ca: ProfilePath | None = Field(None, description="PEM file of the CA that signed the "
                                                         "server; turns TLS on")
    deadline_ms: float = Field(150.0, gt=0, le=60000,
                               description="a cloud reply later than this is not used")
    mode: Literal["nonblocking", "blocking"] = Field(
        "nonblocking", description='"nonblocking" (fall back to local on a late reply) or '
                                   '"blocking" (the paper: wait)')
    payload: Literal["fp16", "fp32"] = Field("fp16", description="embedding precision on the wire")
    latency: str = Field(
        "none", description='network emulation (onboard/netem.py): "none", "gaussian:0.5,0.1", '
                            '"pareto", "trace:FILE"')

    @property
    def deadline_s(self) -> float:
        return self.deadline_ms / 1000.0

    @property
    def use_tls(self) -> bool:
        return self.tls or self.tls_ca is not None

    @field_validator("address")
    @classmethod
    def _address(cls, value: str) -> str:
        value = value.strip()
        m = _ADDRESS.match(value)
        if not m or not 0 < int(m.group(2)) < 65536:
            raise ValueError(f"{value!r} is not HOST:PORT (e.g. 127.0.0.1:8001)")
        return value

    @field_validator("latency")
    @classmethod
    def _latency(cls, value: str, info: ValidationInfo) -> str:
        from onboard.netem import LatencySpecError, parse_latency

        text = value.strip()
        kind, _, rest = text.partition(":")
        if kind.strip().lower() == "trace" and rest.strip():
            first, comma, tail = rest.partition(",")
            text = f"trace:{_absolute(first.strip(), _base_dir(info))}{comma}{tail}"
        try:
            parse_latency(text)
        except LatencySpecError as e:
            raise ValueError(str(e)) from None
        return text


class EnergyConfig(_Model):
    """The paper's energy model constants (onboard.energy.EnergyModel)."""

    local_J: float = Field(0.15, ge=0, description="energy of one local step, J")
    cloud_J: float = Field(1.5, ge=0, description="extra energy of one cloud step, J")
    per_byte_J: float = Field(6.94e-5, ge=0, description="energy per transmitted byte, J")

    def model(self):
        """The ``onboard.energy.EnergyModel`` these constants describe."""
        from onboard.energy import EnergyModel

        return EnergyModel(local_J=self.local_J, cloud_J=self.cloud_J, per_byte_J=self.per_byte_J)


class ModelsConfig(_Model):
    bundle: ProfilePath = Field(SHIPPED_BUNDLE, validate_default=True,
                                description="model bundle folder (manifest.json + ONNX files)")
    providers: tuple[Literal["tensorrt", "cuda", "cpu"], ...] = Field(
        ("tensorrt", "cuda", "cpu"), min_length=1,
        description="onnxruntime providers by preference (missing ones skipped, CPU last)")
    threads: int = Field(1, ge=1, le=64, description="CPU threads per ONNX session")

    @field_validator("providers")
    @classmethod
    def _unique(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(value)) != len(value):
            raise ValueError(f"providers listed twice in {list(value)}")
        return value


class RouterConfig(_Model):
    kind: Literal["local", "cloud", "periodic", "lidar", "onnx"] = Field(
        "local", description='"local", "cloud", "periodic", "lidar" (cloud near obstacles) or '
                             '"onnx" (learned)')
    period: int = Field(5, ge=1, description="periodic router: one cloud step every period steps")
    lidar_threshold_m: float = Field(2.0, gt=0, description="lidar router: cloud while the nearest "
                                                            "return in front is closer than "
                                                            "this, m")
    history: int = Field(4, ge=0, le=64, description="k: (action, source) pairs the router sees")
    onnx: ProfilePath | None = Field(None, description="router ONNX file (unset: the bundle's)")


class ControlConfig(_Model):
    rate_hz: float = Field(20.0, gt=0, le=200, description="control loop rate, Hz")
    route: str = Field("eval", description='route file (unilcd-routes/1 JSON) or a twin route '
                                           'set name ("train", "eval")')

    @field_validator("route")
    @classmethod
    def _route(cls, value: str, info: ValidationInfo) -> str:
        value = value.strip()
        if not value:
            raise ValueError('empty route: use a route file or a set name ("eval")')
        if "/" in value or "\\" in value or Path(value).suffix:
            return str(_absolute(value, _base_dir(info)))
        return value


class SafetyConfig(_Model):
    """The supervisor between the policy and the bridge: it can only make a command safer."""

    enabled: bool = Field(True, description="false only for experiments that need it off")
    ttc_brake_s: float = Field(0.8, gt=0, description="brake when time to collision is below, s")
    ttc_slow_s: float = Field(1.5, gt=0, description="slow down when time to collision is below, s")
    min_clearance_m: float = Field(0.35, ge=0, description="brake when anything in the path is "
                                                           "closer than this, m")
    corridor_half_width_m: float = Field(0.25, gt=0, description="half width of the swept path "
                                                                 "checked for obstacles, m")
    slow_speed_mps: float = Field(0.5, ge=0, description="speed limit while slowing, m/s")

    @model_validator(mode="after")
    def _ordered(self) -> SafetyConfig:
        if not self.ttc_brake_s < self.ttc_slow_s:
            raise ValueError(f"need safety.ttc_brake_s < safety.ttc_slow_s, got "
                             f"{self.ttc_brake_s} and {self.ttc_slow_s}")
        return self


class TelemetryConfig(_Model):
    dir: ProfilePath = Field(Path("runs"), validate_default=True,
                             description="runs are written to DIR/<stamp>/ (MCAP, summary.json)")
    image_every: int = Field(1, ge=0, description="record every n-th camera frame (0: none)")
    jpeg_quality: int = Field(80, ge=1, le=100, description="JPEG quality of recorded frames")


class Profile(_Model):
    """One car. ``load_profile(path)`` reads it; ``render_profile_toml`` writes it back."""

    vehicle: VehicleConfig = Field(VehicleConfig(), description="the vehicle link (firmware_bridge)")
    camera: CameraConfig = Field(CameraConfig(), description="the camera")
    lidar: LidarConfig = Field(LidarConfig(), description="the 2-D LiDAR")
    odometry: OdometryConfig = Field(OdometryConfig(), description="wheel odometry")
    cloud: CloudConfig = Field(CloudConfig(), description="the offboard cloud head and network")
    energy: EnergyConfig = Field(EnergyConfig(), description="the energy model")
    models: ModelsConfig = Field(ModelsConfig(), description="the ONNX models")
    router: RouterConfig = Field(RouterConfig(), description="the local/cloud router")
    control: ControlConfig = Field(ControlConfig(), description="the control loop")
    safety: SafetyConfig = Field(SafetyConfig(), description="the safety supervisor")
    telemetry: TelemetryConfig = Field(TelemetryConfig(), description="recording (MCAP)")

    _path: Path | None = PrivateAttr(None)

    @model_validator(mode="before")
    @classmethod
    def _every_section(cls, data: Any) -> Any:
        """Missing sections are validated from {} so their paths resolve against base_dir."""
        if isinstance(data, dict):
            data = {**{key: {} for key in cls.model_fields}, **data}
        return data

    def __eq__(self, other: object) -> bool:
        """Equal settings are equal profiles, wherever they were loaded from."""
        return type(other) is type(self) and self.__dict__ == other.__dict__

    __hash__ = None  # type: ignore[assignment]

    @property
    def path(self) -> Path | None:
        """The file this profile was loaded from (None when built in code)."""
        return self._path

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data with the file's key names (``profile_from_dict`` takes it back)."""
        return self.model_dump(mode="json", by_alias=True,
                               exclude={"vehicle": {"mavlink": {"url"}, "vesc": {"url"}}})

    @property
    def is_twin(self) -> bool:
        """True when every sensor comes from the twin."""
        return TWIN == self.camera.source == self.lidar.source == self.odometry.source


# -- loading --------------------------------------------------------------------------------

def profile_from_dict(data: dict[str, Any], *, base_dir: str | Path | None = None,
                      where: str = "profile") -> Profile:
    """Validate a parsed profile; relative paths resolve against ``base_dir`` (default: cwd)."""
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    try:
        return Profile.model_validate(data, context={"base_dir": base})
    except ValidationError as e:
        problems = [f"{where}: {p}" for p in _describe(e)]
        raise ProfileError("\n".join(problems), problems) from None


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile file (or DIR/car.toml when given a folder)."""
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / PROFILE_NAME
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"profile {p} not found; create one with: python -m onboard init "
                           f"{p.parent}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ProfileError(f"cannot read profile {p}: {getattr(e, 'strerror', None) or e}"
                           ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{p}: not valid TOML: {e}") from None
    profile = profile_from_dict(data, base_dir=p.resolve().parent, where=str(p))
    profile._path = p.resolve()
    return profile


def default_profile(vehicle: str = "mavlink", base_dir: str | Path | None = None) -> Profile:
    """A real car's starting point (what ``init`` writes): camera 0, LiDAR /dev/ttyUSB0.

    Relative defaults (``telemetry.dir = "runs"``) resolve against ``base_dir`` (default: cwd).
    """
    _check_backend(vehicle)
    return profile_from_dict({"vehicle": {"backend": vehicle}}, base_dir=base_dir,
                             where="default profile")


def twin_profile(vehicle: str = "mavlink", url: str | None = None) -> Profile:
    """Every source from the twin; the vehicle link to the twin's mock autopilot or VESC."""
    _check_backend(vehicle)
    data = {"vehicle": {"backend": vehicle, "url": url or TWIN_URLS[vehicle]},
            "camera": {"source": TWIN}, "lidar": {"source": TWIN}, "odometry": {"source": TWIN}}
    return profile_from_dict(data, where="twin profile")


def _check_backend(vehicle: str) -> None:
    if vehicle not in BACKENDS:
        raise ProfileError(f"unknown vehicle backend {vehicle!r}: use one of {', '.join(BACKENDS)}")


def _describe(e: ValidationError) -> list[str]:
    """One line per pydantic error: the field path, the value, what is accepted."""
    lines = []
    for err in e.errors(include_url=False):
        loc = tuple(err["loc"])
        path = ".".join(str(p) for p in loc) or "(top level)"
        msg = err["msg"]
        for prefix in ("Value error, ", "Assertion failed, "):
            if msg.startswith(prefix):
                msg = msg[len(prefix):]
        msg = re.sub(r"^(Input|Tuple|List|Dictionary|String|Value) should", "should", msg)
        if err["type"] == "extra_forbidden":
            known = _known_keys(loc[:-1])
            close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
            hint = (f"did you mean {close[0]!r}?" if close
                    else f"known keys here: {', '.join(known)}")
            lines.append(f"{path}: unknown key; {hint}")
        elif err["type"] == "missing":
            lines.append(f"{path}: required; add it")
        elif err["type"] in ("value_error", "assertion_error") or isinstance(err.get("input"),
                                                                               dict):
            lines.append(f"{path}: {msg}")
        else:
            lines.append(f"{path} = {_short(err.get('input'))}: {msg}")
    return lines


def _short(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _known_keys(loc: tuple) -> list[str]:
    """The keys accepted by the table at ``loc`` (for 'did you mean')."""
    model: Any = Profile
    for part in loc:
        fields = _fields_by_key(model)
        info = fields.get(str(part))
        if info is None:
            return []
        model = _model_type(info.annotation)
        if model is None:
            return []
    return sorted(_fields_by_key(model))


def _fields_by_key(model: type[BaseModel]) -> dict[str, Any]:
    return {(f.alias or name): f for name, f in model.model_fields.items()}


def _model_type(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()):
        found = _model_type(arg)
        if found is not None:
            return found
    return None


# -- rendering ------------------------------------------------------------------------------

# One-line help for the bridge's fields that carry no description of their own.
_HELP = {
    "VehicleConfig.watchdog_s": "no fresh command for this long -> the bridge sends neutral, s",
    "VehicleConfig.rate_hz": "command send rate to the vehicle, Hz (a VESC wants ~50)",
    "VehicleConfig.limits": "what the bridge lets through, whatever the agent asks",
    "VehicleConfig.mavlink": "ArduPilot Rover settings (used when backend = \"mavlink\")",
    "VehicleConfig.vesc": "VESC settings (used when backend = \"can\")",
    "Limits.steering_max_rad": "largest wheel angle, rad",
    "Limits.speed_max_mps": "highest forward speed, m/s",
    "Limits.speed_min_mps": "most negative speed, m/s; 0 = no reverse",
    "Limits.steering_slew_rad_s": "servo slew limit, rad/s",
    "Limits.accel_mps2": "speed magnitude may grow this fast, m/s^2",
    "Limits.decel_mps2": "speed magnitude may shrink this fast (braking), m/s^2",
    "MavlinkConfig.command_style": '"attitude" (SET_ATTITUDE_TARGET), "rc_override" or '
                                   '"manual_control"',
    "MavlinkConfig.source_system": "our MAVLink system id (Rover's SYSID_MYGCS, usually 255)",
    "MavlinkConfig.source_component": "our MAVLink component id (190 = mission planner)",
    "MavlinkConfig.wheelbase_m": "axle distance, m (steering angle <-> yaw rate)",
    "MavlinkConfig.wp_speed_mps": "Rover WP_SPEED, m/s: the speed of SET_ATTITUDE_TARGET thrust 1",
    "MavlinkConfig.read_wp_speed": "read WP_SPEED from the vehicle when connecting",
    "MavlinkConfig.steering_channel": "RC channel of the steering (RCMAP_ROLL)",
    "MavlinkConfig.throttle_channel": "RC channel of the throttle (RCMAP_THROTTLE)",
    "MavlinkConfig.rc_steering": "steering channel's RCn_MIN/TRIM/MAX, microseconds",
    "MavlinkConfig.rc_throttle": "throttle channel's RCn_MIN/TRIM/MAX, microseconds",
    "MavlinkConfig.rc_full_steering_rad": "wheel angle at full steering stick, rad",
    "MavlinkConfig.rc_full_throttle_mps": "speed at full throttle stick, m/s",
    "MavlinkConfig.connect_timeout_s": "wait this long for the first HEARTBEAT, s",
    "MavlinkConfig.heartbeat_timeout_s": "HEARTBEAT silence that means the link is lost, s",
    "MavlinkConfig.ack_timeout_s": "wait this long for a COMMAND_ACK, s",
    "MavlinkConfig.firmware_timeout_s": "pushed as GUID_TIMEOUT / RC_OVERRIDE_TIME, s (must "
                                        "exceed watchdog_s)",
    "MavlinkConfig.telemetry_hz": "telemetry stream rate asked of the autopilot, Hz",
    "MavlinkConfig.battery_hz": "battery status rate asked of the autopilot, Hz",
    "RcChannel.min": "RCn_MIN, microseconds",
    "RcChannel.trim": "RCn_TRIM, microseconds",
    "RcChannel.max": "RCn_MAX, microseconds",
    "VescConfig.vesc_id": "the VESC's CAN id",
    "VescConfig.sender_id": "our id in PROCESS_SHORT_BUFFER frames",
    "VescConfig.motor_mode": '"rpm", "duty" or "current" motor control',
    "VescConfig.erpm_per_mps": "electrical RPM per m/s (pole pairs, gearing, wheel size)",
    "VescConfig.speed_at_full_duty_mps": "speed at duty 1.0, m/s",
    "VescConfig.servo_gain": "servo position per radian of wheel angle",
    "VescConfig.servo_offset": "servo position for straight ahead (0..1)",
    "VescConfig.servo_min": "lowest servo position (0..1)",
    "VescConfig.servo_max": "highest servo position (0..1)",
    "VescConfig.current_kp_a_per_mps": "current-mode speed loop gain, A per m/s",
    "VescConfig.current_max_a": "largest motor current, A",
    "VescConfig.brake_current_a": "brake current used as neutral in current mode, A",
    "VescConfig.bitrate": "CAN bitrate for interfaces that take one, bit/s",
    "VescConfig.connect_timeout_s": "wait this long for the first STATUS frame, s",
    "VescConfig.status_timeout_s": "STATUS silence that means the link is lost, s",
    "VescConfig.arm_min_battery_V": "refuse to arm below this battery voltage, V",
}

# Example values written (commented out) for optional fields that are unset.
_EXAMPLES: dict[str, Any] = {
    "CameraConfig.capture_width": 640,
    "CameraConfig.capture_height": 480,
    "CameraConfig.distortion": [-0.28, 0.07, 0.0, 0.0, 0.0],
    "CameraConfig.intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0,
                                "width": 640, "height": 480},
    "Intrinsics.width": 640,
    "Intrinsics.height": 480,
    "CloudConfig.token_file": "token.txt",
    "CloudConfig.tls_ca": "ca.pem",
    "RouterConfig.onnx": "router.onnx",
    "MavlinkConfig.firmware_timeout_s": 1.0,
    "VescConfig.bitrate": 500000,
    "VescConfig.arm_min_battery_V": 10.5,
}

_SKIP = {"MavlinkConfig": {"url"}, "VescConfig": {"url"}}  # one URL per car: vehicle.url
_FIRST = {"VehicleConfig": ("link", "url")}

_HEADER = """\
# UniLCD car profile (TOML). Load it with: python -m onboard drive --profile {name}
# Every field is listed with its default; delete what you do not change. Units are in the
# names (_m metres, _s seconds, _hz Hz, _mps m/s, _rad radians, _J joules). Relative paths
# resolve against this file's folder. Unknown keys are errors, so a typo cannot go unnoticed.
"""


def render_profile_toml(profile: Profile, relative_to: str | Path | None = None) -> str:
    """The profile as commented TOML, every field with a one-line comment; loads back equal.

    Paths inside ``relative_to`` (the folder the file will live in) are written relative to it,
    all others absolute.
    """
    rel = Path(relative_to).resolve() if relative_to is not None else None
    name = str(rel / PROFILE_NAME) if rel is not None else PROFILE_NAME
    out = [_HEADER.format(name=name).rstrip()]
    for key, info in Profile.model_fields.items():
        out.append("")
        _render_table(out, key, getattr(profile, key), info.description, rel)
    return "\n".join(out).rstrip() + "\n"


def _help(model: type[BaseModel], name: str, info: Any) -> str:
    text = _HELP.get(f"{model.__name__}.{name}") or info.description
    if not text:
        raise AssertionError(f"no help text for {model.__name__}.{name}")  # caught by tests
    return " ".join(str(text).split())


def _render_table(out: list[str], table: str, model: BaseModel, doc: str | None,
                  rel: Path | None, commented: bool = False) -> None:
    cls = type(model)
    c = "# " if commented else ""
    if doc:
        out.append(f"# {doc}")
    out.append(f"{c}[{table}]")
    fields = dict(cls.model_fields)
    skip = _SKIP.get(cls.__name__, set())
    first = _FIRST.get(cls.__name__, ())
    order = [*first, *(n for n in fields if n not in first)]
    subtables = []
    for name in order:
        if name in skip:
            continue
        info = fields[name]
        key = info.alias or name
        value = getattr(model, name)
        if isinstance(value, BaseModel) or (value is None and _model_type(info.annotation)):
            subtables.append((key, name, info, value))
            continue
        out.append(f"# {_help(cls, name, info)}")
        if value is None:
            example = _EXAMPLES.get(f"{cls.__name__}.{name}", "")
            out.append(f"# {key} = {_toml_value(example, rel)}")
        else:
            out.append(f"{c}{key} = {_toml_value(value, rel)}")
    for key, name, info, value in subtables:
        out.append("")
        doc = _help(cls, name, info)
        if value is None:
            example = _model_type(info.annotation).model_validate(
                _EXAMPLES[f"{cls.__name__}.{name}"])
            _render_table(out, f"{table}.{key}", example, f"{doc} (unset; uncomment to set)",
                          rel, commented=True)
        else:
            _render_table(out, f"{table}.{key}", value, doc, rel, commented)


def _toml_value(value: Any, rel: Path | None) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, Path):
        if rel is not None and value.is_absolute() and value.is_relative_to(rel):
            value = value.relative_to(rel).as_posix() or "."
        return json.dumps(str(value))
    if isinstance(value, str):
        if rel is not None and os.path.isabs(value) and Path(value).is_relative_to(rel):
            value = Path(value).relative_to(rel).as_posix()  # a camera file, a route file
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v, rel) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} to TOML")


# -- python -m onboard init -----------------------------------------------------------------

def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "init", help="write a commented car profile DIR/car.toml",
        description="Write DIR/car.toml: a commented profile of a real car with every setting "
                    "at its default, ready to edit (ports, calibration, cloud address).")
    p.add_argument("dir", metavar="DIR", type=Path, help="the car's folder (created if missing)")
    p.add_argument("--vehicle", choices=BACKENDS, default="mavlink",
                   help="vehicle link: mavlink (ArduPilot Rover) or can (VESC); default mavlink")
    p.add_argument("--force", action="store_true", help="overwrite an existing car.toml")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_cmd_init)


def init_profile(folder: str | Path, vehicle: str = "mavlink", force: bool = False) -> Path:
    """Write FOLDER/car.toml for ``vehicle``; refuse to overwrite unless ``force``."""
    folder = Path(folder).expanduser()
    path = folder / PROFILE_NAME
    if path.exists() and not force:
        raise ProfileError(f"{path} already exists; edit it, or pass --force to overwrite it")
    profile = default_profile(vehicle, base_dir=folder.resolve())
    try:
        folder.mkdir(parents=True, exist_ok=True)
        text = render_profile_toml(profile, relative_to=folder)
        tmp = path.with_name(f".{PROFILE_NAME}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as e:
        raise ProfileError(f"cannot write {path}: {e.strerror or e}") from None
    load_profile(path)  # what we wrote must load
    return path


def _cmd_init(args: argparse.Namespace) -> int:
    path = init_profile(args.dir, args.vehicle, args.force)
    if args.json:
        print(json.dumps({"path": str(path), "vehicle": args.vehicle}))
        return 0
    port = "the autopilot's port" if args.vehicle == "mavlink" else "the CAN interface"
    print(f"wrote {path} ({args.vehicle} car). Edit next:\n"
          f"  [vehicle] url        {port} (now {CAR_URLS[args.vehicle]}) and [vehicle.limits]\n"
          "  [camera]  source     device index, video file or GStreamer pipeline; intrinsics and\n"
          "                       distortion from calibration\n"
          "  [lidar]   source     the X2's serial port (now /dev/ttyUSB0) and its mount\n"
          "  [cloud]   address    the offboard server, token_file, tls_ca\n"
          f"Then drive: python -m onboard drive --profile {path}")
    return 0
