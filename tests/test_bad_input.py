"""Every bad input is a clear error: a hostile tester's table, over every verb.

Each case runs the CLI in this process (``hil.cli.main``) and asserts the exit status, one
line on stderr (``fkdrl: error: ...``) that names the bad flag or field, no traceback, and
that no file was created or changed (in the folder of the case's files, nor in the working
folder, where default outputs such as ``runs/`` would land).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.store import calibration_to_dict, load_calibration, shipped_calibration_path
from hil.cli import EXPECTED_ERRORS, SAFE_STOP_ERRORS, main
from hil.recorder import RunRecorder
from policies.onnx_policy import shipped_policy_path
from policies.robot import load_robot

ARM4 = load_robot("arm4")
SIM = "simservo://arm4?protocol=feetech"
TARGET = "0.17,0.05,0.03,0.286,0.710,1.571"


# -- the damaged files ------------------------------------------------------------------------


def _checksummed(body: dict[str, Any]) -> dict[str, Any]:
    """``body`` with the checksum the calibration format defines (SHA-256 of the canonical
    JSON: sorted keys, no spaces), so that only the field under test is wrong."""
    body = {k: v for k, v in body.items() if k != "checksum"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    return {**body, "checksum": "sha256:" + hashlib.sha256(canonical).hexdigest()}


def _servo_edit(data: dict[str, Any], field: str, value: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(data))
    data["servos"]["map"][0][field] = value
    return _checksummed(data)


class Evil:
    """A pickle that runs a shell command when loaded without weights_only."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.marker}",))


@dataclass(frozen=True)
class Files:
    root: Path
    afile: Path          # a regular file, where a folder is expected
    binary: Path
    nan_json: Path
    short_json: Path
    cal: dict[str, Path]
    robot: dict[str, Path]
    policy: dict[str, Path]
    evil_run: Path       # a run directory whose actor.pt and checkpoint.pt run code
    pwned: Path          # what the evil pickles would create


def _write_policy(src: Path, out: Path, key: str, value: str) -> Path:
    import onnx

    m = onnx.load(str(src))
    props = {p.key: p.value for p in m.metadata_props}
    props[key] = value
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(out))
    return out


def _make_files(root: Path) -> Files:
    import torch
    import yaml

    from policies.algos.config import build_config

    afile = root / "afile"
    afile.write_text("not a folder\n")
    binary = root / "binary.json"
    binary.write_bytes(bytes(range(256)) * 4)
    nan_json = root / "nan.json"
    nan_json.write_text("NaN\n")
    short_json = root / "short.json"
    short_json.write_text('{"format": "fkdrl-calibration", "version"')

    good = json.loads(shipped_calibration_path("arm4-mock").read_text())
    shipped = load_calibration(shipped_calibration_path("arm4-mock"), ARM4)
    assert shipped.servo_map is not None
    # A servo map written by a faulty tool: direction 0 (the old loader took it).
    zero_dir = replace(shipped, servo_map=(replace(shipped.servo_map[0], direction=0),
                                           *shipped.servo_map[1:]))
    cals = {
        "direction0": calibration_to_dict(zero_dir),
        "tpr0": _servo_edit(good, "ticks_per_rev", 0),
        "id300": _servo_edit(good, "id", 300),
        "zero_str": _servo_edit(good, "zero_ticks", "2048"),
        "family": _servo_edit(good, "family", "robotis"),
        "camera_list": _checksummed({**good, "camera": [1, 2, 3]}),
        "fx_negative": _checksummed({**good, "camera": {**good["camera"], "fx": -500.0}}),
        "steps": _checksummed({**good, "steps": {"servos": "maybe"}}),
        "joints_int": _checksummed({**good, "robot": {**good["robot"], "joints": 4}}),
    }
    cal = {}
    for name, data in cals.items():
        cal[name] = root / f"cal-{name}.json"
        cal[name].write_text(json.dumps(data, indent=1))
    robot_src = yaml.safe_load((resources.files("policies") / "robots" / "arm4.yaml")
                               .read_text(encoding="utf-8"))
    robots = {}
    for name, edit in {
        "direction0": {"map": [{"joint": j, "id": i + 1, "direction": 0 if i == 1 else 1}
                               for i, j in enumerate(ARM4.joint_names)]},
        "id254": {"map": [{"joint": j, "id": 254 if i == 2 else i + 1}
                          for i, j in enumerate(ARM4.joint_names)]},
        "tpr0": {"ticks_per_rev": 0},
    }.items():
        data = json.loads(json.dumps(robot_src))
        data["servos"].update(edit)
        robots[name] = root / f"robot-{name}.yaml"
        robots[name].write_text(yaml.safe_dump(data))

    shipped_policy = shipped_policy_path("arm4")
    task = json.loads(_props(shipped_policy)["fkdrl.task"])
    step = json.loads(_props(shipped_policy)["fkdrl.step"])
    policy = {
        # eps = 1e9 reports every episode a success (the hostile tester: 100 % at 65 mm)
        "eps": _write_policy(shipped_policy, root / "eps.onnx", "fkdrl.task",
                             json.dumps({**task, "eps": 1e9})),
        "nan_limits": _write_policy(shipped_policy, root / "nan.onnx", "fkdrl.action_lower",
                                    json.dumps([float("nan")] * 4)),
        "settle": _write_policy(shipped_policy, root / "settle.onnx", "fkdrl.step",
                                json.dumps({**step, "settle_velocity": 0.0})),
    }

    pwned = root / "PWNED"
    run = root / "evil-run"
    run.mkdir()
    cfg = build_config(robot=ARM4, algo="fk-td3")
    (run / "config.json").write_text(json.dumps({**cfg.to_dict(), "versions": {},
                                                 "run_id": "evil"}))
    for name in ("actor.pt", "checkpoint.pt"):
        torch.save({"weights": Evil(pwned)}, run / name)
    (run / "state.json").write_text("{}")
    return Files(root, afile, binary, nan_json, short_json, cal, robots, policy, run, pwned)


