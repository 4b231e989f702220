"""The twin's camera (TinyRenderer, CPU) and 2-D LiDAR (batched ray casts) at their mounts.

Speed without changing a pixel: TinyRenderer skips any object whose colour has zero alpha
(``TinyRenderer::renderObject``), and an object wholly outside the view frustum draws no pixel
(TinyRenderer clips triangles at the near plane and rasterises only inside the viewport), so
hiding such an object leaves the image bit for bit the same while saving its vertex work. The
car's own meshes (~13k triangles, half of a frame's cost) never reach the camera's frustum and
are hidden once per episode (``Camera.hide_unseen_links``). Hiding pedestrians, obstacles and
ground patches while they are out of view was measured too and saved nothing: TinyRenderer's
cost is in the pixels they draw when in view, not in their few triangles when out of it.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.appearance import FrameLook, draw_camera
from sim.bullet import bind, p
from sim.config import (
    LIDAR_CASTERS,
    WEATHER,
    AppearanceRanges,
    CameraConfig,
    LidarConfig,
    MountPose,
)
from sim.types import LaserScan

X2_QUANTUM_M = 0.00025  # YDLIDAR X2 reports distance in quarter millimetres
CULL_MARGIN_M = 0.01  # an object counts as out of view only this far beyond a frustum plane
GEOM_BOX, GEOM_MESH = 3, 5  # PyBullet's visual geometry types that hide_unseen_links handles
FIXED_JOINT = 4


def mount_frame(pos, orn, mount: MountPose) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation matrix of a sensor mounted on the car body."""
    return _place(pos, orn, *mount_in_body(mount))


