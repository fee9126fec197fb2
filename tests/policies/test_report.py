"""``fkdrl report``: figures and the table from a study directory (a synthetic one with known
numbers, so the table's arithmetic is checked, not just its presence)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from hil.cli import main
from policies.study import Budget, StudySpec, write_json_atomic

pytest.importorskip("matplotlib")

from policies.report import PAPER, ReportError, build_report, family_kind

PNG = b"\x89PNG\r\n\x1a\n"


def write_run(root: Path, robot: str, label: str, seed: int, success: list[float],
              test_success: float, reward: float, minutes: float) -> None:
    """A finished run: metrics.csv with evaluations every 1,000 steps and 30 s, and its
    result.json."""
    key = f"{robot}/{label}/seed{seed}"
    run_dir = root / "runs" / key
    run_dir.mkdir(parents=True)
    fields = ["time_s", "env_steps", "episodes", "updates", "eval_success", "eval_reward",
              "eval_pos_p50_mm"]
    with (run_dir / "metrics.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for i, s in enumerate(success, 1):
            w.writerow({"time_s": 30.0 * i, "env_steps": 1000 * i, "episodes": 60 * i,
                        "updates": 100 * i, "eval_success": s, "eval_reward": 20 * s,
                        "eval_pos_p50_mm": 50 * (1.01 - s)})
    algo, um = (label[:-3], True) if label.endswith("-um") else (label, False)
    (run_dir / "config.json").write_text(json.dumps({"algo": algo, "seed": seed}))
    (run_dir / "actor.pt").write_bytes(b"weights")
    write_json_atomic(run_dir / "result.json", {
        "run": {"robot": robot, "algo": algo, "seed": seed, "update_matched": um},
        "key": key, "label": label, "train_wall_s": minutes * 60,
        "summary": {"env_steps": 1000 * len(success), "updates": 100 * len(success),
                    "minutes": minutes, "best_eval_success": max(success)},
        "test": {"success_rate": test_success, "average_reward": reward,
                 "pos_error_mm": {"p50": 3.0}, "episodes": 100, "seed": 12345}})


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    root = tmp_path / "study"
    spec = StudySpec(robots=("arm7",), labels=("td3", "fk-td3"), seeds=(0, 1),
                     budget=Budget(steps=4000))
    root.mkdir()
    write_json_atomic(root / "study.json", {
        "format": "fkdrl-study/1", "study": spec.to_dict(), "created": "t",
        "invocations": [{"command": ["fkdrl", "study", "--steps", "4000"], "workers": 1,
                         "engine": "local", "versions": {"torch": "2.13.0"},
                         "machine": {"cpu_model": "Test CPU", "cpu_count": 2,
                                     "memory_gib": 8, "system": "Linux"}}]})
    # td3 never reaches 95%: training time = the whole run (2 min). fk-td3 reaches it at the
    # 3rd evaluation (90 s) on seed 0 and the 2nd (60 s) on seed 1.
    write_run(root, "arm7", "td3", 0, [0.0, 0.1, 0.2, 0.3], 0.10, 4.0, 2.0)
    write_run(root, "arm7", "td3", 1, [0.0, 0.2, 0.3, 0.5], 0.30, 6.0, 2.0)
    write_run(root, "arm7", "fk-td3", 0, [0.1, 0.5, 0.95, 1.0], 0.90, 19.0, 2.0)
    write_run(root, "arm7", "fk-td3", 1, [0.2, 0.96, 0.97, 0.99], 1.00, 21.0, 2.0)
    return root


def test_report_figures_and_table(study_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(study_dir)]) == 0
    out = study_dir / "report"
    printed = capsys.readouterr().out.split()
    names = {"curves_arm7_steps.png", "curves_arm7_updates.png", "curves_arm7_time.png",
             "bars_arm7.png", "report.md"}
    assert {Path(p).name for p in printed} == names
    for name in names - {"report.md"}:
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    md = (out / "report.md").read_text()
    assert "Runs finished: 4 of 4" in md and "Test CPU, 2 CPUs" in md
    assert "fkdrl study --steps 4000" in md
    assert "250 full-length episodes, 0.2% of it" in md  # 4,000 steps / 16 vs 120,000
    rows = {line.split(" | ")[0].strip("| "): line for line in md.splitlines()
            if line.startswith("| ")}
    # test success: td3 (10, 30) -> 20.0 ± 14.1; fk-td3 (90, 100) -> 95.0 ± 7.1
    assert "| 20.0 ± 14.1 | 10-30 | 0/2 |" in rows["TD3"]
    assert "| 95.0 ± 7.1 | 90-100 | 1/2 |" in rows["FK-TD3"]
    # reached 95% eval on both seeds at 90 s and 60 s: 1.25 ± 0.35 min, 2,500 ± 707 steps
    assert "| 2/2 | 1.25 ± 0.35 | 2,500 ± 707 | 250 ± 71 |" in rows["FK-TD3"]
    assert "| 0/2 | - | - | - | 2.00 ± 0.00 |" in rows["TD3"]
    # the pair against the paper: +87 pts and -18% claimed; measured +75 pts, -38%
    # (rewards 5 and 20: +15.00; the paper gives a reward only for DDPG)
    pair = rows["FK-TD3 vs TD3"]
    assert f"| +{PAPER['arm7']['td3']['success_gain_pts']} | +75.0 | - | - | - | +15.00 |" in pair
    assert pair.endswith("| -18% | -38% |")


def test_report_of_chosen_seeds(study_dir: Path) -> None:
    build_report(study_dir, study_dir / "r", seeds=[1])
    md = (study_dir / "r" / "report.md").read_text()
    assert "Runs finished: 2 of 2" in md and "Seeds reported: 1 (of 0, 1" in md
    assert "| FK-TD3 | 1 | 100.0 ± 0.0 | 100-100 | 1/1 |" in md
    with pytest.raises(ReportError, match="no finished runs with seeds"):
        build_report(study_dir, study_dir / "r", seeds=[7])


def test_report_refuses_a_study_without_finished_runs(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    with pytest.raises(ReportError, match="not a study"):
        build_report(tmp_path, tmp_path / "r")
    study_dir = tmp_path / "s"
    study_dir.mkdir()
    spec = StudySpec(robots=("arm4",), labels=("td3",), seeds=(0,), budget=Budget(steps=1))
    (study_dir / "study.json").write_text(json.dumps(
        {"format": "fkdrl-study/1", "study": spec.to_dict(), "invocations": []}))
    assert main(["report", str(study_dir)]) == 2
    assert "no finished runs yet" in capsys.readouterr().err


def test_family_kind() -> None:
    assert family_kind("fk-sac") == ("sac", "fk")
    assert family_kind("fkg-ddpg") == ("ddpg", "fkg")
    assert family_kind("td3-um") == ("td3", "um")
    assert family_kind("sac") == ("sac", "plain")


def test_report_counts_only_results_the_study_vouches_for(
        study_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    runs = study_dir / "runs"

    def edit(key: str, change: object) -> None:
        path = runs / key / "result.json"
        res = json.loads(path.read_text())
        res = change(res) if callable(change) else change
        path.write_text(json.dumps(res))

    # A 500 % test success on td3 seed 1: it would count as a seed >= 95 %.
    edit("arm7/td3/seed1", lambda r: {**r, "test": {**r["test"], "success_rate": 5.0}})
    # A robot the study never trained: one relabelled copy of a result.
    shutil.copytree(runs / "arm7/fk-td3/seed0", runs / "arm99/fk-td3/seed0")
    edit("arm99/fk-td3/seed0", lambda r: {**r, "key": "arm99/fk-td3/seed0",
                                          "run": {**r["run"], "robot": "arm99"}})
    # The same seed twice: a copy under another spelling of its directory, and a copy that
    # claims a seed of the study it was not trained with.
    shutil.copytree(runs / "arm7/fk-td3/seed0", runs / "arm7/fk-td3/seed00")
    (runs / "arm7/td3/seed0/result.json").write_text("[1, 2]")  # a list
    with (runs / "arm7/fk-td3/seed1/metrics.csv").open("a") as fh:
        fh.write("150,5000,300,500,2.0,40,0.1\n")  # an evaluation 200 % successful

    assert main(["report", str(study_dir)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"fkdrl report: rejected {runs}/arm7/fk-td3/seed00: 'seed00' is not a seed "
        "directory (seed0, seed1, ...)",
        f"fkdrl report: rejected {runs}/arm7/fk-td3/seed1: metrics.csv: eval_success must "
        "be in [0, 1], got 2.0",
        f"fkdrl report: rejected {runs}/arm7/td3/seed0: result.json holds a list, not a "
        "run's result",
        f"fkdrl report: rejected {runs}/arm7/td3/seed1: result.json: test.success_rate must "
        "be in [0, 1], got 5.0",
        f"fkdrl report: rejected {runs}/arm99/fk-td3/seed0: robot 'arm99' is not in the "
        "study (arm7)"]
    out = study_dir / "report"
    assert not list(out.glob("*arm99*"))  # no section grew for the robot
    md = (out / "report.md").read_text()
    assert "Runs finished: 1 of 4" in md and "* Left out: 5 directories" in md
    assert "  - `arm7/td3/seed1`: result.json: test.success_rate must be in [0, 1]" in md
    assert "arm99 (" not in md
    rows = {line.split(" | ")[0].strip("| "): line for line in md.splitlines()
            if line.startswith("| ")}
    assert "TD3" not in rows  # neither td3 result is counted
    assert rows["FK-TD3"].startswith("| FK-TD3 | 1 | 90.0 ± 0.0 | 90-90 | 0/1 |")


def test_result_relabelled_to_another_seed_of_the_study_is_rejected(study_dir: Path) -> None:
    runs = study_dir / "runs"
    # seed1's directory holding seed0's result: that seed would be counted twice.
    shutil.copy(runs / "arm7/td3/seed0/result.json", runs / "arm7/td3/seed1/result.json")
    notes: list[str] = []
    build_report(study_dir, study_dir / "r", note=notes.append)
    assert notes == [f"rejected {runs}/arm7/td3/seed1: result.json says seed 0, its "
                     "directory arm7/td3/seed1 is 1"]
    md = (study_dir / "r" / "report.md").read_text()
    assert "| TD3 | 1 | 10.0 ± 0.0 |" in md


def test_report_of_nothing_but_rejected_results_says_why(study_dir: Path) -> None:
    for path in (study_dir / "runs").glob("*/*/*/result.json"):
        path.write_text("{}")
    with pytest.raises(ReportError, match=r"no finished runs yet .*; 4 rejected: rejected "
                                          r".*result.json: missing field 'run'"):
        build_report(study_dir, study_dir / "r")
