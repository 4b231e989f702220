"""The twin's appearance: one record of ranges, named fixed looks, the camera's own stream."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from sim.appearance import FrameLook, camera_rng, twin_of_profile  # noqa: E402
from sim.config import (  # noqa: E402
    APPEARANCES,
    RANDOMIZED,
    WEATHER,
    AppearanceRanges,
    ConfigError,
    TwinConfig,
    appearance_named,
)
from sim.world import TwinWorld, episode_rng  # noqa: E402

from .conftest import straight_route  # noqa: E402

PEOPLE = 6


def reset(appearance: AppearanceRanges, seed: int):
    world = TwinWorld(TwinConfig(appearance=appearance))
    try:
        obs = world.reset(seed, straight_route(), PEOPLE)
        return obs, world.camera.light, world.camera.cfg
    finally:
        world.close()


def test_the_weather_draws_what_the_twin_always_drew():
    """Same draws, same order as before the ranges existed (so old seeds keep their looks)."""
    from sim.bullet import BulletClient
    from sim.sensors import Camera

    client = BulletClient()
    try:
        cam = Camera(client, TwinConfig().camera)
        cam.randomize(np.random.default_rng(5), WEATHER, camera_rng(5))
    finally:
        client.disconnect()
    rng = np.random.default_rng(5)
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.4)
    colour = rng.uniform(0.75, 1.0, 3)
    ambient, diffuse, specular = (rng.uniform(0.35, 0.75), rng.uniform(0.25, 0.65),
                                  rng.uniform(0.0, 0.2))
    np.testing.assert_allclose(cam.light["lightDirection"],
                               [np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    np.testing.assert_allclose(cam.light["lightColor"], colour)
    assert (cam.light["lightAmbientCoeff"], cam.light["lightDiffuseCoeff"],
            cam.light["lightSpecularCoeff"]) == (ambient, diffuse, specular)
    assert not cam.look.changes_frames and cam.cfg == TwinConfig().camera


def test_a_named_look_changes_the_frame_but_not_the_episode():
    """Dusk is darker; its crowd, LiDAR noise and odometry are the weather's for the same seed."""
    plain, _, _ = reset(WEATHER, 3)
    dusk, light, _ = reset(appearance_named("dusk"), 3)
    assert light["lightColor"] == [1.0, 0.55, 0.3]
    assert dusk.image.rgb.mean() < 0.7 * plain.image.rgb.mean()
    np.testing.assert_array_equal(dusk.scan.ranges, plain.scan.ranges)  # the same noise draws
    assert dusk.truth == plain.truth


def drive(appearance: AppearanceRanges, seed: int, ticks: int = 4) -> list:
    from sim.types import Command

    world = TwinWorld(TwinConfig(appearance=appearance))
    try:
        out = [world.reset(seed, straight_route(), PEOPLE)]
        out += [world.step(Command(steering_rad=0.05, speed_mps=1.0)).obs for _ in range(ticks)]
        return out
    finally:
        world.close()


def test_frame_noise_does_not_move_the_episodes_own_noise():
    """The noisy look draws per frame from the camera's stream: LiDAR and odometry noise and the
    crowd of a seed stay those of the weather, tick after tick."""
    plain, noisy = drive(WEATHER, 6), drive(appearance_named("noisy"), 6)
    for a, b in zip(plain, noisy, strict=True):
        np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
        assert a.odom == b.odom and a.truth == b.truth
        assert np.abs(a.image.rgb.astype(int) - b.image.rgb).mean() > 5


def test_randomized_looks_are_deterministic_per_seed_and_vary_across_seeds():
    a, light_a, cam_a = reset(RANDOMIZED, 4)
    b, light_b, cam_b = reset(RANDOMIZED, 4)
    c, light_c, cam_c = reset(RANDOMIZED, 5)
    np.testing.assert_array_equal(a.image.rgb, b.image.rgb)
    assert light_a == light_b and cam_a == cam_b
    assert not np.array_equal(a.image.rgb, c.image.rgb) and cam_a != cam_c
    base = TwinConfig().camera
    for cam in (cam_a, cam_c):
        assert abs(cam.fov_deg - base.fov_deg) <= 5.0
        assert abs(cam.mount.pitch - base.mount.pitch) <= 0.05
    assert camera_rng(4).random() != episode_rng(4).random()


