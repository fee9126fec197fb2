"""The calibration file: round trip, and clear errors for corrupt, old and mismatched files."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.boards import default_table_board
from calibration.camera import CameraIntrinsics, look_at
from calibration.store import (
    CALIBRATION_VERSION,
    Calibration,
    CalibrationCorruptError,
    CalibrationFileError,
    CalibrationMismatchError,
    CalibrationVersionError,
    TableBoard,
    load_calibration,
    load_intrinsics,
    save_calibration,
    save_intrinsics,
)
from policies.robot import RobotModel, ServoSpec, load_robot


def _full(model: RobotModel) -> Calibration:
    cam = CameraIntrinsics(551.2, 552.8, 318.4, 241.9, 640, 480, (-0.1, 0.02, 0.001, 0.0, 0.0))
    servos = tuple(replace(s, zero_ticks=2000 + i, direction=-1 if i == 1 else 1)
                   for i, s in enumerate(model.servos))
    return (Calibration.empty(model)
            .with_step("servos", "done", servo_map=servos, servo_report={"q_ref_deg": [0] * 4})
            .with_step("intrinsics", "done", camera=cam, camera_report={"rms_px": 0.12})
            .with_step("extrinsics", "done", T_base_cam=look_at([0.4, -0.3, 0.5], [0.2, 0, 0]),
                       extrinsics_report={"residual_mm": 0.3},
                       table_board=TableBoard(default_table_board(), np.eye(4))))


def _rewrite(path: Path, edit) -> None:  # type: ignore[no-untyped-def]
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_round_trip(tmp_path: Path, arm4: RobotModel) -> None:
    cal = _full(arm4)
    p = save_calibration(tmp_path / "c.json", cal)
    got = load_calibration(p, arm4)
    assert got.camera == cal.camera
    np.testing.assert_array_equal(got.T_base_cam, cal.T_base_cam)
    assert got.servo_map == cal.servo_map
    assert all(isinstance(s, ServoSpec) for s in got.servo_map or ())
    assert got.table_board is not None and got.table_board.board == default_table_board()
    assert got.steps == {"servos": "done", "intrinsics": "done", "extrinsics": "done",
                         "marker": "pending", "check": "pending"}
    assert got.warnings == ()
    data = json.loads(p.read_text())
    assert data["version"] == CALIBRATION_VERSION and data["checksum"].startswith("sha256:")
    assert data["robot"]["servo_models"] == ["feetech/sts3215"] * 4


def test_partial_calibration_has_no_defaults(tmp_path: Path, arm4: RobotModel) -> None:
    p = save_calibration(tmp_path / "c.json", Calibration.empty(arm4))
    got = load_calibration(p, arm4)
    assert got.camera is None and got.T_base_cam is None and got.servo_map is None
    with pytest.raises(CalibrationFileError, match="no camera intrinsics"):
        got.require_camera()


@pytest.mark.parametrize("edit, error, match", [
    pytest.param(lambda d: d["camera"].__setitem__("fx", 600.0), CalibrationCorruptError,
                 "checksum mismatch", id="edited-value"),
    pytest.param(lambda d: d.pop("checksum"), CalibrationCorruptError, "checksum",
                 id="no-checksum"),
    pytest.param(lambda d: d.__setitem__("format", "something"), CalibrationCorruptError,
                 "not a calibration file", id="wrong-format"),
], )
def test_corrupt_files(tmp_path: Path, arm4: RobotModel, edit, error, match) -> None:  # type: ignore[no-untyped-def]
    p = save_calibration(tmp_path / "c.json", _full(arm4))
    _rewrite(p, edit)
    with pytest.raises(error, match=match):
        load_calibration(p, arm4)


def test_truncated_and_missing_files(tmp_path: Path, arm4: RobotModel) -> None:
    p = save_calibration(tmp_path / "c.json", _full(arm4))
    p.write_text(p.read_text()[:200])
    with pytest.raises(CalibrationCorruptError, match="not valid JSON"):
        load_calibration(p, arm4)
    with pytest.raises(CalibrationFileError, match="does not exist"):
        load_calibration(tmp_path / "nope.json", arm4)


def _resign(data: dict) -> None:  # type: ignore[type-arg]
    """Recompute the checksum, as a file written by another version would carry."""
    import hashlib

    body = {k: v for k, v in data.items() if k != "checksum"}
    canon = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    data["checksum"] = "sha256:" + hashlib.sha256(canon).hexdigest()


@pytest.mark.parametrize("version, match", [(0, "older"), (CALIBRATION_VERSION + 1, "newer")])
def test_other_versions(tmp_path: Path, arm4: RobotModel, version: int, match: str) -> None:
    p = save_calibration(tmp_path / "c.json", _full(arm4))

    def edit(d: dict) -> None:  # type: ignore[type-arg]
        d["version"] = version
        _resign(d)

    _rewrite(p, edit)
    with pytest.raises(CalibrationVersionError, match=match):
        load_calibration(p, arm4)


def test_missing_field_is_named(tmp_path: Path, arm4: RobotModel) -> None:
    p = save_calibration(tmp_path / "c.json", _full(arm4))

    def edit(d: dict) -> None:  # type: ignore[type-arg]
        del d["extrinsics"]["T_base_cam"]
        _resign(d)

    _rewrite(p, edit)
    with pytest.raises(CalibrationCorruptError, match="T_base_cam"):
        load_calibration(p, arm4)


def test_other_robot_or_other_servos_are_refused(tmp_path: Path, arm4: RobotModel) -> None:
    p = save_calibration(tmp_path / "c.json", _full(arm4))
    with pytest.raises(CalibrationMismatchError, match="for robot 'arm4', not 'arm7'"):
        load_calibration(p, load_robot("arm7"))
    other = replace(arm4, servos=tuple(replace(s, model="scs0009") for s in arm4.servos))
    with pytest.raises(CalibrationMismatchError, match="servos"):
        load_calibration(p, other)
    changed = replace(arm4, sha256="0" * 64)
    assert any("changed" in w for w in load_calibration(p, changed).warnings)


def test_intrinsics_file(tmp_path: Path, arm4: RobotModel) -> None:
    cam = CameraIntrinsics(500.0, 501.0, 320.0, 240.0, 640, 480, (0.1, 0.0, 0.0, 0.0, 0.0))
    p = save_intrinsics(tmp_path / "i.json", cam, {"rms_px": 0.2})
    assert load_intrinsics(p) == (cam, {"rms_px": 0.2})
    full = save_calibration(tmp_path / "c.json", _full(arm4))
    assert load_intrinsics(full)[0] == _full(arm4).camera


@settings(max_examples=25, deadline=None)
@given(st.floats(100, 2000), st.floats(100, 2000), st.floats(0, 640), st.floats(0, 480),
       st.lists(st.floats(-1, 1), min_size=4, max_size=8),
       st.lists(st.integers(0, 4095), min_size=4, max_size=4))
def test_round_trip_property(tmp_path_factory: pytest.TempPathFactory, fx: float, fy: float,
                             cx: float, cy: float, dist: list[float], zeros: list[int]) -> None:
    model = load_robot("arm4")
    cam = CameraIntrinsics(fx, fy, cx, cy, 640, 480, tuple(dist))
    servos = tuple(replace(s, zero_ticks=z) for s, z in zip(model.servos, zeros, strict=True))
    cal = (Calibration.empty(model).with_step("intrinsics", "done", camera=cam)
           .with_step("servos", "done", servo_map=servos))
    p = save_calibration(tmp_path_factory.mktemp("h") / "c.json", cal)
    got = load_calibration(p, model)
    assert got.camera == cam and got.servo_map == servos


def test_file_from_before_the_marker_still_loads(arm4: RobotModel, tmp_path: Path) -> None:
    """The shipped mock calibration as it was before the marker step existed (a copy): reads
    as no marker, its steps without one, and is written back byte-for-byte the same body."""
    old = Path(__file__).parent / "data" / "arm4-mock-before-marker.json"
    cal = load_calibration(old, arm4)
    assert cal.marker is None and "marker" not in cal.steps
    with pytest.raises(CalibrationFileError, match="no tool marker"):
        cal.require_marker()
    again = save_calibration(tmp_path / "again.json", cal)
    assert "marker" not in json.loads(again.read_text())
    assert json.loads(again.read_text())["checksum"] == json.loads(old.read_text())["checksum"]


def test_marker_round_trip_and_bad_marker_refused(arm4: RobotModel, tmp_path: Path) -> None:
    from calibration.marker import ToolMarker

    T = look_at([0.0, 0.02, 0.0], [0.0, 0.05, 0.0], up=(1.0, 0.0, 0.0))
    marker = ToolMarker("4X4_50", 42, 0.03, T)
    cal = _full(arm4).with_step("marker", "done", marker=marker,
                                marker_report={"views": 12, "rms_px": 0.2})
    p = save_calibration(tmp_path / "m.json", cal)
    got = load_calibration(p, arm4)
    assert got.marker == marker and got.marker_report["views"] == 12
    assert got.steps["marker"] == "done"
    _rewrite(p, lambda d: d["marker"].__setitem__("id", 99))
    data = json.loads(p.read_text())
    body = {k: v for k, v in data.items() if k != "checksum"}
    import hashlib

    data["checksum"] = "sha256:" + hashlib.sha256(json.dumps(
        body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    p.write_text(json.dumps(data))
    with pytest.raises(CalibrationCorruptError, match=r"marker: marker id must be an integer "
                                                      r"0..49 of 4X4_50, got 99"):
        load_calibration(p, arm4)
