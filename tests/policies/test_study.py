"""``fkdrl study``: a tiny study end to end with local workers, resumed after an interruption,
a failing run, the Ray path (a stand-in module, and the real one with --run-slow), the CLI's
refusals, workers that die with a killed study and the lock that keeps a rerun from them."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path
from typing import Any

import pytest

import policies.study as study_mod
from hil.cli import main
from policies.study import Budget, StudyDir, StudyError, StudySpec, run_study

# Seconds per run, not minutes: a 4-step episode, 8 envs, tiny networks, few evaluations.
TINY_SET = ("task.targets=joints", "task.eps=0.05", "task.max_steps=4", "num_envs=8",
            "batch_size=32", "buffer_size=2000", "learning_starts=64", "eval_every=64",
            "eval_episodes=16", "hidden=32,32", "planner.episodes=4")


def tiny_study(robots: list[str], seeds: tuple[int, ...] = (0, 1),
               labels: tuple[str, ...] = ("td3", "fk-td3")) -> StudySpec:
    return StudySpec(robots=tuple(robots), labels=labels, seeds=seeds,
                     budget=Budget(steps=192), env="fk", preset="fast", overrides=TINY_SET,
                     test_episodes=20)


@pytest.fixture(scope="module")
def two_robots(tmp_path_factory: pytest.TempPathFactory, tiny_robot_path: str) -> list[str]:
    # A second robot file: the tiny arm under another name (a study keys runs by robot).
    text = Path(tiny_robot_path).read_text(encoding="utf-8").replace("tiny2", "tiny2b")
    other = tmp_path_factory.mktemp("robots2") / "tiny2b.yaml"
    other.write_text(text, encoding="utf-8")
    return [tiny_robot_path, str(other)]


def results_by_key(root: Path) -> dict[str, dict[str, Any]]:
    return {r["key"]: r for r in StudyDir(root).results()}


def test_study_local_workers_then_skips_finished_runs(two_robots: list[str], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    root = tmp_path / "study"
    spec = tiny_study(two_robots)
    runs = spec.runs()
    assert len(runs) == 8  # 2 robots x 2 algorithms x 2 seeds
    assert [r.key for r in runs[:4]] == ["tiny2/td3/seed0", "tiny2/fk-td3/seed0",
                                         "tiny2b/td3/seed0", "tiny2b/fk-td3/seed0"]
    # A killed attempt's leftover: half a run in work/.
    killed = StudyDir(root).work_dir(runs[-1])
    killed.mkdir(parents=True)
    (killed / "metrics.csv").write_text("half a row", encoding="utf-8")

    cli = ["study", "--robots", ",".join(two_robots), "--algos", "td3,fk-td3", "--seeds", "2",
           "--steps", "192", "--test-episodes", "20", "--out", str(root), "--workers", "1"]
    for item in TINY_SET:
        cli += ["--set", item]
    assert main(cli) == 0
    out, err = capsys.readouterr()
    assert "8 of 8 runs finished (8 now, 0 before)" in out
    assert "runs 8/8 done" in err  # not a terminal: one line per finished run
    first = results_by_key(root)
    assert sorted(first) == sorted(r.key for r in runs)
    for key, res in first.items():
        run_dir = root / "runs" / key
        assert {p.name for p in run_dir.iterdir()} - {"tb"} == set(study_mod.KEEP_FILES)
        assert res["summary"]["env_steps"] >= 192
        assert res["test"]["episodes"] == 20 and res["test"]["seed"] == study_mod.TEST_SEED
        cfg = json.loads((run_dir / "config.json").read_text())
        assert cfg["seed"] == res["run"]["seed"] and cfg["algo"] == res["run"]["algo"]
        assert cfg["planning"] == (res["run"]["algo"] == "fk-td3")
    assert "half a row" not in (root / "runs" / runs[-1].key / "metrics.csv").read_text()
    assert list((root / "work").iterdir()) == []  # nothing left in progress
    manifest = json.loads((root / "study.json").read_text())
    inv = manifest["invocations"][0]
    assert inv["status"] == "complete" and inv["runs_done"] == 8
    assert inv["command"][:9] == ["fkdrl", "study", "--robots", ",".join(two_robots),
                                  "--algos", "td3,fk-td3", "--seeds", "0,1", "--steps"]
    assert inv["engine"] == "local"
    assert inv["machine"]["cpu_count"] >= 1 and "torch" in inv["versions"]
    assert manifest["study"]["budget"]["steps"] == 192

    # Again: every run is skipped, none retrained; other training settings are refused.
    assert run_study(root, spec) == {"total": 8, "skipped": 8, "done": 0, "failed": 0}
    assert {k: r["finished"] for k, r in results_by_key(root).items()} == \
        {k: r["finished"] for k, r in first.items()}
    other = StudySpec(robots=spec.robots, labels=spec.labels, seeds=spec.seeds,
                      budget=Budget(steps=256), overrides=TINY_SET, test_episodes=20)
    with pytest.raises(StudyError, match="budget"):
        run_study(root, other)


class FakeRef:
    def __init__(self, fn: Any, args: tuple[Any, ...]) -> None:
        self.fn, self.args = fn, args


class FakeRay(types.ModuleType):
    """The part of Ray's API the study uses, run in this process: tasks run when waited on."""

    def __init__(self) -> None:
        super().__init__("ray")
        self.initialized = False
        self.init_args: dict[str, Any] = {}
        self.submitted = 0

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, **kwargs: Any) -> None:
        self.initialized, self.init_args = True, kwargs

    def shutdown(self) -> None:
        self.initialized = False

    def remote(self, **opts: Any) -> Any:
        assert opts["num_cpus"] == 1
        ray = self

        def wrap(fn: Any) -> Any:
            class Remote:
                @staticmethod
                def remote(*args: Any) -> Any:
                    ray.submitted += 1
                    return FakeRef(fn, args)
            return Remote()
        return wrap

    def wait(self, refs: list[Any], num_returns: int, timeout: float) -> tuple[list[Any], list[Any]]:
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref: Any) -> Any:
        return ref.fn(*ref.args)