def _props(path: Path) -> dict[str, str]:
    import onnx

    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    return _make_files(tmp_path_factory.mktemp("bad-input"))


# -- the table --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    argv: Callable[[Files], list[str]]
    names: str                     # what the one-line message must contain
    status: int = 2


def _args(*argv: str) -> Callable[[Files], list[str]]:
    """``argv`` with ``{name}`` filled from the files (``{cal.tpr0}``, ``{afile}``)."""
    def build(f: Files) -> list[str]:
        flat = {k: str(v) for k, v in vars(f).items() if isinstance(v, Path)}
        for group in ("cal", "robot", "policy"):
            flat.update({f"{group}.{k}": str(v) for k, v in getattr(f, group).items()})
        out = []
        for a in argv:
            for key, value in flat.items():
                a = a.replace("{" + key + "}", value)
            assert "{" not in a, a
            out.append(a)
        return out
    return build


def _run(*extra: str) -> Callable[[Files], list[str]]:
    """``fkdrl run`` on the in-process mock with ``extra`` flags (a repeated flag overrides
    the default given before it)."""
    return _args("run", "--robot", "arm4", "--port", SIM, "--protocol", "feetech",
                 "--policy", str(shipped_policy_path("arm4")), "--target", TARGET,
                 "--out", "{root}/run-out", *extra)


BOARD = ("--pattern", "chessboard", "--cols", "7", "--rows", "5", "--square", "0.02")