def _place(pos, orn, r_mount: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``mount_frame`` with the mount's body-frame rotation and offset already built."""
    r_body = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    return np.asarray(pos) + r_body @ offset, r_body @ r_mount


def mount_in_body(mount: MountPose) -> tuple[np.ndarray, np.ndarray]:
    """A mount's rotation and offset in the body frame. They are fixed, so the camera and the
    LiDAR build them once instead of every tick."""
    cy, sy = np.cos(mount.yaw), np.sin(mount.yaw)
    cp, sp = np.cos(mount.pitch), np.sin(mount.pitch)
    r_mount = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
        [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return r_mount, np.array([mount.x, mount.y, mount.z])


@dataclass(frozen=True)
class Frustum:
    """A camera's view volume: eye, axes (columns: forward, left, up) and the four side planes'
    slopes, as ``computeProjectionMatrixFOV`` builds them (vertical FOV, aspect = width/height)."""

    eye: np.ndarray
    rot: np.ndarray
    tan_v: float
    tan_h: float
    near: float

    def outside(self, points: np.ndarray, margin: float = CULL_MARGIN_M) -> np.ndarray:
        """For point sets (..., k, 3): True where all k points lie more than ``margin`` beyond
        one and the same frustum plane (near, or one of the four sides through the eye), so that
        their convex hull, and any mesh inside it, cannot draw a pixel."""
        q = (points - self.eye) @ self.rot  # (..., k, 3): forward, left, up
        f, left, up = q[..., 0], q[..., 1], q[..., 2]
        nv, nh = np.hypot(1.0, self.tan_v), np.hypot(1.0, self.tan_h)
        beyond = [self.near - f, (up - f * self.tan_v) / nv, (-up - f * self.tan_v) / nv,
                  (left - f * self.tan_h) / nh, (-left - f * self.tan_h) / nh]
        return np.any([(d > margin).all(axis=-1) for d in beyond], axis=0)


def box_corners(center: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Corners (n, 8, 3) of boxes turned by ``yaw`` about z; centre (n, 3), half extents (n, 3)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                     dtype=np.float64)
    local = signs[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + center[:, None, :]


@functools.lru_cache(maxsize=32)
def mesh_vertices(path: str) -> np.ndarray:
    """Vertices (n, 3) of an OBJ or STL (binary or ASCII) mesh file, as stored in the file."""
    data = Path(path).read_bytes()
    if path.lower().endswith(".stl"):
        if data[:5] == b"solid" and b"facet" in data[:512]:
            rows = [line.split()[1:4] for line in data.decode(errors="replace").splitlines()
                    if line.strip().startswith("vertex")]
            return np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        n = struct.unpack("<I", data[80:84])[0]
        rec = np.frombuffer(data[84:84 + 50 * n], dtype=np.dtype(
            [("normal", "<f4", 3), ("v", "<f4", 9), ("attr", "<u2")]))
        return rec["v"].reshape(-1, 3).astype(np.float64)
    rows = [line.split()[1:4] for line in data.decode(errors="replace").splitlines()
            if line.startswith("v ")]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


class Camera:
    """RGB camera looking along the mount's +x axis; pitch > 0 tilts it down."""

    def __init__(self, client, cfg: CameraConfig) -> None:
        self._p = client
        self.base_cfg = cfg  # the configured camera; ``cfg`` is this episode's
        self.light: dict = {}
        self.look = FrameLook()
        self._look_rng = np.random.default_rng(0)
        self._view_matrix = bind(client, "computeViewMatrix")
        self._image = bind(client, "getCameraImage")
        self._set_camera(cfg)

    def _set_camera(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self.proj = self._p.computeProjectionMatrixFOV(cfg.fov_deg, cfg.width / cfg.height,
                                                       cfg.near_m, cfg.far_m)
        self._mount = mount_in_body(cfg.mount)

    def randomize(self, rng: np.random.Generator | None, ranges: AppearanceRanges = WEATHER,
                  own_rng: np.random.Generator | None = None) -> None:
        """Per-episode lighting (sun direction, colour, ambient/diffuse balance) from the
        episode's ``rng``; with ``own_rng`` (``sim.appearance.camera_rng``) also the frame look,
        fov and mount offsets of ``ranges``."""
        if own_rng is not None:
            cfg, self.look = draw_camera(ranges, self.base_cfg, own_rng)
            self._look_rng = own_rng
            if cfg != self.cfg:
                self._set_camera(cfg)
        if rng is None:
            self.light = {}
            return
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(*ranges.sun_elevation_rad)
        self.light = dict(
            lightDirection=[np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)],
            lightColor=rng.uniform(*ranges.light_colour).tolist(),
            lightAmbientCoeff=float(rng.uniform(*ranges.ambient)),
            lightDiffuseCoeff=float(rng.uniform(*ranges.diffuse)),
            lightSpecularCoeff=float(rng.uniform(*ranges.specular)),
        )

    def frustum(self, origin: np.ndarray, rot: np.ndarray) -> Frustum:
        """The view volume of this camera with its eye at ``origin``, axes ``rot``."""
        tan_v = float(np.tan(np.radians(self.cfg.fov_deg) / 2))
        return Frustum(np.asarray(origin, dtype=np.float64), np.asarray(rot, dtype=np.float64),
                       tan_v, tan_v * self.cfg.width / self.cfg.height, self.cfg.near_m)

    def render(self, pos, orn) -> np.ndarray:
        """The RGB frame (h, w, 3) for the car at ``pos``, ``orn``."""
        origin, rot = _place(pos, orn, *self._mount)
        view = self._view_matrix(origin.tolist(), (origin + rot[:, 0]).tolist(),
                                 rot[:, 2].tolist())
        _, _, rgba, _, _ = self._image(
            self.cfg.width, self.cfg.height, view, self.proj, shadow=0,
            renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, **self.light)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.cfg.height, self.cfg.width, 4)[
            ..., :3].copy()
        return self.look.apply(rgb, self._look_rng)

    def hide_unseen_links(self, body: int) -> list[int]:
        """Hide (zero alpha) the links of ``body``, the car this camera is mounted on, that can
        never appear in its frame, whatever the steering and wheel angles; returns them.

        The camera moves with the chassis, so a link fixed to the chassis is tested with its
        mesh vertices, and a link that turns (wheels, steering hinges) with a sphere about its
        pivot that holds every vertex in every pose. A link is hidden only if that set lies
        wholly beyond one frustum plane, placed on the link frame and on its inertial frame
        (PyBullet's visual frames hang off one of the two)."""
        pc = self._p
        base_pos, base_orn = pc.getBasePositionAndOrientation(body)
        inv_pos, inv_orn = pc.invertTransform(base_pos, base_orn)
        eye, rot = mount_frame([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], self.cfg.mount)
        frustum = self.frustum(eye, rot)
        joints = {j: pc.getJointInfo(body, j) for j in range(pc.getNumJoints(body))}
        hidden = []
        for shape in pc.getVisualShapeData(body):
            link, kind, dims, filename, vpos, vorn, rgba = (shape[1], shape[2], shape[3],
                                                            shape[4], shape[5], shape[6],
                                                            shape[7])
            local = _visual_points(kind, dims, filename)
            if local is None or rgba[3] == 0:
                continue
            frames = [(base_pos, base_orn)]  # base: its frame is its inertial frame
            if link >= 0:  # the visual may hang off the link frame or its inertial frame
                ls = pc.getLinkState(body, link, computeForwardKinematics=True)
                frames = [(ls[4], ls[5]), (ls[0], ls[1])]
            sets = []
            for fpos, forn in frames:
                tpos, torn = pc.multiplyTransforms(fpos, forn, vpos, vorn)
                bpos, born = pc.multiplyTransforms(inv_pos, inv_orn, tpos, torn)
                r = np.asarray(p.getMatrixFromQuaternion(born)).reshape(3, 3)
                pts = local @ r.T + np.asarray(bpos)
                pivot = _turning_link(joints, link)
                if pivot is not None:  # any pose of the turning chain: a sphere about its pivot
                    ps = pc.getLinkState(body, pivot, computeForwardKinematics=True)
                    centre = np.asarray(pc.multiplyTransforms(inv_pos, inv_orn, ps[4], ps[5])[0])
                    radius = float(np.linalg.norm(pts - centre, axis=1).max())
                    pts = _sphere_points(centre, radius + CULL_MARGIN_M)
                sets.append(pts)
            if all(frustum.outside(s[None])[0] for s in sets):
                pc.changeVisualShape(body, link, rgbaColor=[*rgba[:3], 0.0])
                hidden.append(link)
        return hidden


def _visual_points(kind: int, dims, filename) -> np.ndarray | None:
    """A visual shape's points in its own frame (mesh vertices, box corners), or None for the
    kinds hide_unseen_links does not reason about."""
    if kind == GEOM_MESH:
        name = filename.decode() if isinstance(filename, bytes) else str(filename)
        if not Path(name).is_file():
            return None
        return mesh_vertices(name) * np.asarray(dims, dtype=np.float64)
    if kind == GEOM_BOX:  # dims: the box's full extents
        return box_corners(np.zeros((1, 3)), np.zeros(1), np.asarray(dims)[None] / 2)[0]
    return None


def _turning_link(joints: dict, link: int) -> int | None:
    """The link nearest the base, on the chain from ``link`` up, whose joint is not fixed (its
    origin is the pivot every joint below it turns about, as on the racecar: a front wheel's
    origin is its steering hinge's); None when the link is fixed to the base."""
    pivot = None
    while link >= 0:
        info = joints[link]
        if info[2] != FIXED_JOINT:
            pivot = link
        link = info[16]
    return pivot


def _sphere_points(centre: np.ndarray, radius: float) -> np.ndarray:
    """Points whose convex hull contains the sphere: the corners of its circumscribed cube
    (conservative for the frustum test, which asks that all lie beyond one plane)."""
    return box_corners(centre[None], np.zeros(1), np.full((1, 3), radius))[0]


@dataclass
class LidarScene:
    """What the analytic caster knows of the world: upright cylinders (pedestrians, then poles)
    and upright boxes standing on the ground, which is the plane z = 0."""

    discs: np.ndarray  # (n, 4): x, y, radius, height
    boxes: np.ndarray  # (m, 7): x, y, cos(yaw), sin(yaw), half length, half width, height

    @classmethod
    def build(cls, people: np.ndarray, radius: float, height: float, obstacles) -> LidarScene:
        """Pedestrians at ``people`` (n, 2) plus a route's obstacles (sim.routes.Obstacle)."""
        poles = [(o.x, o.y, o.radius, o.height) for o in obstacles if o.is_round]
        boxes = [(o.x, o.y, np.cos(o.yaw), np.sin(o.yaw), o.length / 2, o.width / 2, o.height)
                 for o in obstacles if not o.is_round]
        discs = np.concatenate([np.column_stack([people, np.full(len(people), radius),
                                                 np.full(len(people), height)]).reshape(-1, 4),
                                np.asarray(poles, dtype=np.float64).reshape(-1, 4)])
        return cls(discs, np.asarray(boxes, dtype=np.float64).reshape(-1, 7))


class Lidar:
    """A planar scanner: beams counter-clockwise from -pi in the mount frame.

    ``caster`` (default ``LidarConfig.caster``) picks how ranges are found: "analytic"
    (the default since 2026-12-21) intersects the beams in numpy with the exact cylinders and
    boxes of a ``LidarScene`` (~10x cheaper at Crowd); "bullet" casts them in PyBullet, as the
    twin did before. The two differ: PyBullet's ray test against a cylinder is an iterative
    convex cast that stops up to a few millimetres short of (and for grazing rays, beyond) the
    true surface (tests/sim/test_sensors_analytic.py measures by how much).
    Only the scene's solids are seen: the car's own links, which the beams pass over (no ray
    cast from the mount has hit them), and bodies added to the PyBullet world directly are not.

    Besides noise, quantisation and dropouts, a scan has the X2's two artefacts
    (``measured_ranges``): the car's own parts in the scan plane (``LidarConfig.body_returns``)
    return short ranges inside the blind zone, reported as they come (under ``range_min``, so
    ``LaserScan.valid`` drops them, as the real driver's range_min does), and beams straddling
    an edge return a range between the two surfaces (``mix_edges``)."""

    def __init__(self, client, cfg: LidarConfig, caster: str | None = None) -> None:
        self._p = client
        self.cfg = cfg
        self.caster = caster or cfg.caster
        if self.caster not in LIDAR_CASTERS:
            raise ValueError(f"lidar caster must be one of {', '.join(LIDAR_CASTERS)}, got "
                             f"{self.caster!r}")
        self.angles = -np.pi + np.arange(cfg.beams) * (2 * np.pi / cfg.beams)
        self._dirs = np.stack([np.cos(self.angles), np.sin(self.angles),
                               np.zeros(cfg.beams)], 1)
        self._mount = mount_in_body(cfg.mount)
        self._ray_batch = bind(client, "rayTestBatch")
        self._body = body_ranges(self.angles, cfg.body_returns)

    def true_ranges(self, pos, orn, scene: LidarScene | None = None) -> np.ndarray:
        """Distances to the first hit (inf for no hit within range_max), by ``caster``."""
        origin, rot = _place(pos, orn, *self._mount)
        ends = origin + (self._dirs @ rot.T) * self.cfg.range_max_m
        if self.caster == "analytic" and scene is not None:
            return first_hits(origin, ends, scene) * self.cfg.range_max_m
        hits = self._ray_batch([origin.tolist()] * len(ends), ends.tolist())
        frac = np.array([h[2] if h[0] >= 0 else np.inf for h in hits])
        return frac * self.cfg.range_max_m

    def measured_ranges(self, pos, orn, scene: LidarScene | None = None) -> np.ndarray:
        """What the scanner measures before noise: ``true_ranges`` with mixed pixels at the
        scene's edges, and the car's own parts (inside the blind zone) on their beams."""
        r = self.true_ranges(pos, orn, scene)
        if self.cfg.beam_width_rad > 0:
            origin, rot = _place(pos, orn, *self._mount)
            r = mix_edges(r, self.angles, self.cfg.beam_width_rad / 2,
                          lambda a: self._cast(origin, rot, a, scene))
        return np.minimum(r, self._body)

    def _cast(self, origin: np.ndarray, rot: np.ndarray, angles: np.ndarray,
              scene: LidarScene | None) -> np.ndarray:
        """True ranges along any bearings of the mount frame (a beam's sub-rays): intersected
        with the scene whenever there is one, whatever the caster (sub-rays graze edges, where
        PyBullet's convex casts iterate longest: 15x the time of the analytic intersection)."""
        dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros(len(angles))], 1)
        ends = origin + (dirs @ rot.T) * self.cfg.range_max_m
        if scene is not None:
            return first_hits(origin, ends, scene, uniform=False) * self.cfg.range_max_m
        hits = self._ray_batch([origin.tolist()] * len(ends), ends.tolist())
        return np.array([h[2] if h[0] >= 0 else np.inf for h in hits]) * self.cfg.range_max_m

    def blank(self, t: float) -> LaserScan:
        """A scan with no returns, without casting or drawing noise: for runs in which nothing
        reads the LiDAR (the episode's random stream is then not consumed by it)."""
        cfg = self.cfg
        return LaserScan(t=t, angle_min=float(self.angles[0]),
                         angle_increment=float(2 * np.pi / cfg.beams), range_min=cfg.range_min_m,
                         range_max=cfg.range_max_m, ranges=np.zeros(cfg.beams, np.float32))

    def scan(self, t: float, pos, orn, rng: np.random.Generator,
             scene: LidarScene | None = None) -> LaserScan:
        """One noisy scan; ``rng`` is drawn from identically whatever the caster, and the
        artefacts (body returns, mixed pixels) draw nothing: geometry decides them."""
        cfg = self.cfg
        r = self.measured_ranges(pos, orn, scene)
        body = self._body <= r  # the car's own parts come back from inside the blind zone
        valid = np.isfinite(r)
        noisy = np.where(valid, r, 0.0)
        noisy = noisy + rng.normal(0, 1, cfg.beams) * (cfg.noise_floor_m + cfg.noise_frac * noisy)
        noisy = np.round(noisy / X2_QUANTUM_M) * X2_QUANTUM_M
        noisy = np.where(body, np.clip(noisy, X2_QUANTUM_M, cfg.range_min_m - X2_QUANTUM_M),
                         noisy)
        valid &= ((noisy >= cfg.range_min_m) | body) & (noisy <= cfg.range_max_m)
        valid &= rng.random(cfg.beams) >= cfg.dropout
        ranges = np.where(valid, noisy, 0.0).astype(np.float32)
        return LaserScan(t=t, angle_min=float(self.angles[0]),
                         angle_increment=float(2 * np.pi / cfg.beams),
                         range_min=cfg.range_min_m, range_max=cfg.range_max_m, ranges=ranges)


