"""offboard dataset --from-mcap: drives recorded with the car's own recorder become a dataset
with the agent's preprocessing, labels aligned by the recovered command lag, drops counted, a
split by drive, and bad recordings named while the rest converts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.profile_edit import update_profile
from offboard.cli import main
from offboard.dataset import DrivingDataset, load_episode, read_manifest, split_episodes
from offboard.mcap_dataset import (
    EPISODE_FRAMES,
    camera_messages,
    estimate_lag,
    jpeg_of,
    preprocess_for,
    read_drive,
)
from onboard.profile import init_profile, load_profile
from tests.offboard.mcap_drives import CAPTURE, TICK_S, DriveSpec, record_drive

INTRINSICS = {"fx": 130.0, "fy": 131.0, "cx": 81.0, "cy": 59.0, "width": CAPTURE[0],
              "height": CAPTURE[1]}
DISTORTION = [-0.25, 0.06, 0.0, 0.0, 0.0]


@pytest.fixture(scope="module")
def profile(tmp_path_factory) -> Path:
    """A calibrated car: intrinsics and distortion at the 160x120 capture size."""
    path = init_profile(tmp_path_factory.mktemp("car") / "car", "mavlink")
    update_profile(path, {"camera": {"distortion": DISTORTION}, "camera.intrinsics": INTRINSICS})
    return path


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> dict[str, tuple[Path, DriveSpec]]:
    folder = tmp_path_factory.mktemp("drives")
    specs = {
        "lag100": DriveSpec(seconds=26, lag_s=0.1, seed=1, stop=(8.0, 12.0),
                            estop=(14.0, 17.0), disarmed=(19.0, 21.0)),
        "lag0": DriveSpec(seconds=20, lag_s=0.0, seed=2, stop=None),
        "lag200": DriveSpec(seconds=20, lag_s=0.2, seed=3, stop=None),
        "lag130": DriveSpec(seconds=32, lag_s=0.13, seed=4, stop=None),
    }
    return {name: (folder / f"{name}.mcap", record_drive(folder / f"{name}.mcap", spec))
            for name, spec in specs.items()}


def convert_cli(capsys, *argv) -> tuple[int, dict | None, list[str]]:
    code = main(["dataset", *[str(a) for a in argv], "--no-progress", "--json"])
    out, err = capsys.readouterr()
    return code, json.loads(out) if code == 0 else None, err.strip().splitlines()


def test_an_injected_command_lag_is_recovered_within_one_frame(drives, profile):
    car = load_profile(profile).car
    for name in ("lag100", "lag0", "lag200", "lag130"):
        path, spec = drives[name]
        lag = estimate_lag(read_drive(path), car.yaw_rate)
        assert abs(lag.lag_s - spec.lag_s) <= TICK_S, (name, lag)
        # the steering -> yaw rate and the speed command -> speed channels each find it
        assert abs(lag.yaw_lag_s - spec.lag_s) <= TICK_S, (name, lag)
        assert abs(lag.speed_lag_s - spec.lag_s) <= TICK_S, (name, lag)
        assert not lag.at_edge


def test_labels_are_the_commands_executed_at_each_frame(drives, profile, tmp_path, capsys):
    """130 ms: between two commands (20 Hz), so the label of every frame is one command."""
    path, spec = drives["lag130"]
    code, report, err = convert_cli(capsys, "--from-mcap", path, "--profile", profile, "--out",
                                    tmp_path / "ds", "--val-frac", 0)
    assert code == 0, err
    assert abs(report["drives"][0]["lag_ms"] - 130.0) <= TICK_S * 1e3
    manifest = read_manifest(tmp_path / "ds")
    rows = [load_episode(tmp_path / "ds", e) for e in manifest["episodes"]]
    t = np.concatenate([r["t"] for r in rows])
    actions = np.concatenate([r["actions"] for r in rows])
    scale = np.array([manifest["action"]["steering_max_rad"], manifest["action"]["speed_max_mps"]])
    truth = spec.truth["executed"][np.round((t - spec.t0) / TICK_S).astype(int)]
    expected = np.column_stack([np.clip(truth[:, 0] / scale[0], -1, 1),
                                np.clip(truth[:, 1] / scale[1], 0, 1)])
    assert np.allclose(actions, expected, atol=1e-6)
    # the command recorded at the frame's own time would be wrong on most frames
    issued = spec.truth["plan"][np.round((t - spec.t0) / TICK_S).astype(int)]
    assert np.mean(np.abs(issued[:, 0] / scale[0] - actions[:, 0]) > 1e-6) > 0.5


def test_a_given_lag_on_the_command_period_labels_with_the_command_stamped_then(drives, profile,
                                                                              tmp_path, capsys):
    """--lag-ms 100 with commands every 50 ms: a frame's label is the command recorded exactly
    100 ms before it, though both stamps are rounded to nanoseconds."""
    path, spec = drives["lag100"]
    code, report, _ = convert_cli(capsys, "--from-mcap", path, "--profile", profile, "--out",
                                  tmp_path / "ds", "--val-frac", 0, "--lag-ms", 100)
    assert code == 0
    manifest = read_manifest(tmp_path / "ds")
    rows = [load_episode(tmp_path / "ds", e) for e in manifest["episodes"]]
    t = np.concatenate([r["t"] for r in rows])
    steering = np.concatenate([r["actions"] for r in rows])[:, 0]
    k = np.round((t - spec.t0) / TICK_S).astype(int)
    expected = spec.truth["executed"][k, 0] / manifest["action"]["steering_max_rad"]
    assert np.allclose(steering, np.clip(expected, -1, 1), atol=1e-6)


def test_standstill_estop_and_disarmed_stretches_are_dropped_and_counted(drives, profile,
                                                                         tmp_path, capsys):
    path, spec = drives["lag100"]
    code, report, _ = convert_cli(capsys, "--from-mcap", path, "--profile", profile, "--out",
                                  tmp_path / "ds", "--val-frac", 0)
    assert code == 0
    dropped = report["drives"][0]["dropped"]
    assert dropped["estop"] == 60 and dropped["disarmed"] == 40  # 3 s and 2 s at 20 Hz
    assert 50 <= dropped["stationary"] <= 80  # commanded 0 for 4 s; rolls to a stop first
    assert report["dropped"]["estop"] == 60 and set(report["dropped"]) >= set(dropped)
    t = np.concatenate([load_episode(tmp_path / "ds", e)["t"]
                        for e in read_manifest(tmp_path / "ds")["episodes"]]) - spec.t0
    for lo, hi in ((9.0, 12.0), (14.0, 17.0), (19.0, 21.0)):
        assert not np.any((t >= lo) & (t < hi - 1e-6)), (lo, hi)
    assert np.any((t > 12.5) & (t < 13.5))  # driving again after the stop
    kept = report["drives"][0]["frames"]
    assert kept + sum(dropped.values()) == report["drives"][0]["frames_recorded"] == 520
    assert (tmp_path / "ds" / "report.png").stat().st_size > 5000
    hist = report["histograms"]["speed_mps"]
    assert sum(hist["counts"]) == kept and len(hist["edges"]) == len(hist["counts"]) + 1


def test_the_split_is_by_drive_and_train_policies_reads_it(drives, profile, tmp_path, capsys):
    paths = [drives[n][0] for n in ("lag100", "lag0", "lag200", "lag130")]
    code, report, _ = convert_cli(capsys, "--from-mcap", *paths, "--profile", profile, "--out",
                                  tmp_path / "ds", "--val-frac", 0.25, "--seed", 3)
    assert code == 0
    manifest = read_manifest(tmp_path / "ds")
    by_drive: dict[int, set[str]] = {}
    for e in manifest["episodes"]:
        by_drive.setdefault(e["drive"], set()).add(e["split"])
        assert e["steps"] <= EPISODE_FRAMES
    assert all(len(s) == 1 for s in by_drive.values())  # never split inside a drive
    assert sorted(next(iter(s)) for s in by_drive.values()).count("val") == 1
    assert max(len([e for e in manifest["episodes"] if e["drive"] == d]) for d in by_drive) > 1
    train, val = split_episodes(manifest["episodes"], 0.5, seed=9)  # the drives' split stays
    assert {manifest["episodes"][i]["split"] for i in val} == {"val"}
    assert len(train) + len(val) == len(manifest["episodes"])
    assert report["split"]["train"] + report["split"]["val"] == report["frames"]
    ds = DrivingDataset(tmp_path / "ds", train)
    assert ds.images.shape[1:] == (96, 96, 3) and len(ds) == report["split"]["train"]


def test_frames_get_the_agents_own_camera_processing(drives, profile, tmp_path):
    """The converter's frame = the agent's Camera processing of the same captured frame."""
    from onboard.sensors.camera import open_camera

    path, _ = drives["lag0"]
    message = next(iter(camera_messages(path)))
    raw = cv2.imdecode(np.frombuffer(jpeg_of(message), np.uint8), cv2.IMREAD_COLOR)
    video = tmp_path / "one.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, CAPTURE)
    writer.write(raw)
    writer.release()
    prof = load_profile(profile)
    cfg = prof.camera.model_copy(update={"source": str(video)})
    camera = open_camera(cfg)
    try:
        agent = camera.process(raw)
    finally:
        camera.close()
    pre = preprocess_for(prof, (96, 96))
    ours = pre(message)
    assert ours.shape == (96, 96, 3) and np.array_equal(ours, agent)
    plain = cv2.cvtColor(cv2.resize(raw, (96, 96), interpolation=cv2.INTER_AREA),
                         cv2.COLOR_BGR2RGB)
    assert np.abs(ours.astype(int) - plain).mean() > 5  # the lens was undistorted


def test_bad_recordings_are_one_line_each_and_the_rest_converts(drives, tmp_path, profile,
                                                                capsys):
    good, _ = drives["lag0"]
    cut = tmp_path / "cut.mcap"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    no_pose = tmp_path / "no_pose.mcap"
    record_drive(no_pose, DriveSpec(seconds=4, pose=False))
    no_camera = tmp_path / "no_camera.mcap"
    record_drive(no_camera, DriveSpec(seconds=4, camera=False))
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a recording\n")
    code, report, err = convert_cli(capsys, "--from-mcap", cut, no_pose, good, no_camera,
                                    not_mcap, tmp_path / "missing.mcap", "--profile", profile,
                                    "--out", tmp_path / "ds")
    assert code == 0
    assert len(err) == 5 and all(line.startswith("error: ") for line in err), err
    assert "Traceback" not in "\n".join(err)
    said = dict(zip([cut, no_pose, no_camera, not_mcap, tmp_path / "missing.mcap"], err,
                    strict=True))
    assert f"{cut}: truncated" in said[cut] and "mcap recover" in said[cut]
    assert f"{no_pose}: no odometry on /pose" in said[no_pose]
    assert f"{no_camera}: no camera frames on /camera" in said[no_camera]
    assert f"{not_mcap}: not an MCAP file" in said[not_mcap]
    assert "no such file" in said[tmp_path / "missing.mcap"]
    assert [d["file"] for d in report["drives"]] == [str(good)]
    assert len(report["failed"]) == 5 and report["frames"] > 300
    # nothing convertible at all: the same lines, then one saying so, exit 2
    code, _, err = convert_cli(capsys, "--from-mcap", cut, no_camera, "--profile", profile,
                               "--out", tmp_path / "none")
    assert code == 2 and len(err) == 3 and "no drive converted (2 tried)" in err[-1]


def test_a_folder_is_searched_and_an_existing_dataset_is_not_overwritten(drives, profile,
                                                                         tmp_path, capsys):
    folder = tmp_path / "runs" / "20261220-101500"
    folder.mkdir(parents=True)
    shutil.copy(drives["lag0"][0], folder / "run.mcap")
    code, report, _ = convert_cli(capsys, "--from-mcap", tmp_path / "runs", "--profile", profile,
                                  "--out", tmp_path / "ds", "--lag-ms", 130)
    assert code == 0 and report["drives"][0]["lag_ms"] == 130.0
    code, _, err = convert_cli(capsys, "--from-mcap", tmp_path / "runs", "--profile", profile,
                               "--out", tmp_path / "ds")
    assert code == 2 and "already holds a dataset" in err[-1]
    with pytest.raises(SystemExit) as e:  # argparse's own exit, as for every offboard command
        convert_cli(capsys, "--from-mcap", tmp_path / "runs", "--profile", profile, "--out",
                    tmp_path / "x", "--lag-ms", "soon")
    assert e.value.code == 2 and "auto or milliseconds" in capsys.readouterr().err
