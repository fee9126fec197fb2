"""``fkdrl calibrate kinematics``: identification samples read from recordings.

The recordings are written by the runner's recorder (``hil.recorder.RunRecorder``) with the
tool poses a camera would observe on a "true" arm whose zero offsets and link lengths depart
from its robot file; the verb must recover a model close to that arm, leave the recordings
untouched, and refuse recordings that cannot support a fit, saying why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from calibration.recorded_poses import RecordedPosesError, poses_from_recordings
from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import Tick
from policies.kinematics import fk, pose_from_transform
from policies.robot import DHRow, RobotModel, load_robot

NOISE_M = 1e-3


def true_arm(model: RobotModel, rng: np.random.Generator) -> RobotModel:
    """Zero offsets of 1-2 degrees and ``a``/``d`` errors up to 3 mm on every joint row."""
    rows = [DHRow(r.alpha, r.a + (rng.uniform(-3e-3, 3e-3) if i else 0.0),
                  r.d + rng.uniform(-3e-3, 3e-3),
                  r.theta + math.radians(rng.uniform(1.0, 2.0)) * rng.choice([-1.0, 1.0]))
            for i, r in enumerate(model.dh)]
    return dataclasses.replace(model, dh=tuple(rows))


def record(directory: Path, model: RobotModel, truth: RobotModel, rng: np.random.Generator, *,
           episodes: int = 6, ticks: int = 40, seen: float = 0.9, frozen_joint: int | None = None,
           robot_name: str | None = None) -> None:
    """A recording whose ticks pair joints with the tool pose of ``truth`` as a camera sees it
    (1 mm noise); ``seen`` of the ticks have the marker in view. Each tick also repeats the
    previous tick's frame now and then, and a few views are blurred (5 px)."""
    n = model.n_joints
    rec = RunRecorder(directory, n, {"robot": {"name": robot_name or model.name,
                                               "sha256": model.sha256}})
    for e in range(episodes):
        w = rec.episode(e, {"target": [0.0] * 6})
        seq = 0
        for k in range(ticks):
            q = rng.uniform(model.lower, model.upper)
            if frozen_joint is not None:
                q[frozen_joint] = model.home_q[frozen_joint]
            pose = pose_from_transform(fk(truth, q))
            pose[:3] += rng.normal(0.0, NOISE_M, 3)
            repeat = k > 0 and rng.random() < 0.1
            seq = seq if repeat else seq + 1
            in_view = rng.random() < seen
            w.append(Tick(episode=e, step=k // 4 + 1, tick=k, t=0.01 * k, ticks=[0] * n,
                          q=q.tolist(), action_raw=q.tolist(), command=q.tolist(),
                          filter_flags=0, p_e=pose_from_transform(fk(model, q)).tolist(),
                          p_g=[0.0] * 6, d=0.0, frame_seq=seq,
                          p_obs=pose.tolist() if in_view else None,
                          obs_err_px=(5.0 if rng.random() < 0.05 else 0.3) if in_view
                          else math.nan))
        w.close("complete")
    rec.finish({})


def _digest(directory: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.iterdir())}