CASES: dict[str, Case] = {
    # fk and robots
    "fk-q-nan": Case(_args("fk", "--robot", "arm4", "--q", "nan,0,0,0"),
                     "--q: expected finite numbers"),
    "fk-q-inf": Case(_args("fk", "--robot", "arm4", "--q", "0,inf,0,0"), "--q"),
    "fk-q-count": Case(_args("fk", "--robot", "arm4", "--q", "0,0,0"), "--q has 3 values"),
    "fk-q-text": Case(_args("fk", "--robot", "arm4", "--q", "0,x,0,0"), "--q"),
    "fk-robot-binary": Case(_args("fk", "--robot", "{binary}", "--q", "0"),
                            "not a text (UTF-8) file"),
    "fk-robot-folder": Case(_args("fk", "--robot", "{root}", "--q", "0"),
                            "is not a regular file"),
    "fk-robot-not-yaml-mapping": Case(_args("fk", "--robot", "{afile}", "--q", "0"),
                                      "not a robot file"),
    "robot-direction0": Case(_args("fk", "--robot", "{robot.direction0}", "--q", "0,0,0,0"),
                             "servos.map.shoulder.direction must be 1 or -1, got 0"),
    "robot-id254": Case(_args("fk", "--robot", "{robot.id254}", "--q", "0,0,0,0"),
                        "servos.map.elbow.id must be an integer 0..253"),
    "robot-tpr0": Case(_args("fk", "--robot", "{robot.tpr0}", "--q", "0,0,0,0"),
                       "servos.ticks_per_rev must be a positive integer, got 0"),
    "check-grid-0": Case(_args("robots", "check", "arm4", "--grid", "0"),
                         "--grid: expected an integer in [2, 101], got 0"),
    "check-grid-huge": Case(_args("robots", "check", "arm4", "--grid", "100000"), "--grid"),
    "check-workspace-nan": Case(_args("robots", "check", "arm4", "--workspace", "nan,0,1,1"),
                                "--workspace"),
    "check-workspace-2": Case(_args("robots", "check", "arm4", "--workspace", "1,2"),
                              "--workspace: expected 4"),
    # calibration files
    "show-nan": Case(_args("calibrate", "show", "{nan_json}", "--robot", "arm4"), "NaN"),
    "show-binary": Case(_args("calibrate", "show", "{binary}", "--robot", "arm4"),
                        "not a JSON text file"),
    "show-short": Case(_args("calibrate", "show", "{short_json}", "--robot", "arm4"),
                       "not valid JSON"),
    "show-folder": Case(_args("calibrate", "show", "{root}", "--robot", "arm4"),
                        "is a folder, not a file"),
    "show-missing": Case(_args("calibrate", "show", "{root}/nope.json", "--robot", "arm4"),
                         "does not exist"),
    "cal-direction0": Case(_args("calibrate", "show", "{cal.direction0}", "--robot", "arm4"),
                           "servos.map.base_yaw.direction must be 1 or -1, got 0"),
    "cal-tpr0": Case(_args("calibrate", "show", "{cal.tpr0}", "--robot", "arm4"),
                     "servos.map.base_yaw.ticks_per_rev must be a positive integer, got 0"),
    "cal-id300": Case(_args("calibrate", "show", "{cal.id300}", "--robot", "arm4"),
                      "servos.map.base_yaw.id must be an integer 0..253 (feetech ids), got 300"),
    "cal-zero-string": Case(_args("calibrate", "show", "{cal.zero_str}", "--robot", "arm4"),
                            "servos.map.base_yaw.zero_ticks must be an integer, got '2048'"),
    "cal-family": Case(_args("calibrate", "show", "{cal.family}", "--robot", "arm4"),
                       "servos.map.base_yaw.family must be one of"),
    "cal-camera-list": Case(_args("calibrate", "show", "{cal.camera_list}", "--robot", "arm4"),
                            "camera: expected an object, got list"),
    "cal-fx-negative": Case(_args("calibrate", "show", "{cal.fx_negative}", "--robot", "arm4"),
                            "camera.fx: focal length must be positive"),
    "cal-steps": Case(_args("calibrate", "show", "{cal.steps}", "--robot", "arm4"),
                      "steps.servos is 'maybe'"),
    "cal-joints-int": Case(_args("calibrate", "show", "{cal.joints_int}", "--robot", "arm4"),
                           "robot.joints: expected a list of strings"),
    "run-cal-direction0": Case(_run("--calibration", "{cal.direction0}"),
                               "servos.map.base_yaw.direction must be 1 or -1, got 0"),
    # calibrate verbs
    "board-cols-0": Case(_args("calibrate", "board", "--pattern", "chessboard", "--cols", "0",
                               "--rows", "5", "--square", "0.02", "--out", "{root}/b.png"),
                         "--cols: expected an integer in [2, 100], got 0"),
    "board-square-nan": Case(_args("calibrate", "board", "--pattern", "chessboard", "--cols",
                                   "7", "--rows", "5", "--square", "nan", "--out",
                                   "{root}/b.png"), "--square: expected a number in (0, 1] m"),
    "board-dpi-0": Case(_args("calibrate", "board", *BOARD, "--dpi", "0", "--out",
                              "{root}/b.png"), "--dpi"),
    "board-out-under-file": Case(_args("calibrate", "board", *BOARD, "--out", "{afile}/b.png"),
                                 "--out: cannot create"),
    "board-out-extension": Case(_args("calibrate", "board", *BOARD, "--out", "{root}/b.xyz"),
                                "--out: cannot write an image"),
    "intrinsics-views-0": Case(_args("calibrate", "intrinsics", "--camera", "0", *BOARD,
                                     "--views", "0", "--out", "{root}/i.json"), "--views"),
    "intrinsics-out-folder": Case(_args("calibrate", "intrinsics", "--images", "{root}",
                                        *BOARD, "--out", "{root}"), "--out: "),
    "extrinsics-board-pose": Case(_args("calibrate", "extrinsics", "--robot", "arm4",
                                        "--intrinsics", "{nan_json}", "--image", "{afile}",
                                        *BOARD, "--board-pose", "0.1,0.2",
                                        "--out", "{root}/c.json"), "--board-pose"),
    "check-tolerance": Case(_args("calibrate", "check", "--robot", "arm4", "--calibration",
                                  "{cal.tpr0}", "--image", "{afile}", "--tolerance-px", "-1"),
                            "--tolerance-px"),
    "hand-eye-poses": Case(_args("calibrate", "hand-eye", "--robot", "arm4", "--mock",
                                 "--poses", "2", "--out", "{root}/c.json"), "--poses"),
    "locate-hsv": Case(_args("calibrate", "locate", "--robot", "arm4", "--calibration",
                             str(shipped_calibration_path("arm4-mock")), "--image", "{afile}",
                             "--hsv", "red"), "--hsv: expected H0,H1"),
    "wizard-skip": Case(_args("calibrate", "wizard", "--robot", "arm4", "--mock", "--skip",
                              "servos,lunch", "--out", "{root}/c.json"),
                        "--skip: unknown step 'lunch'"),
    "wizard-protocol": Case(_args("calibrate", "wizard", "--robot", "arm4", "--mock",
                                  "--protocol", "can", "--out", "{root}/c.json"), "--protocol"),
    # bus and mock
    "scan-baud-12": Case(_args("bus", "scan", "--port", SIM, "--protocol", "feetech",
                               "--baud", "12"), "--baud: expected a servo baud rate"),
    "scan-baud-family": Case(_args("bus", "scan", "--port", SIM, "--protocol", "feetech",
                                   "--baud", "9600"),
                             "--baud: feetech servos talk at 1000000, 500000, 250000, 128000, "
                             "115200 baud, got 9600"),
    "scan-bauds": Case(_args("bus", "scan", "--port", SIM, "--protocol", "feetech",
                             "--bauds", "1000000,-5"), "--bauds"),
    "scan-ids-300": Case(_args("bus", "scan", "--port", SIM, "--protocol", "feetech",
                               "--ids", "1-300"), "--ids: ids must be 0..253"),
    "scan-ids-backwards": Case(_args("bus", "scan", "--port", SIM, "--protocol", "feetech",
                                     "--ids", "9-2"), "--ids: id range '9-2' runs backwards"),
    "write-joints-nan": Case(_args("bus", "write", "--port", SIM, "--protocol", "feetech",
                                   "--joints", "nan,0,0,0", "--yes"), "--joints"),
    "write-joints-limits": Case(_args("bus", "write", "--port", SIM, "--protocol", "feetech",
                                      "--joints", "0,3,0,0", "--yes"),
                                "--joints: shoulder = 3 rad is outside its limits"),
    "write-joints-count": Case(_args("bus", "write", "--port", SIM, "--protocol", "feetech",
                                     "--joints", "0,1", "--yes"), "--joints has 2 values"),
    "write-id": Case(_args("bus", "write", "--port", SIM, "--protocol", "feetech", "--id",
                           "999", "--register", "GOAL_POSITION", "--value", "1", "--yes"),
                     "--id: expected an integer in [0, 253], got 999"),
    "write-move-time": Case(_args("bus", "write", "--port", SIM, "--protocol", "feetech",
                                  "--joints", "0,1.57,-1.57,-0.35", "--move-time", "-1",
                                  "--yes"), "--move-time: expected a number in (0, 60] s"),
    "serve-drop": Case(_args("mock", "serve", "--drop", "2"),
                       "--drop: expected a number in [0, 1], got 2"),
    "serve-baud-lx": Case(_args("mock", "serve", "--protocol", "lx", "--baud", "1000000"),
                          "--baud: lx servos talk at 115200 baud, got 1000000"),
    "serve-robot": Case(_args("mock", "serve", "--robot", "arm5"), "--robot: unknown robot"),
    # train, eval, export
    "train-steps": Case(_args("train", "--robot", "arm4", "--steps", "-5", "--out",
                              "{root}/t"), "--steps: expected an integer in [1, "),
    "train-episodes": Case(_args("train", "--robot", "arm4", "--episodes", "-3", "--out",
                                 "{root}/t"), "--episodes"),
    "train-minutes-nan": Case(_args("train", "--robot", "arm4", "--minutes", "nan", "--out",
                                    "{root}/t"), "--minutes: expected a number in (0, 10080]"),
    "train-seed": Case(_args("train", "--robot", "arm4", "--steps", "9", "--seed", "-1",
                             "--out", "{root}/t"), "--seed"),
    "train-out-under-file": Case(_args("train", "--robot", "arm4", "--steps", "9", "--out",
                                       "{afile}/t"), "--out: cannot create"),
    "train-out-is-file": Case(_args("train", "--robot", "arm4", "--steps", "9", "--out",
                                    "{afile}"), "--out: "),
    "train-eps": Case(_args("train", "--robot", "arm4", "--steps", "9", "--set",
                            "task.eps=1e9", "--out", "{root}/t"),
                      "--set task.eps must be in (0, 0.05] m"),
    "train-resume-evil": Case(_args("train", "--robot", "arm4", "--steps", "9", "--resume",
                                    "--out", "{evil_run}"), "not a weights-only file, refused"),
    "eval-episodes-0": Case(_args("eval", "--policy", "{afile}", "--robot", "arm4",
                                  "--episodes", "0"), "--episodes"),
    "eval-run-evil": Case(_args("eval", "--run", "{evil_run}", "--episodes", "1"),
                          "actor.pt: not a weights-only file, refused"),
    "eval-policy-eps": Case(_args("eval", "--policy", "{policy.eps}", "--robot", "arm4"),
                            "fkdrl.task.eps must be in (0, 0.05] m, got 1000000000.0"),
    "eval-policy-nan-limits": Case(_args("eval", "--policy", "{policy.nan_limits}", "--robot",
                                         "arm4"), "'fkdrl.action_lower' must be a list of finite"),
    "eval-policy-folder": Case(_args("eval", "--policy", "{root}", "--robot", "arm4"),
                               "is not a file"),
    "export-evil": Case(_args("export", "--run", "{evil_run}", "--out", "{root}/x.onnx"),
                        "not a weights-only file, refused"),
    "export-parity": Case(_args("export", "--run", "{evil_run}", "--out", "{root}/x.onnx",
                                "--parity-samples", "0"), "--parity-samples"),
    "export-parity-huge": Case(_args("export", "--run", "{evil_run}", "--out", "{root}/x.onnx",
                                     "--parity-samples", "10000000"), "--parity-samples"),
    "export-over-checkpoint": Case(_args("export", "--run", "{evil_run}", "--out",
                                         "{evil_run}/actor.pt"),
                                   "an export writes one ONNX graph; name a file ending in .onnx"),
    # run and demo
    "run-rate-inf": Case(_run("--rate", "inf"),
                         "--rate: expected a number in [1, 1000] Hz, got inf"),
    "run-rate-tiny": Case(_run("--rate", "0.001"), "--rate"),
    "run-rate-huge": Case(_run("--rate", "1e9"), "--rate"),
    "run-episodes": Case(_run("--episodes", "-3"), "--episodes"),
    "run-max-steps": Case(_run("--max-steps", "0"), "--max-steps"),
    "run-bus-failures": Case(_run("--max-bus-failures", "0"), "--max-bus-failures"),
    "run-baud-12": Case(_run("--baud", "12"), "--baud"),
    "run-target-nan": Case(_run("--target", "nan,0,0,0,0,0"), "--target"),
    "run-target-count": Case(_run("--target", "0.1,0.2"), "--target: expected 6"),
    "run-out-under-file": Case(_run("--out", "{afile}/r"), "--out: cannot create"),
    "run-policy-eps": Case(_run("--policy", "{policy.eps}"), "fkdrl.task.eps"),
    "run-policy-settle": Case(_run("--policy", "{policy.settle}"),
                              "fkdrl.step.settle_velocity must be in (0, 10] rad/s"),
    "run-policy-binary": Case(_run("--policy", "{binary}"), "not a loadable ONNX model"),
    "run-observe-nan": Case(_run("--observe-pose", "0,nan,0,0"), "--observe-pose"),
    "demo-episodes": Case(_args("demo", "--episodes", "0", "--out", "{root}/d"),
                          "--episodes"),
    "demo-rate": Case(_args("demo", "--rate", "inf", "--out", "{root}/d"), "--rate"),
    "demo-seed": Case(_args("demo", "--seed", "-1", "--out", "{root}/d"), "--seed"),
    "demo-policy-eps": Case(_args("demo", "--policy", "{policy.eps}", "--out", "{root}/d"),
                            "fkdrl.task.eps"),
    "demo-out-under-file": Case(_args("demo", "--out", "{afile}/d"), "--out: cannot create"),
}


