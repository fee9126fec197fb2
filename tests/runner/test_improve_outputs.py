"""How ``fkdrl finetune`` and ``fkdrl improve`` write their outputs: a run is renamed into
place when whole, a folder in use is refused naming its holder, a lock left by a dead process
is taken over, and what can be refused is refused before anything is written or any session
runs.

Cheap parents: a run made from the shipped arm4 policy with 20 critic updates, and synthetic
recordings; fine-tunes of 10 updates.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from runner.test_finetune import _synthetic_recording

from hil.cli import build_parser, main
from policies.algos.run_dir import run_id
from policies.finetune import (
    FinetuneError,
    finetune,
    real_transitions,
)
from policies.from_policy import run_from_policy
from policies.locks import read_holder
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot
from policies.task import ReachTask

SHIPPED_RUN_ID = OnnxPolicy.load(shipped_policy_path("arm4"), load_robot("arm4")).metadata.run_id


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("outputs")
    start = d / "runs" / "start"
    run_from_policy(shipped_policy_path("arm4"), load_robot("arm4"), start, warmup_updates=20)
    _synthetic_recording(d / "rec", [3, 3, 2], ["complete", "complete", "stopped"])
    return {"dir": d, "start": start, "rec": d / "rec"}


@contextlib.contextmanager
def _holder(folder: Path) -> Iterator[subprocess.Popen[str]]:
    """Another process holding ``folder``'s lock as a writer does, until it is killed."""
    code = ("import sys, time\n"
            "from policies.finetune import hold\n"
            "with hold(sys.argv[1], 'a test'):\n"
            "    print('held', flush=True)\n"
            "    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()


# -- finetune ---------------------------------------------------------------------------------


def test_a_run_made_from_a_policy_is_named_by_its_final_folder(base: dict[str, Path]) -> None:
    cfg = json.loads((base["start"] / "config.json").read_text())
    assert cfg["run_id"].startswith("start-")
    assert json.loads((base["start"] / "summary.json").read_text())["run"] == str(base["start"])
    assert not list(base["start"].glob("*.lock"))
    assert not base["start"].with_name("start.partial").exists()


def test_an_interrupted_finetune_leaves_no_half_run_and_runs_again(
        base: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Interrupted, a fine-tune leaves ``--out`` absent (its work folder beside it); the same
    command then replaces that work folder and ends with a whole run named by ``--out``."""
    out = base["dir"] / "ft-interrupted"

    def interrupt(_: dict[str, Any]) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        finetune(base["start"], [base["rec"]], out, updates=10, progress=interrupt)
    partial = out.with_name(out.name + ".partial")
    assert not out.exists()
    assert (partial / "config.json").is_file() and (partial / "lineage.json").is_file()
    argv = ["finetune", "--run", str(base["start"]), "--episodes", str(base["rec"]),
            "--out", str(out), "--updates", "10", "--no-progress"]
    assert main(argv) == 0
    assert "on 8 recorded steps of 3 episodes" in capsys.readouterr().out
    assert not partial.exists()
    assert {p.name for p in out.iterdir()} >= {"actor.pt", "checkpoint.pt", "config.json",
                                               "lineage.json"}
    assert not list(out.glob("*.lock"))
    assert json.loads((out / "config.json").read_text())["run_id"].startswith("ft-interrupted-")
    assert json.loads((out / "summary.json").read_text())["run"] == str(out)
    lineage = json.loads((out / "lineage.json").read_text())
    assert lineage["parent"]["run_id"] == run_id(base["start"])
    assert main(["export", "--run", str(out), "--out", str(base["dir"] / "ft.onnx"),
                 "--parity-samples", "100"]) == 0
    # Whole now: the same command refuses to write over it.
    assert main(argv) == 2
    assert "already holds a run" in capsys.readouterr().err


def test_a_finetune_in_progress_is_never_replaced(base: dict[str, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = base["dir"] / "ft-busy"
    partial = out.with_name(out.name + ".partial")
    partial.mkdir()
    (partial / "config.json").write_text("{}")  # what the live writer has written so far
    argv = ["finetune", "--run", str(base["start"]), "--episodes", str(base["rec"]),
            "--out", str(out), "--updates", "10", "--no-progress"]
    with _holder(partial) as proc:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"in use by pid {proc.pid}" in err and err.count("\n") == 1
        assert (partial / "config.json").read_text() == "{}"
        assert not out.exists()
    # A work folder holding what no run writes is not taken for an unfinished run.
    (partial / "notes.txt").write_text("mine")
    assert main(argv) == 2
    assert "holds files no run writes" in capsys.readouterr().err
    assert (partial / "notes.txt").read_text() == "mine"


def test_a_half_run_written_in_place_is_refused_saying_so(
        base: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """What an interrupted fine-tune of an earlier version left: config and lineage only."""
    out = base["dir"] / "ft-legacy"
    out.mkdir()
    (out / "config.json").write_text("{}")
    (out / "lineage.json").write_text("{}")
    assert main(["finetune", "--run", str(base["start"]), "--episodes", str(base["rec"]),
                 "--out", str(out), "--updates", "10", "--no-progress"]) == 2
    assert "holds an unfinished run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "lineage.json"]


def test_a_diverged_finetune_is_not_made_a_run(base: dict[str, Path]) -> None:
    """A critic learning rate of 1e30 sends the losses to inf/nan within a few updates."""
    bad = base["dir"] / "runs" / "diverging"
    shutil.copytree(base["start"], bad)
    state = torch.load(bad / "checkpoint.pt", weights_only=True)
    for g in state["critic_opt"]["param_groups"]:
        g["lr"] = 1e30
    torch.save(state, bad / "checkpoint.pt")
    out = base["dir"] / "ft-diverged"
    with pytest.raises(FinetuneError, match=r"the fine-tuning diverged \(\w*_loss"):
        finetune(bad, [base["rec"]], out, updates=10, progress=False)
    assert not out.exists()


@pytest.mark.parametrize("arrival", [False, True])
def test_real_ratio_zero_is_the_planning_model_only(base: dict[str, Path], arrival: bool,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """``--real-ratio 0``: no batch draws a recorded step. With the arrival model the
    recordings still shape the model, and the summary says so; without it (and without FK
    planning: the parent is fkg-td3) they would serve nothing, which is refused."""
    out = base["dir"] / f"ft-ratio0-{arrival}"
    argv = ["finetune", "--run", str(base["start"]), "--episodes", str(base["rec"]),
            "--out", str(out), "--updates", "10", "--real-ratio", "0", "--no-progress"]
    if not arrival:
        assert main(argv) == 2
        assert "draws none of the 8 recorded steps" in capsys.readouterr().err
        assert not out.exists() and not out.with_name(out.name + ".partial").exists()
        return
    assert main([*argv, "--arrival"]) == 0
    text = capsys.readouterr().out
    assert "in the planning model only (--real-ratio 0): no batch drew the 8 recorded" in text
    assert "they served the arrival model" in text
    lineage = json.loads((out / "lineage.json").read_text())
    assert lineage["real_ratio"] == 0 and lineage["recordings_used_for"] == ["arrival model"]


def test_a_recording_given_twice_is_refused(base: dict[str, Path], tmp_path: Path) -> None:
    task = ReachTask(load_robot("arm4"))
    same = base["rec"].parent / "." / base["rec"].name
    with pytest.raises(FinetuneError, match="given twice"):
        real_transitions(task, [base["rec"], same])
    shutil.copytree(base["rec"], tmp_path / "copy")
    with pytest.raises(FinetuneError, match=r"episode_0000\.parquet.* is the same episode as"):
        real_transitions(task, [base["rec"], tmp_path / "copy"])
    assert len(real_transitions(task, [base["rec"]])) == 8


# -- improve ----------------------------------------------------------------------------------


def _improve(out: Path, *extra: str) -> list[str]:
    return ["improve", "--robot", "arm4", "--policy", "shipped:arm4", "--mock",
            "--rounds", "1", "--episodes-per-round", "3", "--updates", "10",
            "--out", str(out), *extra]


def test_improve_on_a_folder_in_use_is_refused_and_a_dead_holders_lock_taken_over(
        base: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = base["dir"] / "imp-busy"
    argv = _improve(out, "--runs", str(base["dir"] / "none"))
    with _holder(out) as proc:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{out} is in use by pid {proc.pid}" in err and err.count("\n") == 1
        assert all(p.suffix == ".lock" for p in out.iterdir())  # nothing but the lock
        dead = proc.pid
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # The lock file still names the dead process; the next improve takes the lock over (and
    # here goes on to refuse the improve.json it finds).
    assert read_holder(out).pid == dead  # type: ignore[union-attr]
    (out / "improve.json").write_text("[]")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "in use" not in err and "a list, not an object" in err
    assert read_holder(out).pid == os.getpid()  # type: ignore[union-attr]


@pytest.mark.parametrize(("state", "message"), [
    ([], "a list, not an object"),
    ({"format": "fkdrl-improve/1", "settings": {}, "rounds": {}}, "rounds is not a list"),
    ({"format": "fkdrl-improve/1", "rounds": ["x"]}, "rounds[0] is not round 0"),
    ({"format": "fkdrl-improve/1", "rounds": [{"round": 0, "policy": 3, "robot": "arm4"}]},
     "rounds[0].policy is not a string"),
    ({"format": "fkdrl-improve/1", "rounds": [{"round": 0, "policy": "p", "robot": "arm4",
                                               "session": {"episodes": 3}}]},
     "rounds[0].session names no recording"),
])
def test_an_improve_json_of_the_wrong_shape_is_refused(
        base: dict[str, Path], tmp_path: Path, state: Any, message: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "imp"
    out.mkdir()
    (out / "improve.json").write_text(json.dumps(state))
    assert main(_improve(out, "--runs", str(base["dir"] / "none"))) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_improve_seeds_are_bounded_so_every_session_seed_is_valid(
        base: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli.improve import MAX_SEED, PROBE_SEED

    assert main(_improve(tmp_path / "imp", "--seed", "4294967295")) == 2
    assert f"[0, {MAX_SEED}]" in capsys.readouterr().err
    assert not (tmp_path / "imp").exists()
    # The largest seed's round and probe seeds are seeds a session takes.
    for derived in (MAX_SEED * 1000, MAX_SEED * 1000 + PROBE_SEED):
        ns = build_parser().parse_args(["demo", "--seed", str(derived)])
        assert ns.seed == derived
    assert main(["improve", "--help"]) == 0
    assert f"0 to {MAX_SEED}" in " ".join(capsys.readouterr().out.split())


@pytest.fixture
def no_session(monkeypatch: pytest.MonkeyPatch) -> None:
    import hil.cli.improve as improve

    def session(*a: Any, **k: Any) -> Any:
        raise AssertionError("a session ran")

    monkeypatch.setattr(improve, "_session", session)


def _edited_run(base: dict[str, Path], name: str, **config: Any) -> Path:
    """A copy of the start run, alone in its folder, with ``config`` in its config.json."""
    run = base["dir"] / "edited" / name / "run"
    shutil.copytree(base["start"], run)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, **config}))
    return run


def test_improve_checks_run_policy_and_robot_before_any_session(
        base: dict[str, Path], no_session: None, capsys: pytest.CaptureFixture[str]) -> None:
    other_robot = _edited_run(base, "arm7", robot="arm7", robot_sha256=load_robot("arm7").sha256,
                              run_id=SHIPPED_RUN_ID)
    truncated = _edited_run(base, "truncated", run_id=SHIPPED_RUN_ID)
    data = (truncated / "checkpoint.pt").read_bytes()
    (truncated / "checkpoint.pt").write_bytes(data[:len(data) // 2])
    cases = [
        (["--run", str(other_robot)], "is not the run's robot 'arm7'"),
        (["--run", str(truncated)], "checkpoint.pt: cannot read weights"),
        (["--run", str(base["start"])], f"was exported from run {SHIPPED_RUN_ID!r}"),
        # Found by its run id under --runs, and unreadable: refused, not skipped.
        (["--runs", str(truncated.parent)], "checkpoint.pt: cannot read weights"),
    ]
    for i, (extra, message) in enumerate(cases):
        out = base["dir"] / f"imp-checked-{i}"
        assert main(_improve(out, *extra)) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (extra, err)
        assert not out.exists()


def test_improve_refuses_a_round_whose_finetune_diverged(
        base: dict[str, Path], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The NaN checkpoint is not promoted to round-0/run; improve says why, and keeps the
    round's session for the next try."""
    import hil.cli.improve as improve

    diverging = _edited_run(base, "diverging", run_id=SHIPPED_RUN_ID)
    state = torch.load(diverging / "checkpoint.pt", weights_only=True)
    for g in state["critic_opt"]["param_groups"]:
        g["lr"] = 1e30
    torch.save(state, diverging / "checkpoint.pt")

    def session(args: Any, robot: str, policy: Path, out: Path, seed: int, *,
                probe: bool = False) -> tuple[dict[str, Any], int]:
        shutil.copytree(base["rec"], out / "recording")
        return {"episodes": 3, "success_rate": 0.0, "mean_steps": 8 / 3}, 0

    monkeypatch.setattr(improve, "_session", session)
    out = base["dir"] / "imp-diverged"
    assert main(_improve(out, "--run", str(diverging), "--strategy", "finetune")) == 2
    err = capsys.readouterr().err
    assert "round 0: fine-tuning refused: the fine-tuning diverged" in err
    assert not (out / "round-0" / "run").exists()
    saved = json.loads((out / "improve.json").read_text())
    assert saved["rounds"][0]["session"]["episodes"] == 3
    assert saved["rounds"][0]["learned"] is None and "tuned" not in saved["rounds"][0]


def test_improve_round_runs_are_named_by_their_final_folder(
        base: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """round-R/run is trained in round-R/run.partial: its run id and its child's lineage name
    round-R/run."""
    import hil.cli.improve as improve
    import policies.export

    def session(args: Any, robot: str, policy: Path, out: Path, seed: int, *,
                probe: bool = False) -> tuple[dict[str, Any], int]:
        # Each round's episodes of other lengths: byte-equal episodes would be refused.
        steps = [[3, 2], [4, 1], [5]][seed % 1000]
        _synthetic_recording(out / "recording", steps, ["complete"] * len(steps))
        return {"episodes": len(steps), "success_rate": 0.0, "mean_steps": 2.5}, 0

    def export(run: Path, out: Path, **k: Any) -> Any:
        shutil.copy(shipped_policy_path("arm4"), out)  # the next round runs a stand-in

    monkeypatch.setattr(improve, "_session", session)
    monkeypatch.setattr(policies.export, "export_run", export)
    out = base["dir"] / "imp-names"
    assert main(_improve(out, "--run", str(_edited_run(base, "named", run_id=SHIPPED_RUN_ID)),
                         "--strategy", "finetune", "--rounds", "2")) == 0
    r0, r1 = out / "round-0" / "run", out / "round-1" / "run"
    assert run_id(r0).startswith("run-") and run_id(r1).startswith("run-")
    parent = json.loads((r1 / "lineage.json").read_text())["parent"]
    assert parent["run_id"] == run_id(r0) and parent["directory"] == str(r0)
    assert not list(out.rglob("*.partial")) and not list(r0.glob("*.lock"))
