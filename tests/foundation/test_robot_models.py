"""Robot files: the built-in tables, and validation errors that name the bad field."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from policies.robot import RobotModelError, builtin_robots, load_robot, robot_from_dict
from policies.targets import target_pose_for_block


def test_builtins() -> None:
    assert builtin_robots() == ["arm4", "arm7", "so101"]
    arm7, arm4 = load_robot("arm7"), load_robot("arm4")
    assert arm7.n_joints == 7 and arm4.n_joints == 4
    assert [round(math.degrees(r.alpha)) for r in arm7.dh] == [0, 90, -90, 90, -90, 90, -90]
    assert [r.d for r in arm7.dh] == [0.2039, 0, 0.2912, 0, 0.3236, 0, 0.0606]
    assert arm7.tool.d == 0.1006
    assert [r.a for r in arm4.dh] == [0, 0.0025, 0.081, 0.0775]
    assert arm4.tool.a == 0.126
    # default servo map: ids 1..n in joint order, centre tick is joint zero
    assert [s.id for s in arm4.servos] == [1, 2, 3, 4]
    assert all(s.zero_ticks == 2048 and s.direction == 1 for s in arm4.servos)
    assert arm4.sha256 and arm4.sha256 != arm7.sha256


def _arm4_dict() -> dict[str, Any]:
    text = (Path(__file__).parents[2] / "policies" / "robots" / "arm4.yaml").read_text()
    data: dict[str, Any] = yaml.safe_load(text)
    return data


def _mutated(edit: Any) -> dict[str, Any]:
    data = copy.deepcopy(_arm4_dict())
    edit(data)
    return data


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        pytest.param(lambda d: d["dh"].pop(), r"'joints' has 4 entries but 'dh' has 3", id="missing-row"),
        pytest.param(lambda d: d["dh"][1].pop("a"), r"dh\[1\]: missing field", id="row-missing-a"),
        pytest.param(lambda d: d["joints"][2].update(lower=100, upper=50),
                     r"joints\[2\]\.lower/upper: min .* > max", id="limit-min-gt-max"),
        pytest.param(lambda d: d.update(colour="red"), r"unknown key\(s\) \['colour'\]", id="unknown-key"),
        pytest.param(lambda d: d["joints"][0].update(speed=3), r"joints\[0\]: unknown key", id="unknown-joint-key"),
        pytest.param(lambda d: d["units"].update(angle="grad"), r"units\.angle is 'grad'", id="wrong-angle-unit"),
        pytest.param(lambda d: d["units"].update(length="inch"), r"units\.length is 'inch'", id="wrong-length-unit"),
        pytest.param(lambda d: d.update(format="fkdrl-robot/0"), r"format is 'fkdrl-robot/0'", id="old-format"),
        pytest.param(lambda d: d["home"].append(0), r"'home' must list 4", id="home-length"),
        pytest.param(lambda d: d.update(home=[0, 0, 170, 0]), r"home\[2\].*outside joint 'elbow'", id="home-outside"),
        pytest.param(lambda d: d["workspace"].update(x=[0.3, 0.1]), r"workspace\.x: min", id="workspace-inverted"),
        pytest.param(lambda d: d["dh"][0].update(d="0.04"), r"dh\[0\]\.d: expected a number", id="string-number"),
        pytest.param(lambda d: d["servos"].update(map=[{"joint": "base_yaw", "id": 1}]),
                     r"servos\.map must have one entry per joint", id="servo-map-short"),
        pytest.param(lambda d: d.update(derived_from={"robot": "arm4", "sha256": "abc"}),
                     r"derived_from\.sha256 must be 64 lowercase hex", id="derived-short-sha"),
        pytest.param(lambda d: d.update(derived_from={"sha256": "0" * 64}),
                     r"derived_from: missing field\(s\) \['robot'\]", id="derived-no-robot"),
        pytest.param(lambda d: d.update(derived_from={"robot": "arm4", "sha256": "0" * 64,
                                                      "samples": 0}),
                     r"derived_from\.samples must be a positive integer", id="derived-samples"),
        pytest.param(lambda d: d.update(derived_from={"robot": "arm4", "sha256": "0" * 64,
                                                      "when": "today"}),
                     r"derived_from: unknown key\(s\) \['when'\]", id="derived-unknown-key"),
    ],
)
def test_validation_names_the_bad_field(edit: Any, message: str) -> None:
    with pytest.raises(RobotModelError, match=message):
        robot_from_dict(_mutated(edit), source="arm4.yaml")


def test_derived_from_is_kept() -> None:
    data = _arm4_dict()
    data["derived_from"] = {"robot": "arm4", "sha256": "ab" * 32, "by": "kinematic identification",
                            "samples": 300, "date": "2025-06-01",
                            "residual_mm": {"before": {"median": 9.0}}}
    model = robot_from_dict(data, source="arm4-corrected.yaml")
    assert model.derived_from is not None
    assert (model.derived_from.robot, model.derived_from.sha256) == ("arm4", "ab" * 32)
    assert load_robot("arm4").derived_from is None


def test_unknown_name_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="unknown robot 'arm5'"):
        load_robot("arm5")
    with pytest.raises(RobotModelError, match="does not exist"):
        load_robot(tmp_path / "nope.yaml")


def test_user_robot_file_in_mm(tmp_path: Path) -> None:
    data = _arm4_dict()
    data["units"]["length"] = "mm"
    for row in data["dh"]:
        row["a"] *= 1000
        row["d"] *= 1000
    data["tool"]["a"] *= 1000
    data["workspace"] = {"x": [120, 220], "y": [-120, 120]}
    data["target"]["tip_height"] = 30
    data["target"]["pitch_table"] = [[100, 60], [260, 20]]
    data["block"]["size"] = 30
    data["geometry"]["link_radius"] = 12
    path = tmp_path / "my_arm.yaml"
    path.write_text(yaml.safe_dump(data))
    mine, ref = load_robot(path), load_robot("arm4")
    from policies.kinematics import fk

    q = np.random.default_rng(0).uniform(ref.lower, ref.upper, size=(10, 4))
    np.testing.assert_allclose(fk(mine, q), fk(ref, q), atol=1e-12)


def test_target_rules() -> None:
    arm4, arm7 = load_robot("arm4"), load_robot("arm7")
    p = target_pose_for_block(arm4, [0.15, 0.05], 1.0)
    assert p[3] == pytest.approx(math.atan2(0.05, 0.15))  # heading toward the block
    assert p[5] == pytest.approx(math.pi / 2)
    assert 0 < p[4] < math.pi / 2
    p7 = target_pose_for_block(arm7, [[0.4, 0.0], [0.35, 0.05]], [0.2, math.pi / 2 + 0.1])
    np.testing.assert_allclose(p7[:, 3], [0.2, 0.1])  # yaw folded by quarter turns
    np.testing.assert_allclose(p7[:, 4:], [[0, math.pi], [0, math.pi]])
    assert p7[0, 2] == pytest.approx(arm7.table_height + arm7.target.tip_height)


def test_tool_point_moves_the_tool_frame_and_is_named() -> None:
    from policies.kinematics import fk

    so101 = load_robot("so101")
    assert so101.tool_point.name == "fixed jaw's end"
    data = yaml.safe_load((Path(__file__).parents[2] / "policies/robots/so101.yaml").read_text())
    bare = copy.deepcopy(data)
    bare.pop("tool_point")
    plain = robot_from_dict(bare, source="so101.yaml")
    q = np.array([0.3, -0.5, 0.8, 1.2, -0.4])
    T0, T1 = fk(plain, q), fk(so101, q)
    # Same axes; the origin moved by the offset along the tool's own axes.
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-12)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3] + T0[:3, :3] @ np.array(so101.tool_point.offset),
                               atol=1e-12)
    assert plain.sha256 != so101.sha256

    # A D-H arm's tool point moves along its tool z only, and says so when asked for more.
    arm4 = _arm4_dict()
    arm4["tool_point"] = {"name": "finger tip", "offset": [0, 0, 0.01]}
    moved = robot_from_dict(arm4, source="arm4.yaml")
    assert moved.tool.d == pytest.approx(load_robot("arm4").tool.d + 0.01)
    arm4["tool_point"] = {"offset": [0.01, 0, 0]}
    with pytest.raises(RobotModelError, match=r"tool_point\.offset .*along the tool's z only"):
        robot_from_dict(arm4, source="arm4.yaml")


def test_so101_table_is_under_its_base_and_targets_on_it() -> None:
    so101 = load_robot("so101")
    assert so101.table_height == pytest.approx(0.0301)
    p = target_pose_for_block(so101, [[0.0, -0.18], [0.05, -0.2]], [0.0, 1.2])
    np.testing.assert_allclose(p[:, 2], 0.0301 + 0.035)
    # The heading folded into the quarter turn around the rule's offset (90 degrees).
    assert np.all(np.abs(p[:, 3] - math.pi / 2) <= math.pi / 4 + 1e-12)
    np.testing.assert_allclose(np.cos(4 * (p[:, 3] - [0.0, 1.2])), 1.0, atol=1e-12)


def test_heading_offset_only_where_the_heading_is_free() -> None:
    arm4 = _arm4_dict()
    arm4["target"]["heading_offset"] = 90
    with pytest.raises(RobotModelError, match=r"heading_offset: only the 'top_down' rule"):
        robot_from_dict(arm4, source="arm4.yaml")
