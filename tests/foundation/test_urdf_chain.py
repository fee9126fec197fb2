"""Robots whose kinematics are a serial chain read from a URDF: the so101 robot file, the
``urdf:`` section, the chain reader, and numpy FK, torch FK and the IK agreeing (PyBullet:
``test_urdf_pybullet.py``, which covers so101 with the D-H robots)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from policies.collision import CollisionModel
from policies.ik import solve_ik
from policies.kinematics import (
    fk,
    frame_positions,
    pose_errors,
    pose_from_transform,
)
from policies.robot import Origin, RobotModelError, load_robot, robot_from_dict
from policies.urdf import UrdfError, chain_from_urdf, urdf_from_model

ROBOTS = Path(__file__).parents[2] / "policies" / "robots"


def _rz(q: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(q), -math.sin(q)], [math.sin(q), math.cos(q)]]
    return T


def test_so101_robot_file() -> None:
    m = load_robot("so101")
    assert m.kinematics == "urdf"
    assert m.joint_names == ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex",
                             "wrist_roll")
    assert [(s.id, s.family, s.model, s.zero_ticks, s.direction) for s in m.servos] == [
        (i, "feetech", "sts3215", 2048, 1) for i in range(1, 6)]
    (grip,) = m.held
    assert (grip.name, grip.id) == ("gripper", 6) and grip.lower <= grip.angle <= grip.upper
    assert m.joints[2].lower == -1.69 and m.joints[4].upper == 2.84121  # the URDF's limits
    with pytest.raises(RobotModelError, match="it has no D-H table"):
        m.dh_arrays()


def test_so101_fk_is_the_urdf_chain_product() -> None:
    """FK against the URDF's own recipe, written out by hand: origin, then Rz(q) per joint
    (every SO-101 axis is z), then gripperframe_frame, the tool's quarter turn and the tool
    point's offset (the fixed jaw's end)."""
    m = load_robot("so101")
    origins = [((0.0207909, -0.0230745, 0.0948817), (-3.14159, 6.03684e-16, 1.5708)),
               ((-0.0303992, -0.0182778, -0.0542), (-1.5708, -1.5708, 0.0)),
               ((-0.11257, -0.028, 2.46331e-16), (-1.22818e-15, 5.75928e-16, 1.5708)),
               ((-0.1349, 0.0052, 1.65232e-16), (3.2474e-15, 2.86219e-15, -1.5708)),
               ((0.0, -0.0611, 0.0181), (1.5708, -9.38083e-08, 3.14159))]
    tool = (Origin((-0.0079, -0.000218121, -0.0981274), (1.5708, 1.22465e-16, 1.5708)).matrix()
            @ Origin((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)).matrix()
            @ Origin((0.0, -0.0022, 0.0063), (0.0, 0.0, 0.0)).matrix())
    rng = np.random.default_rng(3)
    for q in rng.uniform(m.lower, m.upper, size=(20, 5)):
        T = np.eye(4)
        for (xyz, rpy), qi in zip(origins, q, strict=True):
            T = T @ Origin(xyz, rpy).matrix() @ _rz(qi)
        np.testing.assert_allclose(fk(m, q), T @ tool, atol=1e-14)
    # joint zero as the URDF has it: upper arm up, forearm and gripper level, pointing along -y,
    # the tool's z axis (out of the jaws) along -y too
    T0 = fk(m, np.zeros(5))
    np.testing.assert_allclose(T0[:3, 2], [0, -1, 0], atol=1e-4)
    assert T0[1, 3] < -0.35 and 0.25 < T0[2, 3] < 0.27


def test_so101_batches_and_frames() -> None:
    m = load_robot("so101")
    q = np.random.default_rng(0).uniform(m.lower, m.upper, size=(600, 5))
    big = fk(m, q)
    np.testing.assert_allclose(big[:7], np.stack([fk(m, qi) for qi in q[:7]]), atol=1e-15)
    pts = frame_positions(m, q[:5])
    assert pts.shape == (5, 6, 3)
    np.testing.assert_allclose(pts[:, -1], big[:5, :3, 3], atol=1e-15)
    assert CollisionModel(m).table_clearances(q[:5]).shape[:-1] == (5,)


def test_so101_torch_fk_in_double_precision_and_its_gradient() -> None:
    # float32 against numpy, and PyBullet, are in test_kinematics_torch.py / test_urdf_pybullet.py
    torch = pytest.importorskip("torch")
    from policies.kinematics_torch import TorchFK

    m = load_robot("so101")
    q = np.random.default_rng(1).uniform(m.lower, m.upper, size=(64, 5))
    Tt = TorchFK(m, torch.float64)(torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(Tt, fk(m, q), atol=1e-12)
    qt = torch.as_tensor(q[:4], dtype=torch.float32).requires_grad_(True)
    TorchFK(m)(qt)[..., :3, 3].sum().backward()
    assert qt.grad is not None and torch.isfinite(qt.grad).all() and qt.grad.abs().sum() > 0


def test_so101_ik_reaches_fk_poses() -> None:
    m = load_robot("so101")
    rng = np.random.default_rng(2)
    q_true = rng.uniform(0.6 * m.lower, 0.6 * m.upper, size=(6, 5))
    goals = pose_from_transform(fk(m, q_true))
    q = solve_ik(m, goals, q_true + rng.normal(0, 0.15, q_true.shape), iterations=200)
    pos, rot = pose_errors(pose_from_transform(fk(m, q)), goals)
    assert np.all(pos < 1e-4) and np.all(rot < 1e-3)


def _arm4_via_urdf(tmp_path: Path, digits: int = 17) -> Any:
    arm4 = load_robot("arm4")
    (tmp_path / "arm4.urdf").write_text(urdf_from_model(arm4, digits))
    data = yaml.safe_load((ROBOTS / "arm4.yaml").read_text())
    del data["dh"], data["tool"]
    data["urdf"] = {"file": "arm4.urdf", "base_link": "base_link", "tool_link": "tool"}
    path = tmp_path / "arm4_urdf.yaml"
    path.write_text(yaml.safe_dump(data))
    return arm4, load_robot(path)


def test_arm4_from_its_urdf_gives_arm4s_fk(tmp_path: Path) -> None:
    arm4, chain = _arm4_via_urdf(tmp_path)
    assert chain.kinematics == "urdf" and arm4.kinematics == "dh"
    q = np.random.default_rng(4).uniform(arm4.lower, arm4.upper, size=(500, 4))
    np.testing.assert_allclose(fk(chain, q), fk(arm4, q), atol=1e-12)
    np.testing.assert_allclose(frame_positions(chain, q), frame_positions(arm4, q), atol=1e-12)
    np.testing.assert_allclose(CollisionModel(chain).clearances(q), CollisionModel(arm4).clearances(q),
                               atol=1e-12)
    assert chain.reach == pytest.approx(arm4.reach, abs=0.03)
    # the sha256 covers the URDF: another URDF text, another robot
    before = chain.sha256
    (tmp_path / "arm4.urdf").write_text(urdf_from_model(arm4, 12))
    assert load_robot(tmp_path / "arm4_urdf.yaml").sha256 != before


_FOLDED = """<robot name="t">
  <link name="base"/><link name="a"/><link name="a_fixed"/><link name="b"/><link name="tip"/>
  <link name="jaw"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.3"/><axis xyz="0 0 1"/></joint>
  <joint name="bracket" type="fixed"><parent link="a"/><child link="a_fixed"/>
    <origin xyz="0.05 0 0" rpy="0.2 0 0"/></joint>
  <joint name="j2" type="continuous"><parent link="a_fixed"/><child link="b"/>
    <origin xyz="0 0.02 0.1" rpy="0 0.4 0"/><axis xyz="0 2 0"/></joint>
  <joint name="jaw" type="revolute"><parent link="b"/><child link="jaw"/>
    <origin xyz="1 1 1"/><axis xyz="1 0 0"/></joint>
  <joint name="tipj" type="fixed"><parent link="b"/><child link="tip"/>
    <origin xyz="0 0 0.07" rpy="0 0 0.5"/></joint>
