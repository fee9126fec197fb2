"""Fine-tuning on recorded episodes: ``fkdrl finetune`` and ``fkdrl improve`` on the mock.

A small run of the arm4 reach task is trained once, its policy runs on a worn mock arm
through the demo's runner and recorder, and the recordings feed the fine-tuning. The arm is
``worn-x2`` (the hand-derived servo loop with every magnitude doubled): on ``worn``, whose loop
is now the identified STS3215, the policy lands within the task's tolerance in one step, and
fine-tuning would have too few steps to learn from.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from hil.cli import main
from policies.algos.run_dir import read_config, run_id
from policies.episodes import episode_transitions, load_run
from policies.evaluate import rollout_fk
from policies.finetune import FinetuneError, real_transitions
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.task import ReachTask


def _digest(directory: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.iterdir())}


@pytest.fixture(scope="module")
def parent(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A briefly trained arm4 run, its exported policy, and a worn-arm recording of it. One
    actor head and no table term, as the parents of docs/finetune.md's proof (with the
    three-head default, 300 updates halved the error less: 5.6 -> 3.1 mm)."""
    d = tmp_path_factory.mktemp("finetune")
    run, policy = d / "runs" / "arm4", d / "arm4.onnx"
    assert main(["train", "--robot", "arm4", "--algo", "fkg-td3", "--preset", "fast",
                 "--steps", "12288", "--set", "eval_episodes=20", "--set", "eval_every=6144",
                 "--set", "learning_starts=2048", "--set", "heads=1", "--set", "table_reg=0",
                 "--out", str(run), "--no-progress"]) == 0
    assert main(["export", "--run", str(run), "--out", str(policy),
                 "--parity-samples", "200"]) == 0
    assert main(["demo", "--clock", "sim", "--policy", str(policy), "--realism", "worn-x2", "--realism-seed", "1",
                 "--episodes", "6", "--max-steps", "3", "--seed", "5",
                 "--out", str(d / "worn")]) == 0
    recording = d / "worn" / "recording"
    rec = load_run(recording)
    steps = sum(len(episode_transitions(e.table(), e.status).reward) for e in rec.episodes)
    # Episodes that time out give 3 steps each; the worn arm lets some succeed sooner.
    assert len(rec.episodes) == 6 and 12 <= steps <= 18
    return {"dir": d, "run": run, "policy": policy, "recording": recording, "steps": steps}


def test_recomputed_rewards_equal_the_recorded_ones(parent: dict[str, Any]) -> None:
    model = load_robot("arm4")
    task = ReachTask(model, read_config(parent["run"]).task)
    real = real_transitions(task, [parent["recording"]], "fk")
    rec = load_run(parent["recording"])
    recorded = np.concatenate([episode_transitions(e.table(), e.status).reward
                               for e in rec.episodes])
    assert len(real) == len(recorded) == parent["steps"]
    np.testing.assert_allclose(real.reward, recorded, rtol=1e-9, atol=1e-9)


def test_the_camera_judge_rewards_the_observed_tool(parent: dict[str, Any],
                                                     tmp_path: Path) -> None:
    """Judged by camera, a step's reward comes from the tool pose the marker gave; a
    recording without a single observation is refused, saying so."""
    model = load_robot("arm4")
    task = ReachTask(model, read_config(parent["run"]).task)
    fk_judged = real_transitions(task, [parent["recording"]], "fk")
    cam = real_transitions(task, [parent["recording"]], "camera")
    assert len(cam) == len(fk_judged) == parent["steps"]  # the marker was seen after every step
    assert not np.allclose(cam.reward, fk_judged.reward)  # a worn arm: FK is not the tool
    rec = load_run(parent["recording"])
    seen = np.concatenate([episode_transitions(e.table(), e.status).next_p_obs
                           for e in rec.episodes])
    d = task.distance(seen, cam.obs[:, task.n + 6:])
    np.testing.assert_array_equal(cam.terminated, task.success(d))
    _synthetic_recording(tmp_path / "blind", [2], ["complete"])
    with pytest.raises(FinetuneError, match="2 steps without a camera observation"):
        real_transitions(ReachTask(model), [tmp_path / "blind"], "camera")