def _snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                st = p.lstat()
                out[str(p)] = (st.st_mtime_ns, st.st_size)
    return out


def _invoke(argv: list[str]) -> int:
    status = main(argv)
    assert isinstance(status, int)
    return status


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_bad_input_is_one_clear_line(case: Case, files: Files, tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("FKDRL_LOG_DIR", str(tmp_path / "logs"))
    argv = case.argv(files)
    before = _snapshot(files.root, work)
    status = _invoke(argv)
    err = capsys.readouterr().err
    assert status == case.status, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fkdrl: error: "), err
    assert case.names in lines[0]
    assert _snapshot(files.root, work) == before, "a refused command changed files"
    assert not (tmp_path / "logs").exists(), "a refusal was treated as a bug"
    assert not files.pwned.exists()


def test_the_table_covers_every_verb(files: Files) -> None:
    argvs = [c.argv(files) for c in CASES.values()]
    verbs = {" ".join(a[:2]) if a[0] in ("robots", "calibrate", "bus", "mock") else a[0]
             for a in argvs}
    assert len(CASES) >= 40
    assert {"fk", "robots check", "train", "eval", "export", "run", "demo", "bus scan",
            "bus write", "mock serve", "calibrate show", "calibrate board",
            "calibrate wizard"} <= verbs


def test_refused_checkpoint_says_nothing_about_disabling_the_check(
        files: Files, capsys: pytest.CaptureFixture[str]) -> None:
    assert _invoke(["eval", "--run", str(files.evil_run)]) == 2
    err = capsys.readouterr().err
    assert "not a weights-only file, refused" in err
    for hint in ("weights_only=False", "add_safe_globals", "safe_globals", "WeightsUnpickler"):
        assert hint not in err
    assert not files.pwned.exists()


# -- the top-level handler --------------------------------------------------------------------


def test_an_unexpected_error_is_a_bug_report_with_a_log(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import hil.cli.robots

    def broken(args: Any) -> int:
        raise ZeroDivisionError("the robot list divided by zero")

    monkeypatch.setattr(hil.cli.robots, "cmd_list", broken)
    monkeypatch.setenv("FKDRL_LOG_DIR", str(tmp_path / "logs"))
    assert main(["robots", "list"]) == 1
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert "a bug in fkdrl" in lines[0] and "ZeroDivisionError" in lines[0]
    logs = list((tmp_path / "logs").iterdir())
    assert len(logs) == 1 and str(logs[0]) in lines[0]
    text = logs[0].read_text()
    assert "Traceback (most recent call last)" in text and "divided by zero" in text
    assert "command: fkdrl robots list" in text


def test_the_bug_log_falls_back_to_the_temporary_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import tempfile

    import hil.cli.robots

    monkeypatch.setattr(hil.cli.robots, "cmd_list", lambda args: 1 / 0)
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the log folder should be")
    monkeypatch.setenv("FKDRL_LOG_DIR", str(blocked))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    assert main(["robots", "list"]) == 1
    err = capsys.readouterr().err
    (log,) = (tmp_path / "tmp").iterdir()
    assert str(log) in err and "ZeroDivisionError" in log.read_text()


@pytest.mark.parametrize(("error", "status", "prefix"), [
    pytest.param(PermissionError(13, "Permission denied", "/srv/runs"), 2,
                 "fkdrl: error: Permission denied: /srv/runs", id="oserror"),
    pytest.param("hil.errors.PortClosedError", 2, "fkdrl: error: the port went away",
                 id="servo-bus-error"),
    pytest.param("hil.runner.SafeStop", 3, "fkdrl: safe stop: the port went away",
                 id="safe-stop"),
])
def test_typed_errors_are_one_line(error: Any, status: int, prefix: str,
                                   monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    import importlib

    import hil.cli.robots

    if isinstance(error, str):
        module, name = error.rsplit(".", 1)
        error = getattr(importlib.import_module(module), name)("the port\nwent away")

    def fail(args: Any) -> int:
        raise error

    monkeypatch.setattr(hil.cli.robots, "cmd_list", fail)
    assert main(["robots", "list"]) == status
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [err.strip()] and err.startswith(prefix)


def test_expected_error_names_resolve() -> None:
    import importlib

    for module, name in (*EXPECTED_ERRORS, *SAFE_STOP_ERRORS):
        cls = getattr(importlib.import_module(module), name)
        assert isinstance(cls, type) and issubclass(cls, Exception), (module, name)


def test_the_console_entry_point_prints_no_traceback(files: Files, tmp_path: Path) -> None:
    # The real process, through `python -m hil`: parse errors and a refused checkpoint.
    env = {**os.environ, "FKDRL_LOG_DIR": str(tmp_path / "logs"),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]),
                                          os.environ.get("PYTHONPATH", "")])}
    for argv, names in ((["run", "--robot", "arm4", "--port", SIM, "--protocol", "feetech",
                          "--policy", "x.onnx", "--rate", "inf"], "--rate"),
                        (["eval", "--run", str(files.evil_run)], "not a weights-only file")):
        out = subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True,
                             text=True, timeout=300, env=env, cwd=tmp_path, check=False)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
        assert names in out.stderr
    assert not files.pwned.exists()