def test_the_verb_recovers_the_arm_from_its_recordings(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    model = load_robot("arm4")
    rng = np.random.default_rng(7)
    truth = true_arm(model, rng)
    dirs = [tmp_path / "run-a", tmp_path / "run-b"]
    for d in dirs:
        record(d, model, truth, rng)
    before = {d: _digest(d) for d in dirs}
    out = tmp_path / "arm4-corrected.yaml"
    assert main(["calibrate", "kinematics", "--robot", "arm4", "--base", "known",
                 "--episodes", *map(str, dirs), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "run-a: 6 episodes" in text and "corrected model" in text
    corrected = load_robot(out)
    assert {d: _digest(d) for d in dirs} == before  # the recordings are only read
    assert corrected.is_or_corrects(model.sha256) and corrected.name == "arm4"
    assert "run-a" in out.read_text() and "run-b" in out.read_text()
    q = rng.uniform(model.lower, model.upper, size=(300, model.n_joints))
    true_p = fk(truth, q)[:, :3, 3]
    err_nominal = np.linalg.norm(fk(model, q)[:, :3, 3] - true_p, axis=1)
    err_corrected = np.linalg.norm(fk(corrected, q)[:, :3, 3] - true_p, axis=1)
    assert np.median(err_nominal) > 5e-3
    assert np.median(err_corrected) < 0.5e-3


def test_samples_are_one_per_frame_in_view_and_sharp(tmp_path: Path) -> None:
    model = load_robot("arm4")
    rng = np.random.default_rng(3)
    record(tmp_path / "run", model, model, rng, episodes=2, ticks=50, seen=0.8)
    poses = poses_from_recordings(model, [tmp_path / "run"])
    d = poses.dropped
    ticks = 100
    assert d["marker not seen"] > 0 and d["frame already used"] > 0
    assert d["reprojection error above 2 px"] > 0
    assert len(poses) + sum(d.values()) == ticks
    assert poses.rotation_count == len(poses)  # orientations where the marker gave them
    np.testing.assert_allclose(np.linalg.norm(poses.positions - fk(model, poses.q)[:, :3, 3],
                                              axis=1), 0.0, atol=6 * NOISE_M)


def test_a_recording_without_the_marker_in_view_is_refused(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    model = load_robot("arm4")
    record(tmp_path / "run", model, model, np.random.default_rng(1), episodes=1, seen=0.0)
    assert main(["calibrate", "kinematics", "--robot", "arm4", "--episodes",
                 str(tmp_path / "run"), "--out", str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err
    assert "marker not seen: 40 ticks" in err and "tool marker" in err
    assert not (tmp_path / "x.yaml").exists()


def test_a_joint_that_never_moved_is_named(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    model = load_robot("arm4")
    rng = np.random.default_rng(2)
    record(tmp_path / "run", model, true_arm(model, rng), rng, frozen_joint=2)
    assert main(["calibrate", "kinematics", "--robot", "arm4", "--base", "known", "--episodes",
                 str(tmp_path / "run"), "--out", str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err
    assert "cannot identify" in err and "dh[2].theta" in err and "'elbow'" in err
    assert not (tmp_path / "x.yaml").exists()


def test_a_recording_of_another_robot_is_refused(tmp_path: Path) -> None:
    model = load_robot("arm4")
    record(tmp_path / "run", model, model, np.random.default_rng(1), episodes=1,
           robot_name="arm7")
    with pytest.raises(RecordedPosesError, match="recording of robot 'arm7', not 'arm4'"):
        poses_from_recordings(model, [tmp_path / "run"])
    with pytest.raises(RecordedPosesError, match=r"records 4 joints; robot 'arm7' has 7"):
        poses_from_recordings(load_robot("arm7"), [tmp_path / "run"])


def test_a_prior_fits_what_narrow_poses_determine(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The elbow never moved: without a prior the fit is refused (and says --prior would do);
    with one, the tool is corrected near the recorded poses and the elbow's zero offset is
    reported as held by the prior."""
    model = load_robot("arm4")
    rng = np.random.default_rng(2)
    truth = true_arm(model, rng)
    record(tmp_path / "run", model, truth, rng, frozen_joint=2)
    argv = ["calibrate", "kinematics", "--robot", "arm4", "--base", "known", "--episodes",
            str(tmp_path / "run"), "--out", str(tmp_path / "x.yaml")]
    assert main(argv) == 2
    assert "--prior 1,1" in capsys.readouterr().err
    assert main([*argv, "--prior", "2,3"]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("dh[2].theta"))
    assert "held by the prior" in line
    corrected = load_robot(tmp_path / "x.yaml")
    q = rng.uniform(model.lower, model.upper, size=(300, model.n_joints))
    q[:, 2] = model.home_q[2]
    true_p = fk(truth, q)[:, :3, 3]
    before = np.median(np.linalg.norm(fk(model, q)[:, :3, 3] - true_p, axis=1))
    after = np.median(np.linalg.norm(fk(corrected, q)[:, :3, 3] - true_p, axis=1))
    assert after < 0.1 * before


@pytest.mark.parametrize("text", ["1", "0,1", "1,-2", "nan,1"])
def test_a_bad_prior_is_refused_by_name(text: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "kinematics", "--robot", "arm4", "--episodes", ".", "--out",
                 "x.yaml", "--prior", text]) == 2
    assert "--prior" in capsys.readouterr().err
