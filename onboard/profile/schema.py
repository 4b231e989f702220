"""The car profile's schema: one frozen pydantic model per TOML section.

Plain data, never executed: every section has ``extra="forbid"``, so a misspelt key is an error
instead of a silently ignored setting. The bridge's own models (``firmware_bridge.config``) and
the car's body (``firmware_bridge.geometry``) are embedded, not redefined: ``[vehicle]`` *is* a
``BridgeConfig`` whose ``link`` is spelt ``backend`` plus one ``url`` for the car, and ``[car]``
*is* the ``CarGeometry`` every package reads. Field defaults describe a real car.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from firmware_bridge.config import BridgeConfig, MavlinkConfig, VescConfig
from firmware_bridge.geometry import CarGeometry
from onboard.cloud.tokens import is_loopback
from onboard.loop.routers import ROUTERS
from onboard.sensors.camera_source import TWIN, source_kind

PROFILE_NAME = "car.toml"
PACKAGE_ROOT = Path(__file__).resolve().parents[2]
SHIPPED_BUNDLE = PACKAGE_ROOT / "models" / "default"
BACKENDS = ("mavlink", "can")
CAR_URLS = {"mavlink": "/dev/ttyACM0,115200", "can": "can:socketcan:can0"}
TWIN_URLS = {"mavlink": MavlinkConfig().url, "can": VescConfig().url}

_MAVLINK_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):[^:\s]+:\d{1,5}$|^(/dev/\S+|COM\d+)(,\d+)?$")
_CAN_URL = re.compile(r"^(can:)?[A-Za-z0-9_]+:[^\s?]+(\?\S*)?$")
LOCKSTEP_SLEW_MIN = 100.0  # bridge slew limits at or above this are "off" (see Profile)
_ADDRESS = re.compile(r"^([^\s:/]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})$")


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
        if source_kind(value) == "file":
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
        return source_kind(self.source)


class LidarConfig(_Model):
    """A YDLIDAR X2-class 2-D scanner on a serial port, or the twin's."""

    source: SourceStr = Field(
        "/dev/ttyUSB0", description='"twin" or the serial port (any pyserial URL, e.g. '
                                    "/dev/ttyUSB0, socket://HOST:PORT)")
    baudrate: int = Field(115200, gt=0, description="serial speed; the X2 talks at 115200")
    range_min_m: float = Field(0.10, ge=0, description="closer returns are invalid (0.0)")
    range_max_m: float = Field(8.0, gt=0, description="farther returns are invalid (0.0)")
    beams: int = Field(360, ge=8, le=4096, description="bins of one revolution, CCW from -pi")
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


class TwinConfig(_Model):
    """Where the twin's sensor link is, when camera, LiDAR and odometry are "twin"."""

    link: str = Field("127.0.0.1:7500", description="HOST:PORT of `sim serve --link` (sensors, "
                                                     "resets, lockstep steps)")
    lockstep: bool = Field(True, description="true: the twin advances one period per tick "
                                             "(simulated time); false: it runs on the wall clock")

    @field_validator("link")
    @classmethod
    def _link(cls, value: str) -> str:
        return _host_port(value, "127.0.0.1:7500")


def _host_port(value: str, example: str) -> str:
    value = value.strip()
    m = _ADDRESS.match(value)
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(f"{value!r} is not HOST:PORT (e.g. {example})")
    return value


DEFAULT_DEADLINE_MS = 150.0  # the cloud deadline: a reply later than this is not used


class CloudConfig(_Model):
    """The offboard cloud head: address, credentials, deadline and the network profile."""

    address: str = Field("127.0.0.1:8001", description="gRPC HOST:PORT of the offboard server")
    token_file: ProfilePath | None = Field(
        None, description="file with the bearer token (first non-comment line)")
    tls: bool = Field(False, description="use TLS with the system's roots (implied by tls_ca)")
    tls_ca: ProfilePath | None = Field(None, description="PEM file of the CA that signed the "
                                                         "server; turns TLS on")
    deadline_ms: float = Field(DEFAULT_DEADLINE_MS, gt=0, le=60000,
                               description="a cloud reply later than this is not used")
    mode: Literal["deadline", "blocking"] = Field(
        "deadline", description='"deadline" (act locally when the reply misses deadline_ms) or '
                                '"blocking" (the paper: keep the last command until it comes)')
    payload: Literal["fp16", "fp32"] = Field("fp16", description="embedding precision on the wire")
    latency: str = Field(
        "none", description='extra emulated latency on the real link, wall clock (onboard.cloud.netem): '
                            '"none", "gaussian:0.5,0.1", "pareto", "trace:FILE"')

    measured_latency: str = Field(
        "none", description="the link's round trips as `calib network` measured them (a netem "
                            "profile): what the twin and router training emulate for this car; "
                            "never added on the real link")

    @property
    def deadline_s(self) -> float:
        return self.deadline_ms / 1000.0

    @property
    def use_tls(self) -> bool:
        return self.tls or self.tls_ca is not None

    @field_validator("address")
    @classmethod
    def _address(cls, value: str) -> str:
        return _host_port(value, "127.0.0.1:8001")

    @field_validator("latency", "measured_latency")
    @classmethod
    def _latency(cls, value: str, info: ValidationInfo) -> str:
        from onboard.cloud.netem import LatencySpecError, parse_latency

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

    @model_validator(mode="after")
    def _no_token_in_the_clear(self) -> CloudConfig:
        if self.token_file is not None and not self.use_tls and not is_loopback(self.address):
            raise ValueError(f"cloud.token_file would send the token to {self.address} in the "
                             "clear: set cloud.tls_ca (the server's CA) or cloud.tls = true")
        return self


