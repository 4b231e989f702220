"""Typed configuration of the twin; every field has a default that works out of the box."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from firmware_bridge.geometry import DEFAULT_GEOMETRY, DEFAULT_LIMITS, CarGeometry, Mount
from onboard.twin.protocol import DENSITIES  # the paper's pedestrian counts, one record

MAX_RESOLUTION = 480
# four mount posts of the LiDAR deck, 5-7 cm from the scanner's centre, each ~3.5 degrees wide
BODY_RETURNS = ((0.75, 0.03, 0.055), (-0.75, 0.03, 0.055), (2.4, 0.03, 0.065),
                (-2.4, 0.03, 0.065))


class ConfigError(ValueError):
    """A twin setting that cannot work; the message names the setting."""


MountPose = Mount  # a sensor's pose in the car's base frame (firmware_bridge.geometry)


@dataclass(frozen=True)
class CameraConfig:
    width: int = 96
    height: int = 96
    fov_deg: float = 90.0  # vertical field of view
    mount: MountPose = DEFAULT_GEOMETRY.camera_mount
    near_m: float = 0.05
    far_m: float = 20.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= MAX_RESOLUTION:
                raise ConfigError(f"camera {name} must be an int in [16, {MAX_RESOLUTION}], "
                                  f"got {v!r}")
        if not 10 <= self.fov_deg <= 170:
            raise ConfigError(f"camera fov_deg must be in [10, 170], got {self.fov_deg}")


LIDAR_CASTERS = ("analytic", "bullet")  # how sim.sensors.Lidar finds ranges (LidarConfig.caster)


@dataclass(frozen=True)
class LidarConfig:
    """A YDLIDAR X2-class 2-D scanner: 0.1-8 m, invalid returns reported as 0."""

    beams: int = 360
    range_min_m: float = 0.10
    range_max_m: float = 8.0
    noise_frac: float = 0.01  # range noise std as a fraction of the range
    noise_floor_m: float = 0.005
    dropout: float = 0.01  # probability that a valid return is reported invalid
    mount: MountPose = DEFAULT_GEOMETRY.lidar_mount
    # The car's own parts in the scan plane (mount posts, cable loom): (bearing in the mount
    # frame, half width, range), rad, rad, m. They lie inside the X2's blind zone and come back
    # as short returns under range_min, which every consumer must drop (LaserScan.valid).
    body_returns: tuple[tuple[float, float, float], ...] = BODY_RETURNS
    # The beam's full width: a beam whose footprint straddles an object's edge returns a range
    # between the foreground and the background ("mixed pixels"); 0 turns that off.
    beam_width_rad: float = 0.0087
    # How ranges are found (sim.sensors.Lidar): "analytic" intersects the scene's cylinders and
    # boxes exactly in numpy; "bullet" casts PyBullet rays, whose iterative cast stops a few
    # millimetres off on grazing pedestrian beams and costs ~a third of a Crowd episode. Both
    # draw the episode's random numbers identically, so only what reads the ranges can differ.
    caster: str = "analytic"

    def __post_init__(self) -> None:
        if self.caster not in LIDAR_CASTERS:
            raise ConfigError(f"lidar caster must be one of {', '.join(LIDAR_CASTERS)}, got "
                              f"{self.caster!r}")
        if not isinstance(self.beams, int) or not 8 <= self.beams <= 4096:
            raise ConfigError(f"lidar beams must be an int in [8, 4096], got {self.beams!r}")
        if not 0 < self.range_min_m < self.range_max_m:
            raise ConfigError("lidar needs 0 < range_min_m < range_max_m")
        for bearing, half, r in self.body_returns:
            if not (0 < half < 0.5 and 0 < r < self.range_min_m):
                raise ConfigError(
                    f"lidar body_returns ({bearing}, {half}, {r}): the half width must be in "
                    f"(0, 0.5) rad and the range in (0, range_min_m={self.range_min_m}) m; a part "
                    "of the car beyond the blind zone would read as an obstacle on every scan")
        if not 0 <= self.beam_width_rad < 2 * math.pi / self.beams:
            raise ConfigError(f"lidar beam_width_rad must be in [0, the beam spacing), got "
                              f"{self.beam_width_rad}")

    def without_artefacts(self) -> LidarConfig:
        """This scanner with neither body returns nor mixed pixels, casting PyBullet rays (the
        twin before issue 25: the golden digests of tests/sim/test_twin_speed_equivalence.py
        were recorded so)."""
        return replace(self, body_returns=(), beam_width_rad=0.0, caster="bullet")


@dataclass(frozen=True)
class CarConfig:
    """pybullet_data's racecar.urdf, a 1/10 RC car; its body is the geometry record's."""

    max_speed_mps: float = DEFAULT_LIMITS.speed_max_mps
    max_reverse_mps: float = DEFAULT_LIMITS.reverse_max_mps
    max_steering_rad: float = DEFAULT_LIMITS.steering_max_rad
    steering_rate_rad_s: float = DEFAULT_LIMITS.steering_rate_rad_s  # servo slew
    accel_mps2: float = DEFAULT_LIMITS.accel_mps2
    decel_mps2: float = DEFAULT_LIMITS.decel_mps2
    wheelbase_m: float = DEFAULT_GEOMETRY.wheelbase_m
    track_m: float = DEFAULT_GEOMETRY.track_m
    wheel_radius_m: float = DEFAULT_GEOMETRY.wheel_radius_m
    # body footprint for collisions, in the base frame (rear axle at x = 0)
    footprint_x: tuple[float, float] = DEFAULT_GEOMETRY.footprint_x
    footprint_half_width_m: float = DEFAULT_GEOMETRY.half_width_m
    odom_speed_noise: float = 0.02  # fraction
    odom_yaw_rate_noise: float = 0.01  # rad/s std

    def __post_init__(self) -> None:
        if not 0 < self.max_speed_mps <= 10:
            raise ConfigError(f"max_speed_mps must be in (0, 10], got {self.max_speed_mps}")
        if not 0 < self.max_steering_rad <= 1.0:
            raise ConfigError(f"max_steering_rad must be in (0, 1], got {self.max_steering_rad}")


@dataclass(frozen=True)
class PedestrianConfig:
    radius_m: float = 0.2
    height_m: float = 1.6
    speed_mps: tuple[float, float] = (0.5, 1.2)
    mix: tuple[float, float, float] = (0.5, 0.3, 0.2)  # crossing, along, standing
    avoid_stopped_car: bool = True  # people side-step around a car that has stopped


Span = tuple[float, float]  # (lo, hi) of a uniform draw; lo == hi is a fixed value
RGBSpan = tuple[tuple[float, float, float], tuple[float, float, float]]  # per channel


@dataclass(frozen=True)
class AppearanceRanges:
    """How the twin looks, drawn per episode: every range of the randomization in one record.

    The scene's draws (light, floor, people, walls) come from the episode's stream in a fixed
    order whatever the ranges, so the same seed gives the same crowd and sensor noise under any
    appearance; the camera's draws (exposure, blur, noise, intrinsics, mount) come from a stream
    of their own (``sim.appearance``). A fixed appearance is one whose ranges are points."""

    sun_elevation_rad: Span = (0.3, 1.4)
    light_colour: RGBSpan = ((0.75, 0.75, 0.75), (1.0, 1.0, 1.0))
    ambient: Span = (0.35, 0.75)
    diffuse: Span = (0.25, 0.65)
    specular: Span = (0.0, 0.2)
    floor_tint: RGBSpan = ((0.45, 0.45, 0.45), (1.0, 1.0, 1.0))
    floor_patches: tuple[int, int] = (4, 9)  # textured patches on the floor: [lo, hi)
    patch_half_m: Span = (0.5, 2.5)
    patch_colour: Span = (0.1, 0.9)
    people_colour: Span = (0.05, 0.95)
    wall_shade: Span = (0.3, 0.8)  # obstacles: walls, benches, poles
    exposure: Span = (1.0, 1.0)  # gain on the rendered frame
    blur_sigma_px: Span = (0.0, 0.0)  # Gaussian blur of the frame (defocus, motion)
    noise_std: Span = (0.0, 0.0)  # per-pixel Gaussian noise, a fraction of full scale
    fov_offset_deg: Span = (0.0, 0.0)  # added to the camera's fov (intrinsics' spread)
    pitch_offset_rad: Span = (0.0, 0.0)  # added to the mount's pitch
    height_offset_m: Span = (0.0, 0.0)  # added to the mount's height

    def __post_init__(self) -> None:
        for name, (lo, hi) in vars(self).items():
            if np.any(np.asarray(lo) > np.asarray(hi)):
                raise ConfigError(f"appearance {name}: lo {lo} > hi {hi}")
        if self.floor_patches[0] < 0 or self.floor_patches[1] <= self.floor_patches[0]:
            raise ConfigError(f"appearance floor_patches must be 0 <= lo < hi, got "
                              f"{self.floor_patches}")
        if self.exposure[0] <= 0 or self.blur_sigma_px[0] < 0 or self.noise_std[0] < 0:
            raise ConfigError("appearance exposure must be > 0, blur and noise >= 0")

    @property
    def has_camera_effects(self) -> bool:
        """Whether rendered frames are post-processed (exposure, blur, noise)."""
        return self.exposure != (1.0, 1.0) or self.blur_sigma_px[1] > 0 or self.noise_std[1] > 0


WEATHER = AppearanceRanges()  # the twin's looks since issue 1: the paper's 'weather'
RANDOMIZED = AppearanceRanges(  # ``offboard collect --randomize``: wide, meant to cover a real camera
    sun_elevation_rad=(0.15, 1.5), light_colour=((0.55, 0.5, 0.45), (1.0, 1.0, 1.0)),
    ambient=(0.2, 0.85), diffuse=(0.15, 0.8), specular=(0.0, 0.3),
    floor_tint=((0.25, 0.25, 0.25), (1.0, 1.0, 1.0)), floor_patches=(2, 14),
    patch_half_m=(0.3, 3.0), patch_colour=(0.05, 0.95), people_colour=(0.02, 0.98),
    wall_shade=(0.15, 0.9), exposure=(0.6, 1.5), blur_sigma_px=(0.0, 1.2),
    noise_std=(0.0, 0.04), fov_offset_deg=(-5.0, 5.0), pitch_offset_rad=(-0.05, 0.05),
    height_offset_m=(-0.02, 0.02))


def _fixed(**values) -> AppearanceRanges:
    """A fixed appearance: the weather's ranges with ``values`` pinned (a value v is (v, v))."""
    return replace(WEATHER, **{k: (v, v) for k, v in values.items()})