</robot>"""


def test_chain_reader_folds_fixed_joints_and_skips_branches() -> None:
    chain = chain_from_urdf(_FOLDED, "base", "tip")
    assert [j.name for j in chain.joints] == ["j1", "j2"]  # the jaw branch is not on the path
    assert chain.joints[1].axis == (0.0, 1.0, 0.0)  # scaled to unit length
    folded = (Origin((0.05, 0, 0), (0.2, 0, 0)).matrix()
              @ Origin((0, 0.02, 0.1), (0, 0.4, 0)).matrix())
    np.testing.assert_allclose(chain.joints[1].origin.matrix(), folded, atol=1e-15)
    np.testing.assert_allclose(chain.tool_matrix(),
                               Origin((0, 0, 0.07), (0, 0, 0.5)).matrix(), atol=1e-15)


@pytest.mark.parametrize(("text", "base", "tool", "message"), [
    pytest.param(_FOLDED.replace('"continuous"', '"prismatic"'), "base", "tip",
                 r"joint 'j2' is 'prismatic'", id="prismatic"),
    pytest.param(_FOLDED, "base", "nope", r"no link 'nope' \(the tool link\)", id="no-tool-link"),
    pytest.param(_FOLDED, "b", "a", r"'a' does not descend from 'b'", id="wrong-direction"),
    pytest.param(_FOLDED.replace('xyz="0 2 0"', 'xyz="0 0 0"'), "base", "tip",
                 r"needs a non-zero axis", id="zero-axis"),
    pytest.param("<robot><link", "base", "tip", r"not valid XML", id="not-xml"),
])
def test_chain_reader_refuses_naming_the_problem(text: str, base: str, tool: str,
                                                 message: str) -> None:
    with pytest.raises(UrdfError, match=message):
        chain_from_urdf(text, base, tool)


def _so101_dict() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((ROBOTS / "so101.yaml").read_text())
    return data


@pytest.mark.parametrize(("edit", "message"), [
    pytest.param(lambda d: d.update(dh=[{"alpha": 0, "a": 0, "d": 0}]),
                 r"\['dh', 'chain'\] both describe the kinematics", id="two-kinematics"),
    pytest.param(lambda d: d.pop("chain"), r"missing field\(s\) \['dh'\]", id="no-kinematics"),
    pytest.param(lambda d: d.pop("tool"), r"missing field\(s\) \['tool'\]", id="no-tool"),
    pytest.param(lambda d: d["chain"][1].update(joint="lift"),
                 r"'joints' names .* must be the chain's joints in order", id="names"),
    pytest.param(lambda d: d["chain"][0].update(axis=[0, 0]), r"chain\[0\]\.axis: expected \[x, y, z\]",
                 id="axis-short"),
    pytest.param(lambda d: d["chain"].pop(), r"'joints' has 5 entries but 'chain' has 4 joints",
                 id="chain-short"),
    pytest.param(lambda d: d["servos"]["held"][0].update(id=3),
                 r"held\.gripper: id 3 is already the servo of joint 'elbow_flex'", id="held-id-taken"),
    pytest.param(lambda d: d["servos"]["held"][0].update(name="wrist_roll", id=7),
                 r"held\.wrist_roll: the name is a joint's", id="held-name-taken"),
    pytest.param(lambda d: d["servos"]["held"][0].update(angle=2.0),
                 r"held\.gripper\.angle 2\.0000 rad is outside", id="held-angle"),
    pytest.param(lambda d: d.update(urdf={"file": "missing.urdf", "base_link": "b",
                                          "tool_link": "t"}) or d.pop("chain"),
                 r"urdf\.file .*missing\.urdf' cannot be read", id="urdf-missing"),
])
def test_chain_robot_file_validation_names_the_field(edit: Any, message: str) -> None:
    data = _so101_dict()
    edit(data)
    with pytest.raises(RobotModelError, match=message):
        robot_from_dict(data, source="so101.yaml")


def test_link_errors_on_a_chain_and_on_dh() -> None:
    from policies.realism import Realism

    so101, arm4 = load_robot("so101"), load_robot("arm4")
    q = np.random.default_rng(6).uniform(so101.lower, so101.upper, size=(10, 5))
    zero = [0.0] * 6
    np.testing.assert_array_equal(fk(so101.with_link_errors(zero, zero), q), fk(so101, q))
    worn = Realism.draw(so101, "worn", seed=1).true_model(so101)
    shift = np.linalg.norm(fk(worn, q)[:, :3, 3] - fk(so101, q)[:, :3, 3], axis=-1)
    assert worn.kinematics == "urdf" and np.all(shift > 1e-5) and np.all(shift < 0.01)
    # D-H: a and d of each row, exactly as before
    da, dd = [0.001, 0, 0, 0, -0.002], [0, 0.003, 0, 0, 0]
    moved = arm4.with_link_errors(da, dd)
    assert [r.a for r in moved.dh] == [0.001, 0.0025, 0.081, 0.0775]
    assert moved.dh[1].d == 0.003 and moved.tool.a == pytest.approx(0.124)


def test_kinematic_identification_refuses_a_chain_robot() -> None:
    from calibration.kinematics_id import IdentificationError, default_parameters

    with pytest.raises(IdentificationError, match="D-H tables only"):
        default_parameters(load_robot("so101"))