class EnergyConfig(_Model):
    """The paper's energy model constants (onboard.score.energy.EnergyModel)."""

    local_J: float = Field(0.15, ge=0, description="energy of one local step, J")
    cloud_J: float = Field(1.5, ge=0, description="extra energy of one cloud step, J")
    per_byte_J: float = Field(6.94e-5, ge=0, description="energy per transmitted byte, J")
    idle_W: float = Field(3.0, ge=0, description="power drawn while waiting for a cloud reply, W "
                                                 "(3 W = the paper's 0.15 J per 50 ms step)")

    def model(self):
        """The ``onboard.score.energy.EnergyModel`` these constants describe."""
        from onboard.score.energy import EnergyModel

        return EnergyModel(local_J=self.local_J, cloud_J=self.cloud_J, per_byte_J=self.per_byte_J,
                           idle_W=self.idle_W)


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
    kind: Literal[ROUTERS] = Field(
        "local", description='"local", "cloud", "periodic", "lidar" (cloud near obstacles) or '
                             '"onnx" (learned)')
    period: int = Field(5, ge=1, description="periodic router: one cloud step every period steps")
    lidar_threshold_m: float = Field(2.0, gt=0, description="lidar router: cloud while the nearest "
                                                            "return in front is closer than "
                                                            "this, m")
    history: int = Field(4, ge=0, le=64, description="k: (action, source) pairs the router sees")
    onnx: ProfilePath | None = Field(None, description="router ONNX file (unset: the bundle's)")


def _is_route_file(value: str) -> bool:
    return "/" in value or "\\" in value or bool(Path(value).suffix)


class ControlConfig(_Model):
    rate_hz: float = Field(20.0, gt=0, le=200, description="control loop rate, Hz")
    route: str | None = Field(
        None, description="a car: the route file (unilcd-routes/1 JSON, waypoints in the odometry "
                          "frame); the twin: one of its route names (unset: all in turn)")

    @field_validator("route")
    @classmethod
    def _route(cls, value: str | None, info: ValidationInfo) -> str | None:
        if value is None:
            return None
        value = value.strip()
        if not value:
            raise ValueError("empty route: give a route file, or leave it unset")
        return str(_absolute(value, _base_dir(info))) if _is_route_file(value) else value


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
    car: CarGeometry = Field(CarGeometry(), description="the car's body and sensor mounts (read "
                                                        "by the bridge, agent, supervisor, twin)")
    camera: CameraConfig = Field(CameraConfig(), description="the camera")
    lidar: LidarConfig = Field(LidarConfig(), description="the 2-D LiDAR")
    odometry: OdometryConfig = Field(OdometryConfig(), description="wheel odometry")
    twin: TwinConfig = Field(TwinConfig(), description='the twin\'s sensor link (used when the '
                                                       'sources are "twin")')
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

    @model_validator(mode="after")
    def _applicable(self) -> Profile:
        """Settings that validate alone but cannot take effect together are errors here."""
        sources = {"camera": self.camera.source, "lidar": self.lidar.source,
                   "odometry": self.odometry.source}
        twin = [k for k, v in sources.items() if v == TWIN]
        if twin and len(twin) < len(sources):
            raise ValueError(f"{', '.join(twin)} from the twin but not "
                             f"{', '.join(k for k in sources if k not in twin)}: a profile takes "
                             'all its sensors from the twin (source = "twin") or none')
        if self.router.onnx is not None and self.router.kind != "onnx":
            raise ValueError(f"router.onnx is set but router.kind is {self.router.kind!r}: the "
                             'file would not be used (set kind = "onnx" or remove onnx)')
        route = self.control.route
        if twin and route is not None and _is_route_file(route):
            raise ValueError(f"control.route {route!r} is a file: the twin drives its own routes "
                             "(give one of their names, or leave it unset for all)")
        if not twin and route is not None and not _is_route_file(route):
            raise ValueError(f"control.route {route!r} names a twin route: a car needs a route "
                             "file (unilcd-routes/1 JSON, waypoints in its odometry frame)")
        lim = self.vehicle.limits
        if twin and self.twin.lockstep and min(lim.steering_slew_rad_s, lim.accel_mps2,
                                                lim.decel_mps2) < LOCKSTEP_SLEW_MIN:
            raise ValueError(
                "vehicle.limits slew rates act on the wall clock, which stands still between "
                "lockstep ticks (the twin models the servo and motor itself): set "
                f"steering_slew_rad_s, accel_mps2 and decel_mps2 to >= {LOCKSTEP_SLEW_MIN:g} "
                "(`onboard init --twin` does)")
        return self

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
        """True when the sensors come from the twin (all of them: checked at load)."""
        return self.camera.source == TWIN