def test_frame_look_exposure_blur_and_noise():
    rng = np.random.default_rng(0)
    flat = np.full((64, 64, 3), 100, np.uint8)
    assert FrameLook(exposure=1.5).apply(flat, rng).mean() == pytest.approx(150, abs=0.6)
    assert FrameLook(exposure=3.0).apply(flat, rng).max() == 255  # clipped, not wrapped
    noisy = FrameLook(noise_std=0.04).apply(flat, rng).astype(float)
    assert noisy.std() == pytest.approx(0.04 * 255, rel=0.1)
    edge = np.zeros((64, 64, 3), np.uint8)
    edge[:, 32:] = 200
    blurred = FrameLook(blur_sigma_px=2.0).apply(edge, rng)
    assert 20 < blurred[0, 31, 0] < 180 and blurred[0, 0, 0] == 0
    assert FrameLook().apply(edge, rng) is edge  # the weather: frames untouched


def test_unknown_appearance_is_one_clear_error_listing_the_known(capsys):
    with pytest.raises(ConfigError, match="unknown appearance 'fog'; known: dusk, overexposed"):
        appearance_named("fog")
    from sim.cli import main

    assert main(["run", "--appearance", "fog", "--episodes", "1", "--no-progress"]) != 0
    err = capsys.readouterr().err
    assert "unknown appearance 'fog'" in err and ", ".join(APPEARANCES) in err


def test_ranges_are_validated():
    with pytest.raises(ConfigError, match="exposure"):
        AppearanceRanges(exposure=(1.2, 0.8))
    with pytest.raises(ConfigError, match="light_colour"):
        AppearanceRanges(light_colour=((0.9, 0.5, 0.5), (0.8, 1.0, 1.0)))
    with pytest.raises(ConfigError, match="floor_patches"):
        AppearanceRanges(floor_patches=(3, 3))


def test_every_named_look_lies_outside_the_randomized_ranges_somewhere():
    """Unseen: no named look is a point the randomized training could have drawn."""
    for name, look in APPEARANCES.items():
        outside = [f for f, (lo, _) in vars(look).items()
                   if np.any(np.asarray(lo) < np.asarray(getattr(RANDOMIZED, f)[0]))
                   or np.any(np.asarray(lo) > np.asarray(getattr(RANDOMIZED, f)[1]))]
        assert outside, name


def test_the_twin_takes_fov_and_mounts_from_a_calibrated_profile(tmp_path: Path):
    from calib.profile_edit import update_profile
    from firmware_bridge.geometry import Mount
    from onboard.profile import init_profile, load_profile

    path = init_profile(tmp_path / "car", "mavlink")
    update_profile(path, {"camera.intrinsics": {"fx": 500.0, "fy": 520.0, "cx": 320.0,
                                                "cy": 240.0, "width": 640, "height": 480}})
    profile = load_profile(path)
    cfg = twin_of_profile(replace(TwinConfig(), appearance=RANDOMIZED), profile)
    assert cfg.camera.fov_deg == pytest.approx(np.degrees(2 * np.arctan(240 / 520)))
    assert cfg.camera.mount == Mount(**profile.car.camera_mount.model_dump())
    assert cfg.appearance == RANDOMIZED


def test_sim_serve_drives_the_twin_under_a_named_look():
    """The car's twin (``sim serve --appearance``) takes the same looks as ``sim run``, so
    on-car fine-tuning can be measured under a look the warm start never saw."""
    import argparse

    from sim.args import add_world_args, world_config
    from sim.serve import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    add_world_args(p)
    cfg = world_config(p.parse_args(["--appearance", "dusk"]))
    assert cfg.appearance == APPEARANCES["dusk"] and cfg.randomize
    assert world_config(p.parse_args([])).appearance == TwinConfig().appearance
