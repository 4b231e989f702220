"""The section writer: only the named keys change, comments stay, a backup is left, bad values
leave the profile as it was."""

from __future__ import annotations

import difflib
import errno
import os
import stat

import pytest

from calib.common import CalibError
from calib.profile_edit import edit_text, update_profile
from onboard.profile import load_profile


def changed_lines(before: str, after: str) -> tuple[list[str], list[str]]:
    diff = list(difflib.unified_diff(before.splitlines(), after.splitlines(), lineterm="", n=0))
    removed = [d[1:] for d in diff if d.startswith("-") and not d.startswith("---")]
    added = [d[1:] for d in diff if d.startswith("+") and not d.startswith("+++")]
    return removed, added


def test_existing_keys_change_in_place_and_nothing_else(can_profile):
    before = can_profile.read_text()
    written = update_profile(can_profile, {"vehicle.vesc": {"servo_gain": -0.85,
                                                            "erpm_per_mps": 5200.0}})
    after = can_profile.read_text()
    removed, added = changed_lines(before, after)
    assert sorted(removed) == ["erpm_per_mps = 4614.0", "servo_gain = -0.75"]
    assert sorted(added) == ["erpm_per_mps = 5200.0", "servo_gain = -0.85"]
    assert written.backup.read_text() == before
    assert written.profile.vehicle.vesc.servo_gain == -0.85
    assert load_profile(can_profile).vehicle.vesc.erpm_per_mps == 5200.0


def test_commented_out_settings_are_uncommented_where_they_are(can_profile):
    before = can_profile.read_text()
    update_profile(can_profile, {
        "camera": {"distortion": [-0.2, 0.05, 0.0, 0.0, 0.0]},
        "camera.intrinsics": {"fx": 601.0, "fy": 602.0, "cx": 320.5, "cy": 240.5,
                              "width": 640, "height": 480}})
    after = can_profile.read_text()
    removed, added = changed_lines(before, after)
    assert "# distortion = [-0.28, 0.07, 0.0, 0.0, 0.0]" in removed
    assert "distortion = [-0.2, 0.05, 0.0, 0.0, 0.0]" in added
    assert "# [camera.intrinsics]" in removed and "[camera.intrinsics]" in added
    # each key sits under its own help comment, the block where init put it
    lines = after.splitlines()
    fx = lines.index("fx = 601.0")
    assert lines[fx - 1] == "# focal length along x, pixels"
    assert lines.index("[camera.intrinsics]") < fx < lines.index("[lidar]")
    assert "# pinhole intrinsics from calibration; needed to undistort" in lines
    cam = load_profile(can_profile).camera
    assert cam.intrinsics.fx == 601.0 and cam.distortion == (-0.2, 0.05, 0.0, 0.0, 0.0)
    # everything outside [camera] is byte-identical
    assert before.split("\n[camera]\n")[0] == after.split("\n[camera]\n")[0]
    assert before.split("\n[lidar]\n")[1] == after.split("\n[lidar]\n")[1]


def test_a_new_key_goes_after_its_tables_last_key_not_after_the_next_tables_comment():
    text = "# energy\n[energy]\n# one\nlocal_J = 0.15\n\n# the models\n[models]\nthreads = 1\n"
    out = edit_text(text, {"energy": {"idle_W": 1.25}})
    assert out == ("# energy\n[energy]\n# one\nlocal_J = 0.15\nidle_W = 1.25\n\n# the models\n"
                   "[models]\nthreads = 1\n")


def test_missing_tables_are_added_after_their_parent_and_inline_tables_are_edited():
    text = "[a]\nx = 1\n\n[a.b]\ny = 2\n\n[c]\nz = 3\n"
    out = edit_text(text, {"a.new": {"k": 4}})
    assert out == "[a]\nx = 1\n\n[a.b]\ny = 2\n\n[a.new]\nk = 4\n\n[c]\nz = 3\n"
    inline = "[camera]\nintrinsics = { fx = 1.0, fy = 1.0 }\n"
    out = edit_text(inline, {"camera.intrinsics": {"fx": 2.0}})
    assert "fx = 2.0" in out and out.count("intrinsics") == 1


