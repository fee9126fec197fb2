"""Pictures: curves.png of a short training run, ``fkdrl plot`` overlaying runs, and
``fkdrl episodes plot`` of a recorded mock run; what each figure draws is its source's data.
Also the progress reports behind the progress bars (trainer, export, workspace check)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("torch")

from hil.cli import main
from hil.cli.plot import curves_figure, episode_figure, read_metrics

PORT = "simservo://arm4?protocol=feetech&realtime=0"
PNG = b"\x89PNG\r\n\x1a\n"


def _lines(fig: object) -> dict[str, object]:
    return {ln.get_gid(): ln for ax in fig.axes for ln in ax.lines if ln.get_gid()}


class _Bar:
    """Stands in for the terminal's progress bar: keeps what it is told."""

    updates: ClassVar[list[tuple[float, str | None]]] = []

    def __init__(self, description: str, total: float, *, enabled: bool = True) -> None:
        self.enabled = enabled

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def update(self, completed: float, info: str | None = None) -> None:
        self.updates.append((completed, info))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short run of ``fkdrl train`` with its defaults, as at a terminal (progress bar)."""
    import hil.cli.train as train_cli

    run = tmp_path_factory.mktemp("train") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_cli, "progress_wanted", lambda args: True)
        mp.setattr(train_cli, "ProgressBar", _Bar)
        assert main(["train", "--robot", "arm4", "--steps", "1024", "--set",
                     "eval_episodes=10", "--set", "log_seconds=0", "--out", str(run)]) == 0
    return run


def test_train_shows_progress_to_the_end(trained: Path) -> None:
    fractions = [f for f, _ in _Bar.updates]
    assert len(fractions) >= 2 and fractions == sorted(fractions) and fractions[-1] == 1.0
    assert all(info and "steps | reward" in info for _, info in _Bar.updates)
    assert _Bar.updates[-1][1].startswith("eval ")


def test_train_writes_curves_of_its_metrics(trained: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    png = trained / "curves.png"
    assert png.read_bytes()[:8] == PNG and png.stat().st_size > 20_000
    metrics = read_metrics(trained)
    assert len(metrics["eval_success"]) >= 1
    lines = _lines(curves_figure([trained]))
    by_steps = lines[f"{trained}:eval_success:env_steps"]
    assert list(by_steps.get_xdata()) == metrics["env_steps"]
    assert list(by_steps.get_ydata()) == [v * 100 for v in metrics["eval_success"]]
    by_time = lines[f"{trained}:eval_reward:time_s"]
    assert list(by_time.get_xdata()) == pytest.approx([v / 60 for v in metrics["time_s"]])
    assert list(by_time.get_ydata()) == metrics["eval_reward"]


def test_plot_overlays_runs(trained: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    (other / "metrics.csv").write_text(
        "time_s,env_steps,eval_success,eval_reward,eval_pos_p50_mm\n"
        "10,1000,0.25,5.0,30\n20,2000,0.5,9.5,\n", encoding="utf-8")
    out = tmp_path / "pics" / "compare.png"
    assert main(["plot", str(trained), str(other), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG
    lines = _lines(curves_figure([trained, other]))
    assert list(lines[f"{other}:eval_success:env_steps"].get_ydata()) == [25.0, 50.0]
    pos = list(lines[f"{other}:eval_pos_p50_mm:env_steps"].get_ydata())
    assert pos[0] == 30.0 and math.isnan(pos[1])  # an empty cell is a gap, not a zero
    assert f"{trained}:eval_success:env_steps" in lines


def test_plot_of_a_folder_without_metrics_is_refused(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "has no metrics.csv" in capsys.readouterr().err


def test_resume_takes_the_runs_own_choices(trained: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["algo"], cfg["preset"]) == ("fkg-td3", "fast")
    # Given explicitly, a different choice is still refused.
    assert main(["train", "--robot", "arm4", "--steps", "512", "--resume", "--algo", "td3",
                 "--out", str(run), "--no-progress"]) == 2
    assert "configuration differs" in capsys.readouterr().err
    # Not given, they are the run's; the progress lines (not a terminal here) say how long
    # is left.
    assert main(["train", "--robot", "arm4", "--steps", "512", "--resume", "--set",
                 "eval_episodes=10", "--set", "log_seconds=0", "--out", str(run)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert lines and lines[-1].endswith("0.0 min left"), lines


def test_export_names_its_stages(trained: Path, tmp_path: Path) -> None:
    from policies.export import EXPORT_STAGES, export_run

    seen: list[str] = []
    export_run(trained, tmp_path / "p.onnx", parity_samples=50, stage=seen.append)
    assert tuple(seen) == EXPORT_STAGES


def test_workspace_check_reports_each_start() -> None:
    from policies.ik import check_workspace
    from policies.robot import load_robot

    seen: list[tuple[int, int]] = []
    check_workspace(load_robot("arm4"), grid=2, seeds=3, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(1, 3), (2, 3), (3, 3)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "recording"
    assert main(["run", "--robot", "arm4", "--port", PORT, "--protocol", "feetech",
                 "--policy", "shipped:arm4", "--block", "0.17,0.02,0.3", "--episodes", "2",
                 "--no-home", "--out", str(out), "--json"]) == 0
    return out


def test_episodes_plot_draws_the_recording(recording: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    from policies.episodes import load_run

    out = tmp_path / "pics"
    assert main(["episodes", "plot", str(recording), "--out", str(out), "--episode", "1"]) == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["episode_001.png"]
    assert all((out / f).read_bytes()[:8] == PNG and (out / f).stat().st_size > 30_000
               for f in files)
    rec = load_run(recording)
    ep = rec.episodes[1]
    table = ep.table()
    t = np.array(table.column("t").to_pylist())
    q = np.array(table.column("q").to_pylist())
    cmd = np.array(table.column("command").to_pylist())
    lines = _lines(episode_figure(ep, rec.meta))
    assert np.allclose(lines["q:2"].get_xdata(), t - t[0])
    assert np.allclose(lines["q:2"].get_ydata(), np.degrees(q[:, 2]))
    assert np.allclose(lines["command:0"].get_ydata(), np.degrees(cmd[:, 0]))
    p_e = np.array(table.column("p_e").to_pylist())
    p_g = np.array(table.column("p_g").to_pylist())
    assert np.allclose(lines["pos_error_mm"].get_ydata(),
                       np.linalg.norm(p_e[:, :3] - p_g[:, :3], axis=1) * 1e3)
    assert np.allclose(lines["period_ms"].get_ydata(), np.diff(t) * 1e3)


def test_episodes_plot_of_a_missing_episode_is_refused(recording: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    assert main(["episodes", "plot", str(recording), "--episode", "7",
                 "--out", str(tmp_path)]) == 2
    assert "no episode [7]" in capsys.readouterr().err