def body_ranges(angles: np.ndarray, parts) -> np.ndarray:
    """Per beam, the range of the car's own part it hits (inf: none); ``parts`` as
    ``LidarConfig.body_returns``."""
    r = np.full(len(angles), np.inf)
    for bearing, half, dist in parts:
        off = np.abs((angles - bearing + np.pi) % (2 * np.pi) - np.pi)
        r = np.where(off <= half, np.minimum(r, dist), r)
    return r


EDGE_JUMP_M, EDGE_JUMP_FRAC = 0.05, 0.05  # a range step this large is a different surface
SUB_RAYS = 4  # per probed half footprint: the edge's place to 1/8 of the beam's width


def is_other_surface(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Where ranges ``a`` and ``b`` (inf: no return) come from different surfaces: one has a
    return and the other not, or they differ by more than a grazing surface's step."""
    fa, fb = np.isfinite(a), np.isfinite(b)
    with np.errstate(invalid="ignore"):
        step = np.abs(a - b) > EDGE_JUMP_M + EDGE_JUMP_FRAC * np.minimum(a, b)
    return (fa != fb) | (fa & fb & step)


def mix_edges(r: np.ndarray, angles: np.ndarray, half_width: float, cast) -> np.ndarray:
    """Mixed pixels: a beam of footprint [a - half_width, a + half_width] whose footprint
    straddles an edge returns the ranges of both surfaces weighted by the footprint's share on
    each (a triangulation scanner's spot centroid). Only beams next to a range step are probed,
    towards that neighbour, with ``SUB_RAYS`` sub-rays across that half of the footprint in one
    ``cast(bearings)`` (true ranges); the sub-rays on the other surface give its share. Where
    one side has no return the beam keeps its own (a partial spot still reads its surface)."""
    step = np.flatnonzero(is_other_surface(r, np.roll(r, -1)))  # an edge between i and i + 1
    beam = np.concatenate([step, (step + 1) % len(r)])
    if not len(beam):
        return r
    side = np.repeat([1.0, -1.0], len(step))  # each probes towards the other beam of its step
    offsets = half_width * np.arange(1, SUB_RAYS + 1) / SUB_RAYS
    sub = cast((angles[beam, None] + side[:, None] * offsets[None]).ravel()).reshape(
        len(beam), SUB_RAYS)
    beyond = is_other_surface(np.repeat(r[beam], SUB_RAYS), sub.ravel()).reshape(sub.shape)
    far = sub[:, -1]
    keep = beyond[:, -1] & np.isfinite(r[beam]) & np.isfinite(far)
    share = (beyond.sum(axis=1) - 0.5) / (2 * SUB_RAYS)  # of the footprint beyond the edge
    beam, far, share = beam[keep], far[keep], share[keep]
    total, weighted = np.zeros(len(r)), np.zeros(len(r))
    np.add.at(total, beam, share)
    np.add.at(weighted, beam, share * far)
    out = r.copy()
    out[beam] = (1 - total[beam]) * r[beam] + weighted[beam]
    return out


def first_hits(origin: np.ndarray, ends: np.ndarray, scene: LidarScene,
               uniform: bool = True) -> np.ndarray:
    """Fractions along ``origin`` -> ``ends`` (rays, (b, 3)) of the first hit with the scene's
    cylinders, boxes or the ground (inf: none). Each solid is an upright prism: the ray's
    ground track gives an interval (quadratic for a disc, slabs for a box), its height another
    (the solid spans 0..height), and the ray enters where both hold. Only pairs whose bearing
    is within a solid's angular extent are computed (``uniform``: the rays are the equally
    spaced beams of a scan; otherwise any rays, e.g. a beam's sub-rays)."""
    r = ends - origin
    lam = np.full(len(r), np.inf)
    down = r[:, 2] < 0
    lam[down] = np.where(-origin[2] / r[down, 2] <= 1.0, -origin[2] / r[down, 2], np.inf)
    centres = np.concatenate([scene.discs[:, :2], scene.boxes[:, :2]])
    reach = np.concatenate([scene.discs[:, 2], np.hypot(scene.boxes[:, 4], scene.boxes[:, 5])])
    pairs = _bearing_pairs if uniform else _any_bearing_pairs
    beam, solid = pairs(origin, r, centres, reach)
    disc = solid < len(scene.discs)
    for kind, sel in (("disc", disc), ("box", ~disc)):
        b, j = beam[sel], solid[sel] - (0 if kind == "disc" else len(scene.discs))
        if not len(b):
            continue
        rb = r[b]
        if kind == "disc":
            t0, t1, height = _disc_interval(origin, rb, scene.discs[j])
        else:
            t0, t1, height = _box_interval(origin, rb, scene.boxes[j])
        with np.errstate(divide="ignore", invalid="ignore"):
            za, zb = -origin[2] / rb[:, 2], (height - origin[2]) / rb[:, 2]
        flat = rb[:, 2] == 0
        inside = (origin[2] >= 0) & (origin[2] <= height)
        tz0 = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(za, zb))
        tz1 = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(za, zb))
        enter, leave = np.maximum(t0, tz0), np.minimum(t1, tz1)
        ok = (enter <= leave) & (leave >= 0) & (enter <= 1.0)
        np.minimum.at(lam, b[ok], np.maximum(enter[ok], 0.0))
    return lam


