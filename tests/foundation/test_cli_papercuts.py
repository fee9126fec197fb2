"""Small faults of the command line a new user met (issue 24), each pinned down."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import build_parser, check_robot_bus_args, main

TARGET = "0.17,0.05,0.03,0.286,0.710,1.571"


def _fkdrl(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=120, check=False, cwd=cwd)


@pytest.mark.parametrize(("robot", "family"), [("arm4", "feetech"), ("arm7", "dynamixel")])
def test_run_protocol_defaults_to_the_robots_servo_family(robot: str, family: str) -> None:
    args = build_parser().parse_args(["run", "--robot", robot, "--port", "/dev/null",
                                      "--policy", f"shipped:{robot}", "--target", TARGET])
    assert args.protocol is None
    check_robot_bus_args(args)
    assert args.protocol == family


def test_run_protocol_given_is_kept_and_its_bauds_checked() -> None:
    args = build_parser().parse_args(["run", "--robot", "arm4", "--port", "/dev/null",
                                      "--protocol", "lx", "--policy", "shipped:arm4",
                                      "--baud", "1000000"])
    with pytest.raises(Exception, match="lx servos talk at"):
        args.check_args(args)


def test_a_missing_port_is_named_once_with_a_hint(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    port = str(tmp_path / "ttyUSB9")
    assert main(["run", "--robot", "arm4", "--port", port, "--policy", "shipped:arm4",
                 "--target", TARGET, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count(port) == 1, err
    assert "no such device" in err and "fkdrl bus ports" in err
    assert main(["bus", "read", "--port", port, "--protocol", "feetech", "--ids", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count(port) == 1 and "fkdrl bus ports" in err, err


def test_a_refused_target_is_said_once_and_pybullet_keeps_quiet(tmp_path: Path) -> None:
    out = _fkdrl("run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0",
                 "--policy", "shipped:arm4", "--target", "0.5,0.5,0.5,0,0,0",
                 "--out", str(tmp_path / "rec"), cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("is outside the arm4 workspace") == 1, out.stderr
    assert "target refused" in out.stderr
    assert "pybullet build time" not in out.stderr


def test_pybullet_import_passes_other_stderr_output_on(capfd: pytest.CaptureFixture[str]
                                                       ) -> None:
    from policies.pybullet_import import BANNER, _stderr_without

    with _stderr_without(BANNER):
        os.write(2, b"pybullet build time: today\nreal trouble\n")
    assert capfd.readouterr().err == "real trouble\n"


def test_demo_judge_help_names_no_flag_demo_lacks(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--judge" in text and "needs --camera" not in text


def test_tool_board_dictionary_default_is_the_tool_boards() -> None:
    from calibration.boards import default_tool_board

    parser = build_parser()
    wizard = parser.parse_args(["calibrate", "wizard", "--robot", "arm4", "--mock"])
    hand_eye = parser.parse_args(["calibrate", "hand-eye", "--robot", "arm4", "--mock",
                                  "--out", "cal.json"])
    assert wizard.tool_dict == hand_eye.dict == default_tool_board().dictionary == "4X4_50"


def test_intrinsics_takes_shipped_names() -> None:
    from policies.assets import resolve_calibration

    args = build_parser().parse_args(["calibrate", "hand-eye", "--robot", "arm4", "--mock",
                                      "--intrinsics", "shipped:arm4-mock", "--out", "cal.json"])
    assert args.intrinsics == resolve_calibration("shipped:arm4") and args.intrinsics.is_file()


def test_calibrate_show_prints_the_tool_marker(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "show", "shipped:arm4"]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("tool marker ArUco 4X4_50 id 42, 40.0 mm; at (")
    assert "mm in the tool frame; RMS" in line


def test_curves_dash_only_training(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from hil.cli.plot import curves_figure

    (tmp_path / "metrics.csv").write_text(
        "time_s,env_steps,eval_success,train_success,eval_reward,train_reward,"
        "eval_pos_p50_mm,eval_rot_p50_deg\n10,1000,1.0,0.05,20,5,1.2,0.4\n", encoding="utf-8")
    fig = curves_figure([tmp_path])
    styles = {ln.get_gid().split(":")[1]: (ln.get_linestyle(), ln.get_marker())
              for ax in fig.axes for ln in ax.lines if ln.get_gid()}
    dashed = {key for key, (ls, _) in styles.items() if ls == "--"}
    assert dashed == {"train_success", "train_reward"}
    assert styles["eval_pos_p50_mm"][1] != styles["eval_rot_p50_deg"][1]
    legends = [t.get_text() for ax in fig.axes if ax.get_legend()
               for t in ax.get_legend().get_texts()]
    assert "training (exploring)" in legends and "eval rotation (deg)" in legends


def test_training_progress_line_labels_the_exploring_success(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    out = _fkdrl("train", "--robot", "arm4", "--steps", "512", "--set", "eval_episodes=2",
                 "--set", "log_seconds=0", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("["))
    assert "| explore: reward" in line and "% | eval " in line


def test_demo_summary_says_the_cameras_own_error(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli.run import print_summary

    stats = {"mean": 0.0009, "median": 0.0009}
    summary = {"episodes": 1, "successes": 1, "success_rate": 1.0, "mean_steps": 1.0,
               "mean_steps_success": 1.0, "final_pos_error_fk_m": stats,
               "final_rot_error_fk_rad": stats, "final_pos_error_obs_m": {"mean": 0.0019,
                                                                         "median": 0.0013},
               "final_pos_error_true_m": stats, "final_rot_error_true_rad": stats,
               "camera_tool_error_m": {"mean": 0.0014, "median": 0.0006, "max": 0.005},
               "loop": {"requested_hz": 100.0, "achieved_hz": 100.0, "ticks": 10,
                        "jitter_p50_s": 0.0, "jitter_p99_s": 0.0, "overruns": 0}}
    print_summary(summary, "fkdrl demo")
    out = capsys.readouterr().out
    assert "camera (tool marker) position mean 1.9 mm" in out
    assert ("camera vs true tool marker pose mean 1.4 mm, median 0.6 mm, max 5.0 mm from the "
            "true tool (the camera's own error") in out


def test_wizard_without_a_person_at_stdin_is_refused(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "hil", "calibrate", "wizard", "--robot", "arm4",
                          "--port", "simservo://arm4?realtime=0", "--camera", "0", "--out",
                          str(tmp_path / "cal.json")], capture_output=True, text=True,
                         timeout=120, check=False, cwd=tmp_path, stdin=subprocess.DEVNULL)
    assert out.returncode == 2, out.stderr
    assert "no answer on stdin" in out.stderr and "internal error" not in out.stderr


def test_improve_refuses_the_mocks_clock_on_a_real_arm(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """--clock sim is lock-step simulated time, which only the mock has: with --port it is a
    refusal before anything is opened or recorded."""
    code = main(["improve", "--robot", "arm4", "--policy", "shipped:arm4", "--port", "/dev/null",
                 "--calibration", "shipped:arm4", "--camera", "0", "--clock", "sim",
                 "--out", str(tmp_path / "imp")])
    assert code == 2
    assert "--clock sim is the mock's" in capsys.readouterr().err
    assert not (tmp_path / "imp").exists()


def test_improve_refuses_a_port_that_does_not_open_before_any_work(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing adapter is named at once, not after the critics' warm-up (minutes)."""
    code = main(["improve", "--robot", "arm4", "--policy", "shipped:arm4",
                 "--port", str(tmp_path / "ttyUSB9"), "--calibration", "shipped:arm4",
                 "--camera", "0", "--out", str(tmp_path / "imp")])
    assert code == 2
    err = capsys.readouterr().err
    assert "no such device" in err and "fkdrl bus ports" in err and err.count("\n") == 1
    assert not (tmp_path / "imp").exists()


def test_study_seeds_zero_says_how_to_ask_for_seed_zero(capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """--seeds 5 is a count (seeds 0-4), so --seeds 0 is no study: the refusal names the
    spelling of seed 0 alone."""
    from hil.cli.study import _seeds

    assert _seeds("0-0") == [0] and _seeds("0,") == [0]
    assert main(["study", "--robots", "arm4", "--seeds", "0", "--steps", "100",
                 "--out", "unused"]) == 2
    assert "seed 0 alone is 0-0" in capsys.readouterr().err