def test_finetune_learns_the_arm_keeps_the_recording_and_names_its_lineage(
        parent: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    before = _digest(parent["recording"])
    out = parent["dir"] / "runs" / "arm4-ft"
    assert main(["finetune", "--run", str(parent["run"]), "--episodes",
                 str(parent["recording"]), "--out", str(out), "--arrival", "--updates", "300",
                 "--no-progress"]) == 0
    assert f"on {parent['steps']} recorded steps of 6 episodes" in capsys.readouterr().out
    assert _digest(parent["recording"]) == before  # recordings are only read
    lineage = json.loads((out / "lineage.json").read_text())
    assert lineage["parent"]["run_id"] == run_id(parent["run"])
    files = {Path(f["path"]).name: f["sha256"] for f in lineage["episode_files"]}
    assert files == {k: v for k, v in before.items() if k.endswith(".parquet")}

    # The actor changed, and in the arrival model of the recorded arm (where its joints
    # settle when commanded) it lands closer to the recorded targets than its parent.
    from policies.algos.run_dir import load_actor, load_run_arrival

    cfg = read_config(out)
    task = ReachTask(load_robot("arm4"), cfg.task)
    arrival = load_run_arrival(out, cfg, task.model)
    real = real_transitions(task, [parent["recording"]], "fk")
    goals = real.obs[::3, task.n + 6:]
    starts = real.obs[::3, :task.n]
    results = {}
    for name, run in (("parent", parent["run"]), ("fine-tuned", out)):
        actor = load_actor(run, read_config(run), task)

        def policy(obs: np.ndarray, actor: torch.nn.Module = actor) -> np.ndarray:
            with torch.no_grad():
                a = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            return task.joints_from_action(a.astype(np.float64))

        results[name] = rollout_fk(task, policy, starts, goals, arrival)["pos_error"]
    assert np.median(results["fine-tuned"]) < 0.5 * np.median(results["parent"])

    policy_file = parent["dir"] / "ft.onnx"
    assert main(["export", "--run", str(out), "--out", str(policy_file),
                 "--parity-samples", "200"]) == 0
    meta = OnnxPolicy.load(policy_file, load_robot("arm4")).metadata
    assert meta.lineage is not None
    assert meta.lineage["parent"]["run_id"] == run_id(parent["run"])
    assert {Path(f["path"]).name for f in meta.lineage["episode_files"]} == set(files)


@pytest.mark.parametrize(("argv", "message"), [
    (["--run", "nowhere"], "not a run directory"),
    (["--algo", "fkg-sac"], "critics and optimisers are TD3's"),
    (["--robot", "arm7"], "planning robot 'arm7'"),
    ([], "give a budget"),
])
def test_finetune_refusals_name_the_problem(parent: dict[str, Any], argv: list[str],
                                            message: str, capsys: pytest.CaptureFixture[str]
                                            ) -> None:
    base = {"--run": str(parent["run"]), "--episodes": str(parent["recording"]),
            "--out": str(parent["dir"] / "refused"), "--updates": "10"}
    for k, v in zip(argv[::2], argv[1::2], strict=True):
        base[k] = v
    if not argv:
        del base["--updates"]
    args = ["finetune", *[x for kv in base.items() for x in kv]]
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert not (parent["dir"] / "refused" / "config.json").exists()


def test_improve_runs_its_rounds_and_resumes(parent: dict[str, Any],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = parent["dir"] / "improve"
    argv = ["improve", "--clock", "sim", "--robot", "arm4", "--policy", str(parent["policy"]),
            "--runs", str(parent["dir"] / "runs"), "--mock", "--realism", "worn-x2",
            "--realism-seed", "1", "--rounds", "1", "--episodes-per-round", "10",
            "--max-steps", "3", "--updates", "30", "--out", str(out)]
    assert main(argv) == 0
    table = capsys.readouterr().out
    state = json.loads((out / "improve.json").read_text())
    assert [r["round"] for r in state["rounds"]] == [0, 1]
    session = state["rounds"][0]["session"]
    assert session["episodes"] == 10  # enough settled steps for an arrival model (8)
    assert state["rounds"][0]["learned"]["transitions"] == round(session["episodes"]
                                                                 * session["mean_steps"])
    assert state["rounds"][1]["session"]["episodes"] == 10
    assert (out / "round-1" / "policy.onnx").is_file()
    assert "round-1/policy.onnx" in table
    # Everything is done: the same command runs nothing and prints the same rounds.
    mtime = (out / "round-1" / "session" / "recording" / "run.json").stat().st_mtime
    assert main(argv) == 0
    assert capsys.readouterr().out == table
    assert (out / "round-1" / "session" / "recording" / "run.json").stat().st_mtime == mtime
    # A folder written before the probe settings existed resumes as one without a probe.
    state["settings"] = {k: v for k, v in state["settings"].items()
                         if not k.startswith("probe_")}
    (out / "improve.json").write_text(json.dumps(state))
    assert main(argv) == 0
    assert capsys.readouterr().out == table
    # Other settings in the same folder are refused, naming what changed.
    assert main([*argv[:-1], str(out), "--strategy", "finetune"]) == 2
    assert "strategy: 'both' then, 'finetune' now" in capsys.readouterr().err


def test_improve_starts_from_a_policy_whose_run_is_not_at_hand(
        parent: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A policy whose run is not under --runs (a shipped one, a file someone was given):
    round 0 fine-tunes a run made from the file. An export that fails keeps the recordings
    and the fine-tuned run, says how to go on, and the same command exports it without
    fine-tuning again; the newcomer's last step (export the round's run) works."""
    import policies.export
    import policies.finetune
    from policies.export import ExportError

    out = parent["dir"] / "imp-from-file"
    argv = ["improve", "--clock", "sim", "--robot", "arm4", "--policy", str(parent["policy"]),
            "--runs", str(parent["dir"] / "nothing"), "--mock", "--realism", "worn-x2",
            "--realism-seed", "1", "--rounds", "1", "--episodes-per-round", "2",
            "--max-steps", "2", "--updates", "10", "--warmup-updates", "20", "--strategy",
            "finetune", "--out", str(out)]
    real_export = policies.export.export_run

    def failing(*a: Any, **k: Any) -> Any:
        raise ExportError("parity check failed: (a test)")

    monkeypatch.setattr(policies.export, "export_run", failing)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "making one from the policy" in err and "fine-tuning 100%" in err
    assert "did not export: parity check failed: (a test)" in err and "are kept" in err
    state = json.loads((out / "improve.json").read_text())
    start = json.loads((out / "start" / "run" / "lineage.json").read_text())
    assert start["parent"]["sha256"] == hashlib.sha256(parent["policy"].read_bytes()).hexdigest()
    assert state["rounds"][0]["tuned"]["run"] == "round-0/run"
    assert state["rounds"][0]["learned"] is None
    assert (out / "round-0" / "session" / "recording" / "run.json").is_file()
    tuned = (out / "round-0" / "run" / "checkpoint.pt").read_bytes()

    def no_finetune(*a: Any, **k: Any) -> Any:
        raise AssertionError("fine-tuned again")

    monkeypatch.setattr(policies.export, "export_run", real_export)
    monkeypatch.setattr(policies.finetune, "finetune", no_finetune)
    assert main(argv) == 0
    assert (out / "round-0" / "run" / "checkpoint.pt").read_bytes() == tuned
    state = json.loads((out / "improve.json").read_text())
    assert state["rounds"][1]["session"]["episodes"] == 2
    child = json.loads((out / "round-0" / "run" / "lineage.json").read_text())
    assert child["parent"]["directory"] == str(out / "start" / "run")
    assert main(["export", "--run", str(out / "round-0" / "run"),
                 "--out", str(parent["dir"] / "newcomer.onnx")]) == 0
    assert OnnxPolicy.load(parent["dir"] / "newcomer.onnx", load_robot("arm4")).metadata.lineage


def _synthetic_recording(directory: Path, steps: list[int], close: list[str | None]) -> None:
    """Episodes of ``steps[i]`` MDP steps each (4 ticks a step), closed with ``close[i]``
    (``None``: the writer is left open, as a killed process leaves it)."""
    from hil.recorder import RunRecorder
    from policies.episodes import Tick

    model = load_robot("arm4")
    task = ReachTask(model)
    rec = RunRecorder(directory, 4, {"robot": {"name": "arm4", "sha256": model.sha256}},
                      flush_every=1)
    goal = task.tool_pose(model.home_q + 0.3)
    for e, (count, how) in enumerate(zip(steps, close, strict=True)):
        w = rec.episode(e, {"target": goal.tolist()})
        q = model.home_q.copy()
        tick = 0
        w.append(Tick(episode=e, step=0, tick=tick, t=0.0, ticks=[0] * 4, q=q.tolist(),
                      action_raw=q.tolist(), command=q.tolist(), filter_flags=0,
                      p_e=task.tool_pose(q).tolist(), p_g=goal.tolist(), d=0.1))
        for k in range(1, count + 1):
            target = model.home_q + 0.3 * k / count
            for j in range(4):
                tick += 1
                q = q + (target - q) * 0.5
                d = float(task.distance(task.tool_pose(q), goal))
                w.append(Tick(episode=e, step=k, tick=tick, t=0.01 * tick, ticks=[0] * 4,
                              q=q.tolist(), action_raw=target.tolist(),
                              command=target.tolist(), filter_flags=0,
                              p_e=task.tool_pose(q).tolist(), p_g=goal.tolist(), d=d,
                              step_end=j == 3, reward=-d if j == 3 else float("nan")))
        if how is not None:
            w.close(how)
        else:
            w.flush()


def test_partial_episodes_count_as_far_as_they_go(tmp_path: Path) -> None:
    _synthetic_recording(tmp_path / "rec", [3, 2, 2], ["complete", "stopped", None])
    task = ReachTask(load_robot("arm4"))
    real = real_transitions(task, [tmp_path / "rec"], "fk")
    assert real.episodes == 3 and len(real) == 7
    names = {Path(p).name for p, _ in real.files}
    assert names == {"episode_0000.parquet", "episode_0001.parquet",
                     "episode_0002.arrows.partial"}


def test_a_corrupt_episode_is_refused_by_name(tmp_path: Path) -> None:
    _synthetic_recording(tmp_path / "rec", [2, 2], ["complete", "complete"])
    (tmp_path / "rec" / "episode_0001.parquet").write_bytes(b"not parquet at all")
    task = ReachTask(load_robot("arm4"))
    with pytest.raises(FinetuneError, match=r"episode_0001\.parquet"):
        real_transitions(task, [tmp_path / "rec"], "fk")


def test_improve_after_a_safe_stop(parent: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A session that ends in a safe stop stops improve (exit 3) unless --go-on-after-stop,
    which learns from what the session recorded and notes the stop."""
    import shutil

    import hil.cli.improve as improve

    summary = json.loads((parent["dir"] / "worn" / "summary.json").read_text())
    calls: list[int] = []

    def session(args: object, robot: str, policy: Path, out: Path, seed: int, *,
                probe: bool = False) -> tuple[dict[str, object], int]:
        calls.append(seed)
        shutil.copytree(parent["dir"] / "worn", out)
        if len(calls) == 1:
            return {**summary, "safe_stops": [{"cause": "safety filter refused"}]}, 3
        return summary, 0

    monkeypatch.setattr(improve, "_session", session)
    out = parent["dir"] / "improve-stop"
    argv = ["improve", "--clock", "sim", "--robot", "arm4", "--policy", str(parent["policy"]), "--run",
            str(parent["run"]), "--mock", "--rounds", "1", "--episodes-per-round", "6",
            "--updates", "20", "--out", str(out)]
    assert main(argv) == 3
    assert "--go-on-after-stop" in capsys.readouterr().err
    state = json.loads((out / "improve.json").read_text())
    assert state["rounds"][0]["session"] is None
    calls.clear()
    assert main([*argv, "--go-on-after-stop"]) == 0
    state = json.loads((out / "improve.json").read_text())
    session = state["rounds"][0]["session"]
    assert session["safe_stops"] == ["safety filter refused"]
    assert state["rounds"][0]["learned"]["transitions"] == round(session["episodes"]
                                                                 * session["mean_steps"])
    assert list((out / "round-0").glob("session.incomplete-*"))  # the cut-off one, kept aside


def test_probe_recordings_serve_identification_only(parent: dict[str, Any],
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """A probe session's recording (``demo --probe``) notes the probe; it is refused as
    episodes to learn from, fitted by the arrival model beside them, and named in the
    lineage."""
    probe = parent["dir"] / "probe"
    assert main(["demo", "--clock", "sim", "--policy", str(parent["policy"]), "--realism", "worn-x2",
                 "--realism-seed", "1", "--episodes", "2", "--max-steps", "4", "--seed", "6",
                 "--probe", "10", "--out", str(probe)]) == 0
    recording = probe / "recording"
    assert load_run(recording).meta["probe"]["spread_deg"] == pytest.approx(10.0)
    task = ReachTask(load_robot("arm4"), read_config(parent["run"]).task)
    with pytest.raises(FinetuneError, match="is a probe recording"):
        real_transitions(task, [parent["recording"], recording], "fk")
    with pytest.raises(FinetuneError, match="is not a probe recording"):
        real_transitions(task, [parent["recording"]], "fk", probes=True)
    steps = len(real_transitions(task, [recording], "fk", probes=True))
    assert steps == 8  # 2 episodes of 4 steps: a probe never succeeds early

    base = ["finetune", "--run", str(parent["run"]), "--episodes", str(parent["recording"]),
            "--probes", str(recording), "--updates", "20", "--no-progress"]
    capsys.readouterr()
    assert main([*base, "--out", str(parent["dir"] / "ft-noarrival")]) == 2
    assert "probe recordings serve the arrival model only" in capsys.readouterr().err
    before = _digest(recording)
    out = parent["dir"] / "runs" / "arm4-ft-probe"
    assert main([*base, "--arrival", "--out", str(out)]) == 0
    assert _digest(recording) == before
    lineage = json.loads((out / "lineage.json").read_text())
    assert lineage["transitions"] == parent["steps"]  # the reach steps only are transitions
    assert lineage["probes"]["steps"] == steps and lineage["probes"]["episodes"] == 2
    assert {Path(f["path"]).name: f["sha256"] for f in lineage["probes"]["episode_files"]} \
        == {k: v for k, v in before.items() if k.endswith(".parquet")}
    assert steps <= lineage["arrival"]["samples"] <= parent["steps"] + steps  # repeats once


def test_improve_starts_with_a_probe_session(parent: dict[str, Any],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = parent["dir"] / "improve-probe"
    argv = ["improve", "--clock", "sim", "--robot", "arm4", "--policy", str(parent["policy"]),
            "--run", str(parent["run"]), "--mock", "--realism", "worn-x2", "--realism-seed", "1",
            "--rounds", "1", "--episodes-per-round", "2", "--max-steps", "3",
            "--probe-episodes", "2", "--updates", "20", "--out", str(out)]
    assert main(argv) == 0
    table = capsys.readouterr().out
    state = json.loads((out / "improve.json").read_text())
    r0 = state["rounds"][0]
    assert r0["probe"]["episodes"] == 2 and r0["session"]["episodes"] == 2
    assert load_run(out / r0["probe"]["recording"]).meta["probe"]["seed"] == 500
    assert r0["learned"]["transitions"] <= 6  # the session's steps; the probe's are not
    lineage = json.loads((out / "round-0" / "run" / "lineage.json").read_text())
    assert lineage["probes"]["episodes"] == 2
    assert "(probe: for identification)" in table
    assert "probe" not in state["rounds"][1]  # one probe session, before round 0
    assert main(argv) == 0 and capsys.readouterr().out == table
    assert main([*argv[:-2], "--strategy", "finetune", "--out", str(out) + "-ft"]) == 2
    assert "--strategy finetune does not identify" in capsys.readouterr().err
