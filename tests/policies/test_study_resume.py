"""``fkdrl study`` resumes a run that was killed part-way from its checkpoint, and the run's
result is that of the run trained in one go; a checkpoint of other settings, or a damaged
one, is trained again from scratch; finished runs reach ``--results-into`` as they finish."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import pytest

from policies.algos.trainer import train
from policies.study import (
    Budget,
    RunSpec,
    StudyDir,
    StudySpec,
    build_run_config,
    resumable,
    run_study,
)

TINY_SET = ("task.targets=joints", "task.eps=0.05", "task.max_steps=4", "num_envs=8",
            "batch_size=32", "buffer_size=2000", "learning_starts=64", "eval_every=64",
            "eval_episodes=16", "hidden=32,32", "planner.episodes=4")


def _study(robot: str, steps: int = 320) -> StudySpec:
    return StudySpec(robots=(robot,), labels=("fk-td3",), seeds=(0,), budget=Budget(steps=steps),
                     env="fk", preset="fast", overrides=TINY_SET, test_episodes=20)


def _figures(root: Path, key: str) -> dict[str, Any]:
    """A finished run's result and evaluation curve, the wall-clock and provenance aside."""
    run = root / "runs" / key
    res = json.loads((run / "result.json").read_text(encoding="utf-8"))
    summary = {k: v for k, v in res["summary"].items() if k != "minutes"}
    with (run / "metrics.csv").open(encoding="utf-8") as fh:
        rows = [{k: v for k, v in r.items() if k != "time_s"} for r in csv.DictReader(fh)]
    return {"summary": summary, "test": res["test"], "metrics": rows,
            "actor": (run / "actor.pt").read_bytes()}