def test_study_interrupted_and_failing_runs_resume_through_ray(
        tiny_robot_path: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.setenv(var, "1")  # the task's thread limit, undone after the test
    spec = tiny_study([tiny_robot_path], seeds=(0, 1), labels=("td3", "td3-um"))
    runs = spec.runs()
    real_train_one = study_mod.train_one

    def flaky(study: dict[str, Any], run: dict[str, Any], run_dir: str) -> dict[str, Any]:
        if run["update_matched"] and run["seed"] == 0:
            raise RuntimeError("simulated crash in the middle of a run")
        return real_train_one(study, run, run_dir)

    monkeypatch.setattr(study_mod, "train_one", flaky)
    root = tmp_path / "study"
    # Interrupted after two runs ended (one finished, one crashed).
    counts = run_study(root, spec, workers=1, ray_address="local", stop_after=2)
    assert counts == {"total": 4, "skipped": 0, "done": 1, "failed": 1}
    assert fake.init_args["num_cpus"] == 1 and not fake.initialized  # started, shut down
    assert [r["key"] for r in StudyDir(root).results()] == [runs[0].key]
    inv = json.loads((root / "study.json").read_text())["invocations"][-1]
    assert inv["status"] == "failed" and inv["engine"] == "ray:local"
    finished = StudyDir(root).results()[0]["finished"]

    monkeypatch.setattr(study_mod, "train_one", real_train_one)
    counts = run_study(root, spec, workers=1, ray_address="local")
    assert counts == {"total": 4, "skipped": 1, "done": 3, "failed": 0}
    assert fake.submitted == 5  # the finished run was not submitted again
    assert StudyDir(root).results()[0]["finished"] == finished
    for run in runs:  # the local workers' layout, written from the task's returned files
        run_dir = root / "runs" / run.key
        assert {p.name for p in run_dir.iterdir()} - {"tb"} == set(study_mod.KEEP_FILES)
    res = json.loads((root / "runs" / runs[1].key / "result.json").read_text())
    assert res["label"] == "td3-um" and res["summary"]["updates"] > 0


@pytest.mark.slow
def test_study_real_ray_local(tiny_robot_path: str, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    spec = tiny_study([tiny_robot_path], seeds=(0,), labels=("td3",))
    counts = run_study(tmp_path / "s", spec, workers=1, ray_address="local")
    assert counts["done"] == 1
    # The local workers' layout: the kept files, and the TensorBoard scalars when installed.
    assert {p.name for p in (tmp_path / "s" / "runs" / spec.runs()[0].key).iterdir()} - \
        {"tb"} == set(study_mod.KEEP_FILES)


@pytest.mark.parametrize(("args", "message"), [
    (["--algos", "td3"], "give a budget per run"),
    (["--algos", "td4", "--steps", "10"], "unknown algorithm 'td4'"),
    (["--algos", "fk-td3-um", "--steps", "10"], "update-matched baseline exists for"),
    (["--algos", "td3", "--seeds", "0,0", "--steps", "10"], "lists a seed twice"),
    (["--algos", "td3", "--steps", "10", "--set", "batch_size=x"], "batch_size=x"),
    (["--algos", "td3", "--steps", "10", "--workers", "0"], "--workers"),
], ids=["no-budget", "unknown-algo", "um-of-fk", "seed-twice", "bad-set", "workers-0"])
def test_study_cli_refusals(args: list[str], message: str, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    assert main(["study", "--robots", "arm4", *args, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not (out / "runs").exists()


def test_update_matched_labels_follow_their_algorithm() -> None:
    assert study_mod.with_update_matched(["ddpg", "fk-ddpg", "td3", "fkg-td3"]) == (
        "ddpg", "ddpg-um", "fk-ddpg", "td3", "td3-um", "fkg-td3")
    assert study_mod.parse_label("sac-um") == ("sac", True)


def _spawned_children(pid: int) -> list[int]:
    """The multiprocessing workers (spawn start method) whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"spawn_main" in cmdline:
            out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_study_killed_with_sigkill(tiny_robot_path: str,
                                                      tmp_path: Path) -> None:
    root = tmp_path / "study"
    script = tmp_path / "study_main.py"
    # Budget far beyond the test: the workers are training when the study is killed.
    script.write_text(textwrap.dedent(f"""
        from policies.study import Budget, StudySpec, run_study

        if __name__ == "__main__":
            spec = StudySpec(robots=({tiny_robot_path!r},), labels=("td3",), seeds=(0, 1),
                             budget=Budget(steps=10**9), overrides={TINY_SET!r},
                             test_episodes=20)
            run_study({str(root)!r}, spec, workers=2)
    """), encoding="utf-8")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # both runs have evaluated at least once
            if len(list((root / "work").glob("*/*/seed*/metrics.csv"))) == 2:
                break
            assert proc.poll() is None, "the study ended by itself"
            time.sleep(0.2)
        else:
            pytest.fail("the workers did not start training within 120 s")
        workers = _spawned_children(proc.pid)
        assert len(workers) == 2
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        killed = time.monotonic()
        deadline = killed + 60
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        outlived = time.monotonic() - killed
        assert not any(_alive(w) for w in workers), "workers still run 60 s after the kill"
        assert outlived <= 5.0, f"workers outlived the study by {outlived:.1f} s"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)


def test_a_rerun_waits_for_live_workers_then_refuses(tmp_path: Path) -> None:
    sd = StudyDir(tmp_path / "study")
    with sd.lock():  # the lock of a folder no worker ever ran in adds no file to it
        pass
    assert sorted(p.name for p in sd.root.iterdir()) == ["study.lock"]
    now = [0.0]

    def sleep(s: float) -> None:
        now[0] += s

    # A worker of a killed invocation: it holds workers.lock (shared), not study.lock.
    with sd.workers_lock_path.open("a+") as worker:
        fcntl.flock(worker, fcntl.LOCK_SH)
        with pytest.raises(StudyError, match="workers of an earlier fkdrl study are still"), \
                sd.lock(grace_s=3.0, clock=lambda: now[0], sleep=sleep):
            pytest.fail("the lock was taken beside a live worker")
        assert now[0] >= 3.0  # it waited its grace first
    # The worker is gone: the lock is taken, and a second invocation is refused beside it.
    with sd.lock(grace_s=3.0, clock=lambda: now[0], sleep=sleep), \
            pytest.raises(StudyError, match=rf"in use by pid {os.getpid()} \(fkdrl study, "
                                            "since "), sd.lock():
        pass


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_worker_without_the_death_signal_exits_by_watching_its_parent(tmp_path: Path) -> None:
    # The grandchild poses as another system (no prctl): only the parent watch can end it.
    grandchild = textwrap.dedent("""
        import os, sys, time
        sys.platform = "other"
        from policies.study import die_with_parent
        die_with_parent(os.getppid(), poll_s=0.1)
        print("ready", flush=True)
        time.sleep(60)
    """)
    child = textwrap.dedent(f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, "-c", {grandchild!r}])
        print(p.pid, flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    pid = 0
    try:
        assert proc.stdout is not None
        pid = int(proc.stdout.readline())
        assert proc.stdout.readline().strip() == "ready"
        proc.kill()
        proc.wait(timeout=30)
        killed = time.monotonic()
        while _alive(pid) and time.monotonic() < killed + 30:
            time.sleep(0.05)
        assert not _alive(pid) and time.monotonic() - killed <= 5.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if pid and _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_resumed_study_trains_again_the_runs_it_cannot_count(tiny_robot_path: str,
                                                               tmp_path: Path) -> None:
    import io

    root = tmp_path / "study"
    spec = tiny_study([tiny_robot_path], seeds=(0, 1, 2, 3), labels=("td3",))
    assert run_study(root, spec, stream=io.StringIO())["done"] == 4
    runs = {r.seed: StudyDir(root).run_dir(r) for r in spec.runs()}
    (runs[0] / "result.json").write_text("[]", encoding="utf-8")  # a list
    (runs[1] / "actor.pt").unlink()
    res = json.loads((runs[2] / "result.json").read_text())
    res["test"]["success_rate"] = 5.0
    (runs[2] / "result.json").write_text(json.dumps(res), encoding="utf-8")
    kept = json.loads((runs[3] / "result.json").read_text())["finished"]

    log = io.StringIO()
    assert run_study(root, spec, stream=log) == {"total": 4, "skipped": 1, "done": 3,
                                                 "failed": 0}
    rejected = [ln for ln in log.getvalue().splitlines() if ln.startswith("rejected")]
    assert rejected == [
        f"rejected {runs[0]}: result.json holds a list, not a run's result; training it again",
        f"rejected {runs[1]}: missing or empty actor.pt; training it again",
        f"rejected {runs[2]}: result.json: test.success_rate must be in [0, 1], got 5.0; "
        "training it again"]
    assert [r["test"]["success_rate"] <= 1 for r in StudyDir(root).results()] == [True] * 4
    assert (runs[1] / "actor.pt").is_file()
    assert json.loads((runs[3] / "result.json").read_text())["finished"] == kept