def test_a_value_the_schema_refuses_leaves_the_profile_as_it_was(can_profile):
    before = can_profile.read_text()
    with pytest.raises(CalibError) as e:
        update_profile(can_profile, {"vehicle.vesc": {"servo_min": 0.9, "servo_max": 0.1}})
    assert "left as it was" in str(e.value) and "servo" in str(e.value)
    assert "\n" not in str(e.value)
    assert can_profile.read_text() == before


def test_backups_never_overwrite_each_other(can_profile):
    a = update_profile(can_profile, {"energy": {"local_J": 0.2}}).backup
    b = update_profile(can_profile, {"energy": {"local_J": 0.3}}).backup
    assert a != b and a.exists() and b.exists()
    assert "local_J = 0.2" in b.read_text()


def test_broken_toml_is_one_clear_line(tmp_path):
    p = tmp_path / "car.toml"
    p.write_text("[energy\nlocal_J = 1\n")
    with pytest.raises(CalibError) as e:
        update_profile(p, {"energy": {"local_J": 0.2}})
    assert "not valid TOML" in str(e.value)
    assert p.read_text() == "[energy\nlocal_J = 1\n"


# -- what would corrupt a profile is refused; a failed write leaves nothing behind -------------


def folder_state(profile) -> tuple[list[str], str, int]:
    """Every name in the profile's folder, the profile's text and its mode bits."""
    names = sorted(p.name for p in profile.parent.iterdir())
    return names, profile.read_text(), stat.S_IMODE(profile.stat().st_mode)


def test_a_read_only_profile_is_refused_not_replaced(can_profile):
    os.chmod(can_profile, 0o444)
    before = folder_state(can_profile)
    with pytest.raises(CalibError) as e:
        update_profile(can_profile, {"energy": {"local_J": 0.2}})
    assert "read-only (mode 0444)" in str(e.value) and "chmod u+w" in str(e.value)
    assert folder_state(can_profile) == before  # no backup, no temporary file, same bytes


@pytest.mark.parametrize("mode", [0o600, 0o640])
def test_mode_and_owner_are_kept(can_profile, mode):
    os.chmod(can_profile, mode)
    os.chown(can_profile, 4321, 4322)  # the suite runs as root here: a profile of someone else
    written = update_profile(can_profile, {"energy": {"local_J": 0.2}})
    st = can_profile.stat()
    assert stat.S_IMODE(st.st_mode) == mode
    assert (st.st_uid, st.st_gid) == (4321, 4322)
    assert stat.S_IMODE(written.backup.stat().st_mode) == mode  # the backup is no more open
    assert load_profile(can_profile).energy.local_J == 0.2


def fail_with(errno_: int):
    def fail(*args, **kwargs):
        raise OSError(errno_, os.strerror(errno_))
    return fail


@pytest.mark.parametrize("where, errno_", [("fsync", errno.ENOSPC), ("replace", errno.EACCES)])
def test_a_failed_write_leaves_no_backup_or_temporary_file(can_profile, monkeypatch, where,
                                                          errno_):
    """The disk fills while the new text is written, or the rename is refused: one line, the
    profile untouched, nothing new in its folder."""
    before = folder_state(can_profile)
    monkeypatch.setattr(os, where, fail_with(errno_))
    with pytest.raises(CalibError) as e:
        update_profile(can_profile, {"energy": {"local_J": 0.2}})
    monkeypatch.undo()
    assert f"cannot write {can_profile}" in str(e.value) and "left as it was" in str(e.value)
    assert os.strerror(errno_) in str(e.value)
    assert folder_state(can_profile) == before


def test_a_refused_value_leaves_no_backup(can_profile):
    before = folder_state(can_profile)
    with pytest.raises(CalibError):
        update_profile(can_profile, {"vehicle.vesc": {"servo_min": 0.9, "servo_max": 0.1}})
    assert folder_state(can_profile) == before