@pytest.fixture(scope="module")
def whole(tiny_robot_path: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The study's one run, trained in one go."""
    root = tmp_path_factory.mktemp("whole") / "study"
    spec = _study(tiny_robot_path)
    assert run_study(root, spec, stream=io.StringIO())["done"] == 1
    return _figures(root, spec.runs()[0].key)


def _killed_part_way(root: Path, spec: StudySpec, steps: int) -> Path:
    """What a worker killed after ``steps`` environment steps leaves in ``work/``: its run
    directory as of its last checkpoint, plus an evaluation row written after it."""
    run = spec.runs()[0]
    work = StudyDir(root).work_dir(run)
    train(build_run_config(spec, run), work, steps=steps, progress=False)
    with (work / "metrics.csv").open("a", encoding="utf-8") as fh:
        fh.write("after the checkpoint\n")
    return work


def test_a_killed_run_resumes_from_its_checkpoint_and_ends_as_the_whole_run(
        tiny_robot_path: str, tmp_path: Path, whole: dict[str, Any]) -> None:
    root, into = tmp_path / "study", tmp_path / "results"
    spec = _study(tiny_robot_path)
    _killed_part_way(root, spec, steps=128)
    log = io.StringIO()
    assert run_study(root, spec, stream=log, results_into=into)["done"] == 1
    key = spec.runs()[0].key
    assert f"{key}: resuming from its checkpoint" in log.getvalue()
    assert _figures(root, key) == whole
    res = json.loads((root / "runs" / key / "result.json").read_text(encoding="utf-8"))
    assert res["resumed_from"]["env_steps"] == 128 and res["restarted"] is None
    # The finished run reached the results folder as it finished, with the manifest.
    kept = json.loads((into / "runs" / key / "result.json").read_text(encoding="utf-8"))
    assert kept == res
    assert json.loads((into / "study.json").read_text())["collected"]["runs_finished"] == 1
    assert not (root / "work").exists() or not any((root / "work").iterdir())


def test_a_damaged_checkpoint_trains_the_run_again(tiny_robot_path: str, tmp_path: Path,
                                                   whole: dict[str, Any]) -> None:
    root = tmp_path / "study"
    spec = _study(tiny_robot_path)
    work = _killed_part_way(root, spec, steps=128)
    data = (work / "checkpoint.pt").read_bytes()
    (work / "checkpoint.pt").write_bytes(data[:len(data) // 2])
    assert run_study(root, spec, stream=io.StringIO())["done"] == 1
    key = spec.runs()[0].key
    assert _figures(root, key) == whole
    res = json.loads((root / "runs" / key / "result.json").read_text(encoding="utf-8"))
    assert res["resumed_from"] is None
    assert "cannot resume from its checkpoint" in res["restarted"]


def test_a_checkpoint_of_other_settings_is_not_resumed(tiny_robot_path: str,
                                                       tmp_path: Path) -> None:
    root = tmp_path / "study"
    other = StudySpec(robots=(tiny_robot_path,), labels=("fk-td3",), seeds=(0,),
                      budget=Budget(steps=320), env="fk", preset="fast",
                      overrides=(*TINY_SET, "critic_lr=0.002"), test_episodes=20)
    _killed_part_way(root, other, steps=64)
    spec = _study(tiny_robot_path, steps=128)
    log = io.StringIO()
    assert run_study(root, spec, stream=log)["done"] == 1
    assert "resuming" not in log.getvalue()
    res = json.loads((root / "runs" / spec.runs()[0].key / "result.json").read_text())
    assert res["resumed_from"] is None and res["summary"]["env_steps"] == 128


def test_what_a_study_resumes_from(tiny_robot_path: str, tmp_path: Path) -> None:
    spec = _study(tiny_robot_path)
    cfg = build_run_config(spec, spec.runs()[0])
    run = tmp_path / "run"
    train(cfg, run, steps=64, progress=False)
    assert resumable(run, cfg)
    assert not resumable(run, build_run_config(spec, RunSpec(spec.robots[0], "fk-td3", 1,
                                                             False)))  # another seed
    # A checkpoint of an earlier fkdrl (state.json without a format) resumes with new
    # episodes: not the uninterrupted run, so a study trains it again.
    state = json.loads((run / "state.json").read_text(encoding="utf-8"))
    (run / "state.json").write_text(json.dumps({k: v for k, v in state.items()
                                                if k != "format"}), encoding="utf-8")
    assert not resumable(run, cfg)
    (run / "state.json").write_text(json.dumps(state), encoding="utf-8")
    (run / "buffer.npz").unlink()
    assert not resumable(run, cfg)


def test_a_run_finished_but_not_moved_into_runs_is_kept(tiny_robot_path: str,
                                                        tmp_path: Path) -> None:
    from dataclasses import asdict

    from policies.study import train_one

    root = tmp_path / "study"
    spec = _study(tiny_robot_path, steps=64)
    run = spec.runs()[0]
    work = StudyDir(root).work_dir(run)
    # A worker that wrote result.json, then was stopped before the driver moved the run.
    res = train_one(spec.to_dict(), asdict(run), str(work))
    log = io.StringIO()
    assert run_study(root, spec, stream=log) == {"total": 1, "skipped": 1, "done": 0,
                                                  "failed": 0}
    assert f"{run.key}: finished before the study was stopped; moved into runs/" in \
        log.getvalue()
    assert json.loads((root / "runs" / run.key / "result.json").read_text()) == res
    assert not work.exists()


def test_a_worker_asked_to_stop_saves_its_run_and_writes_no_result(
        tiny_robot_path: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        whole: dict[str, Any]) -> None:
    from dataclasses import asdict

    import policies.study as study_mod

    root = tmp_path / "study"
    spec = _study(tiny_robot_path)
    run = spec.runs()[0]
    work = StudyDir(root).work_dir(run)
    # What SIGTERM (the study's stop) or SIGINT does in a worker (init_worker's handler).
    monkeypatch.setattr(study_mod, "_stop_asked", True)
    with pytest.raises(study_mod.StudyError, match=r"stopped by a signal at \d+ episodes; its "
                                                    "checkpoint is kept"):
        study_mod.train_one(spec.to_dict(), asdict(run), str(work))
    assert not (work / "result.json").exists() and resumable(work, build_run_config(spec, run))
    monkeypatch.setattr(study_mod, "_stop_asked", False)
    assert run_study(root, spec, stream=io.StringIO())["done"] == 1
    assert _figures(root, run.key) == whole


@pytest.mark.slow
def test_fkdrl_study_stopped_with_sigint_and_run_again_is_the_study_run_in_one_go(
        tiny_robot_path: str, tmp_path: Path, whole: dict[str, Any]) -> None:
    """End to end: ``fkdrl study`` in its own process, SIGINT once its run has evaluated
    (no periodic checkpoint yet: the worker saves on the study's stop), then again."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from hil.cli import main

    root = tmp_path / "study"
    argv = ["study", "--robots", tiny_robot_path, "--algos", "fk-td3", "--seeds", "0-0",
            "--steps", "320", "--preset", "fast", "--test-episodes", "20", "--out",
            str(root), "--workers", "1", "--set", "checkpoint_minutes=1000"]
    for item in TINY_SET:
        argv += ["--set", item]
    key = _study(tiny_robot_path).runs()[0].key
    metrics = root / "work" / key / "metrics.csv"
    proc = subprocess.Popen([sys.executable, "-c",
                             "import sys; from hil.cli import main; sys.exit(main())", *argv],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        while proc.poll() is None and not (metrics.is_file() and
                                           len(metrics.read_text().splitlines()) >= 2):
            time.sleep(0.05)
        assert proc.poll() is None, "the study finished before it was stopped"
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=300) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (root / "work" / key / "checkpoint.pt").is_file()  # saved on the stop
    assert main(argv) == 0
    res = json.loads((root / "runs" / key / "result.json").read_text(encoding="utf-8"))
    assert res["resumed_from"]["env_steps"] >= 64
    assert _figures(root, key) == whole
