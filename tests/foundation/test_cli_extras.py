"""With only the runtime installed, each verb that needs an extra says which one to install:
one line naming ``pip install 'fkdrl-hil[EXTRA]'``, exit status 2, no traceback, nothing left
behind; the verbs of the robot computer keep working."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from hil.cli import EXTRAS

ROOT = Path(__file__).resolve().parents[2]

# Runs in a fresh interpreter in which every extra's modules are missing (None in
# sys.modules makes `import torch` raise ModuleNotFoundError, as on a robot computer).
SCRIPT = """
import contextlib, io, json, sys
for name in json.loads(sys.argv[1]):
    sys.modules[name] = None
from hil.cli import main
out = []
for argv in json.loads(sys.argv[2]):
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        code = main(argv)
    out.append({"code": code, "err": err.getvalue(), "out": std.getvalue()})
print(json.dumps(out))
"""


def _verbs(tmp: Path) -> dict[str, tuple[list[str], str, Path | None]]:
    """verb -> (argv, the extra it must name, a path it must not create)."""
    return {
        "demo": (["demo", "--out", str(tmp / "demo")], "sim", tmp / "demo"),
        "mock serve": (["mock", "serve"], "sim", None),
        "calibrate wizard --mock": (["calibrate", "wizard", "--robot", "arm4", "--mock",
                                     "--out", str(tmp / "cal.json")], "sim", tmp / "cal.json"),
        "train": (["train", "--robot", "arm4", "--steps", "10", "--out", str(tmp / "run")],
                  "train", tmp / "run"),
        "eval --run": (["eval", "--run", str(tmp / "run")], "train", None),
        "export": (["export", "--run", str(tmp / "run"), "--out", str(tmp / "p.onnx")],
                   "train", tmp / "p.onnx"),
        "plot": (["plot", str(tmp / "run"), "--out", str(tmp / "c.png")], "plot",
                 tmp / "c.png"),
        "episodes plot": (["episodes", "plot", str(tmp / "rec"), "--out", str(tmp / "pics")],
                          "plot", tmp / "pics"),
    }


ROBOT_COMPUTER = ("robots list", "--help", "fk", "policies list", "calibrate show")
"""Verbs that run on the runtime alone (after the verbs of _verbs, in this order)."""


@pytest.fixture(scope="module")
def runtime_only(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict]]:
    tmp = tmp_path_factory.mktemp("runtime-only")
    verbs = _verbs(tmp)
    argvs = [argv for argv, _, _ in verbs.values()] + [
        ["robots", "list"], ["--help"], ["fk", "--robot", "arm4", "--q", "0,0,0,0"],
        ["policies", "list"], ["calibrate", "show", "shipped:arm4"]]
    missing = sorted({m for modules in EXTRAS.values() for m in modules})
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(missing), json.dumps(argvs)],
                          capture_output=True, text=True, timeout=120, check=False, cwd=tmp,
                          env={"PYTHONPATH": str(ROOT), "FKDRL_LOG_DIR": str(tmp / "logs"),
                               "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout)
    names = [*verbs, *ROBOT_COMPUTER]
    return tmp, dict(zip(names, results, strict=True))


@pytest.mark.parametrize("verb", list(_verbs(Path("."))))
def test_each_verb_names_its_extra(verb: str, runtime_only: tuple[Path, dict[str, dict]]
                                   ) -> None:
    tmp, results = runtime_only
    _, extra, must_not_exist = _verbs(tmp)[verb]
    got = results[verb]
    assert got["code"] == 2, got
    lines = got["err"].splitlines()
    assert len(lines) == 1, got["err"]  # one line: no traceback, no crash log
    assert re.fullmatch(rf"fkdrl: error: fkdrl {verb.split(' --')[0]} needs \w+, which is not "
                        rf"installed; install the {extra} extra: pip install "
                        rf"'fkdrl-hil\[{extra}\]'", lines[0]), lines[0]
    assert not (tmp / "logs").exists()
    if must_not_exist is not None:
        assert not must_not_exist.exists()


def test_the_robot_computer_verbs_need_no_extra(runtime_only: tuple[Path, dict[str, dict]]
                                                ) -> None:
    _, results = runtime_only
    for verb in ROBOT_COMPUTER:
        assert results[verb]["code"] == 0, results[verb]
    assert "arm4" in results["robots list"]["out"]
    assert "pose: x=" in results["fk"]["out"]
    assert "arm4       arm4   fkg-td3" in results["policies list"]["out"]
    assert results["calibrate show"]["out"].startswith("calibration for arm4")


def test_extras_table_matches_pyproject() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for extra, modules in EXTRAS.items():
        dists = {re.split(r"[<>=!~\[ ]", req, maxsplit=1)[0].lower() for req in extras[extra]}
        assert set(modules) <= dists, (extra, modules, dists)


def test_runtime_only_runs_the_shipped_policy_against_mock_serve(tmp_path: Path) -> None:
    """The acceptance of a robot computer: with no extra importable, ``fkdrl run --policy
    shipped:arm4`` drives ``fkdrl mock serve`` (another process, with the sim extra)."""
    from mock_serve import MockServer

    server = MockServer("arm4", "feetech")
    try:
        missing = sorted({m for modules in EXTRAS.values() for m in modules})
        argv = ["run", "--robot", "arm4", "--port", server.path, "--protocol", "feetech",
                "--policy", "shipped:arm4", "--block", "0.17,0.02,0.3", "--episodes", "1",
                "--no-home", "--out", str(tmp_path / "run"), "--json"]
        proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(missing),
                               json.dumps([argv])], capture_output=True, text=True,
                              timeout=120, check=False, cwd=tmp_path,
                              env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    finally:
        server.stop()
    assert proc.returncode == 0, proc.stderr
    (result,) = json.loads(proc.stdout)
    assert result["code"] == 0, result["err"]
    summary = json.loads(result["out"])
    assert summary["successes"] == 1
    assert (tmp_path / "run" / "run.json").is_file()