# -- refused runs and their folders -----------------------------------------------------------


def test_a_finished_recording_without_episodes_can_be_run_into_again(tmp_path: Path) -> None:
    # What a run refused before its first episode leaves: run.json, finished, no episode.
    RunRecorder(tmp_path / "r", 4, {"verb": "run"}).finish({"refused": [{"index": 0}]})
    again = RunRecorder(tmp_path / "r", 4, {"verb": "run", "try": 2})
    assert again.meta["try"] == 2
    # A recording with an episode, or one still being written, is never replaced.
    ep = again.episode(0)
    ep.close("complete", {"success": True})
    again.finish({})
    from hil.recorder import RecordingError

    with pytest.raises(RecordingError, match="already holds"):
        RunRecorder(tmp_path / "r", 4, {})
    RunRecorder(tmp_path / "live", 4, {})
    with pytest.raises(RecordingError, match="already holds"):
        RunRecorder(tmp_path / "live", 4, {})


def test_a_refused_run_can_be_run_again_into_its_folder(
        files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The target is refused after the recording started (the arm connected, nothing moved):
    # the folder holds a finished run.json with no episode, and the same command again runs.
    out = tmp_path / "run"
    argv = _run("--target", "5,0.05,0.03,0.286,0.710,1.571", "--out", str(out))(files)
    for _ in range(2):
        assert _invoke(argv) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and "already holds" not in err
        assert err.strip().splitlines()[-1].startswith("fkdrl: error: target refused: target "
                                                       "x=5.000 m")
        assert sorted(p.name for p in out.iterdir()) == ["run.json"]


def test_a_refused_demo_can_be_run_again_into_its_folder(
        files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    argv = ["demo", "--calibration", str(files.cal["direction0"]), "--out", str(out)]
    for _ in range(2):
        assert _invoke(argv) == 2
        err = capsys.readouterr().err
        assert "servos.map.base_yaw.direction" in err and "already" not in err
        assert not out.exists() or not any(out.iterdir())


def test_the_shipped_files_still_load() -> None:
    # The bounds refuse no real file: the shipped policies and calibration.
    from policies.onnx_policy import OnnxPolicy

    for name in ("arm4", "arm7"):
        OnnxPolicy.load(shipped_policy_path(name), load_robot(name))
    cal = load_calibration(shipped_calibration_path("arm4-mock"), ARM4)
    assert cal.servo_map is not None and np.all([s.direction in (1, -1) for s in cal.servo_map])