def _bearing_pairs(origin: np.ndarray, r: np.ndarray, centres: np.ndarray, reach: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(beam, solid) index pairs whose beam bearing falls within the solid's angular extent as
    seen from the origin (solid: a circle of radius ``reach`` about its centre), padded by one
    and a half beams; every beam for a solid the origin is inside of or close to."""
    n_beams = len(r)
    rel = centres - origin[:2]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    length = float(np.hypot(r[0, 0], r[0, 1]))
    step = 2 * np.pi / n_beams
    first = float(np.arctan2(r[0, 1], r[0, 0]))
    keep = dist - reach <= length
    near = dist <= reach * 1.5 + 1e-9
    half = np.where(near, np.pi, np.arcsin(np.minimum(reach / np.maximum(dist, 1e-12), 1.0)))
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    lo = np.ceil((bearing - half - first) / step - 1.5).astype(np.int64)
    hi = np.floor((bearing + half - first) / step + 1.5).astype(np.int64)
    count = np.where(keep, np.minimum(hi - lo + 1, n_beams), 0)
    solid = np.repeat(np.arange(len(centres)), count)
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    beam = (np.repeat(lo, count) + offset) % n_beams
    return beam, solid


def _any_bearing_pairs(origin: np.ndarray, r: np.ndarray, centres: np.ndarray,
                       reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``_bearing_pairs`` for rays at any bearings: every (ray, solid) pair whose bearings
    differ by at most the solid's angular half extent (plus a margin)."""
    rel = centres - origin[:2]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    length = np.hypot(r[:, 0], r[:, 1])
    half = np.where(dist <= reach * 1.5 + 1e-9, np.pi,
                    np.arcsin(np.minimum(reach / np.maximum(dist, 1e-12), 1.0)))
    diff = np.arctan2(r[:, 1], r[:, 0])[:, None] - np.arctan2(rel[:, 1], rel[:, 0])[None]
    diff = np.abs((diff + np.pi) % (2 * np.pi) - np.pi)
    ok = (diff <= half[None] + 1e-3) & ((dist - reach)[None] <= length[:, None])
    beam, solid = np.nonzero(ok)
    return beam, solid


def _disc_interval(origin: np.ndarray, r: np.ndarray, discs: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each ray's ground track is inside its disc: (enter, leave, solid height)."""
    fx, fy = origin[0] - discs[:, 0], origin[1] - discs[:, 1]
    a = r[:, 0] ** 2 + r[:, 1] ** 2
    b = fx * r[:, 0] + fy * r[:, 1]
    c = fx * fx + fy * fy - discs[:, 2] ** 2
    d = b * b - a * c
    root = np.sqrt(np.maximum(d, 0.0))
    miss = d < 0
    return (np.where(miss, np.inf, (-b - root) / a), np.where(miss, -np.inf, (-b + root) / a),
            discs[:, 3])


def _box_interval(origin: np.ndarray, r: np.ndarray, boxes: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each ray's ground track is inside its box (slab test in the box's frame)."""
    dx, dy = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
    c, s = boxes[:, 2], boxes[:, 3]
    enter, leave = np.full(len(r), -np.inf), np.full(len(r), np.inf)
    for p0, d, h in ((c * dx + s * dy, c * r[:, 0] + s * r[:, 1], boxes[:, 4]),
                     (-s * dx + c * dy, -s * r[:, 0] + c * r[:, 1], boxes[:, 5])):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (-h - p0) / d, (h - p0) / d
        flat = d == 0
        inside = np.abs(p0) <= h
        enter = np.maximum(enter, np.where(flat, np.where(inside, -np.inf, np.inf),
                                           np.minimum(ta, tb)))
        leave = np.minimum(leave, np.where(flat, np.where(inside, np.inf, -np.inf),
                                           np.maximum(ta, tb)))
    return enter, leave, boxes[:, 6]