# ``sim run --appearance NAME``: fixed looks for evaluation, each outside RANDOMIZED somewhere
APPEARANCES: dict[str, AppearanceRanges] = {
    "dusk": _fixed(sun_elevation_rad=0.08, light_colour=(1.0, 0.55, 0.3), ambient=0.3,
                   diffuse=0.35, specular=0.0, floor_tint=(0.5, 0.45, 0.4)),
    "overexposed": _fixed(exposure=1.6),
    "blurred": _fixed(blur_sigma_px=1.8),
    "noisy": _fixed(noise_std=0.07),
}


def appearance_named(name: str) -> AppearanceRanges:
    """The fixed appearance ``name``; one clear error listing the known ones otherwise."""
    if name not in APPEARANCES:
        raise ConfigError(f"unknown appearance {name!r}; known: {', '.join(APPEARANCES)}")
    return APPEARANCES[name]


@dataclass(frozen=True)
class TwinConfig:
    control_hz: float = 20.0
    physics_hz: float = 240.0
    max_steps: int = 1500
    deviation_limit_m: float = 3.0
    goal_tolerance_m: float = 0.75
    goal_lookahead_m: float = 2.0
    render: bool = True
    lidar_scans: bool = True  # False: no ray casts, every beam "no return" (nothing reads it)
    randomize: bool = True  # lighting, colours and textures per episode (the paper's weather)
    appearance: AppearanceRanges = WEATHER  # the ranges ``randomize`` draws from
    car: CarConfig = field(default_factory=CarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)

    def __post_init__(self) -> None:
        if self.physics_hz % self.control_hz:
            raise ConfigError("physics_hz must be a whole multiple of control_hz")

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def substeps(self) -> int:
        return int(round(self.physics_hz / self.control_hz))

    def with_resolution(self, width: int, height: int) -> TwinConfig:
        return replace(self, camera=replace(self.camera, width=width, height=height))

    def with_geometry(self, g: CarGeometry) -> TwinConfig:
        """The twin of a car with body and sensor mounts ``g`` (a profile's ``[car]``)."""
        car = replace(self.car, wheelbase_m=g.wheelbase_m, track_m=g.track_m,
                      wheel_radius_m=g.wheel_radius_m, footprint_x=g.footprint_x,
                      footprint_half_width_m=g.half_width_m)
        return replace(self, car=car, camera=replace(self.camera, mount=g.camera_mount),
                       lidar=replace(self.lidar, mount=g.lidar_mount))


def pedestrian_count(density: str | None, count: int | None) -> int:
    """Resolve ``--density``/``--pedestrians``; an explicit count wins."""
    if count is not None:
        if not isinstance(count, int) or count < 0:
            raise ConfigError(f"pedestrian count must be a non-negative int, got {count!r}")
        return count
    if density is None:
        raise ConfigError("give a density (low, medium, high, crowd) or a pedestrian count")
    if density not in DENSITIES:
        raise ConfigError(f"unknown density {density!r}; choose one of {', '.join(DENSITIES)}")
    return DENSITIES[density]
