"""Shipped files by name (``--policy shipped:arm4``, ``--calibration shipped:arm4``): one
resolver for every verb, and files that a wheel installs."""

from __future__ import annotations

import fnmatch
import json
import tomllib
from pathlib import Path

import pytest

from hil.cli import build_parser, main
from policies.assets import (
    AssetError,
    resolve_calibration,
    resolve_policy,
    shipped_calibrations,
    shipped_policies,
)

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_names_resolve() -> None:
    arm4 = ROOT / "policies" / "shipped" / "arm4.onnx"
    assert resolve_policy("shipped:arm4").resolve() == arm4
    assert resolve_policy("arm4").resolve() == arm4  # bare name, no such file here
    assert resolve_policy("shipped:arm7").name == "arm7.onnx"
    cal = ROOT / "calibration" / "shipped" / "arm4-mock.json"
    assert resolve_calibration("shipped:arm4").resolve() == cal  # by robot
    assert resolve_calibration("shipped:arm4-mock").resolve() == cal  # by name


def test_a_local_file_wins_over_a_bare_shipped_name(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "arm4").write_bytes(b"mine")
    assert resolve_policy("arm4") == Path("arm4")
    assert resolve_policy("shipped:arm4").name == "arm4.onnx"
    assert resolve_policy("runs/x/policy.onnx") == Path("runs/x/policy.onnx")  # for the loader


def test_unknown_names_are_refused_with_what_is_shipped() -> None:
    with pytest.raises(AssetError, match=r"no shipped policy 'arm9' \(shipped: arm4 \(robot "
                                         r"arm4\), arm7 \(robot arm7\)"):
        resolve_policy("shipped:arm9")
    with pytest.raises(AssetError, match="no file 'arm9', and no shipped policy"):
        resolve_policy("arm9")
    with pytest.raises(AssetError, match="no shipped calibration 'arm7'"):
        resolve_calibration("shipped:arm7")


def test_shipped_files_are_package_data() -> None:
    """What the resolver finds in a source tree is what a wheel installs: each file matches a
    package-data pattern of pyproject.toml (the sidecars too)."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]
    files = [a.path for a in shipped_policies() + shipped_calibrations()]
    files += [p.with_suffix(".eval.json") for p in files if p.suffix == ".onnx"]
    assert len(files) >= 5
    for f in files:
        rel = f.resolve().relative_to(ROOT)
        package, inside = rel.parts[0], Path(*rel.parts[1:]).as_posix()
        assert any(fnmatch.fnmatch(inside, pat) for pat in data.get(package, [])), rel


def test_verbs_take_shipped_names() -> None:
    parser = build_parser()
    arm4 = resolve_policy("shipped:arm4")
    cal = resolve_calibration("shipped:arm4")
    run = parser.parse_args(["run", "--robot", "arm4", "--port", "loop://", "--protocol",
                             "feetech", "--policy", "shipped:arm4", "--calibration",
                             "shipped:arm4"])
    assert (run.policy, run.calibration) == (arm4, cal)
    assert parser.parse_args(["demo", "--policy", "arm4", "--calibration", "shipped:arm4"]
                             ).policy == arm4
    assert parser.parse_args(["eval", "--policy", "shipped:arm4", "--robot", "arm4"]
                             ).policy == arm4
    assert parser.parse_args(["calibrate", "show", "shipped:arm4"]).file == cal


def test_run_refuses_an_unknown_shipped_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--robot", "arm4", "--port", "loop://", "--protocol", "feetech",
                 "--policy", "shipped:arm9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--policy: no shipped policy 'arm9'" in err


def test_calibrate_show_reads_the_robot_from_the_file(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    assert main(["calibrate", "show", "shipped:arm4"]) == 0
    assert capsys.readouterr().out.startswith("calibration for arm4 ")
    assert main(["calibrate", "show", "shipped:arm4", "--robot", "arm7"]) == 2
    assert "is for robot 'arm4', not 'arm7'" in capsys.readouterr().err


def test_policies_list_shows_the_sidecar_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["policies", "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    sidecar = json.loads((ROOT / "policies" / "shipped" / "arm4.eval.json").read_text())
    arm4 = next(p for p in listed["policies"] if p["name"] == "arm4")
    assert [e["success_rate"] for e in arm4["evals"]] == \
        [e["result"]["success_rate"] for e in sidecar["evals"]]
    assert arm4["evals"][0]["pos_error_mm_p50"] == sidecar["evals"][0]["result"][
        "pos_error_mm"]["p50"]
    assert [c["name"] for c in listed["calibrations"]] == ["arm4-mock"]
    assert main(["policies", "list"]) == 0
    text = capsys.readouterr().out
    first = sidecar["evals"][0]["result"]
    assert "arm4       arm4   fkg-td3" in text
    assert (f"{first['success_rate'] * 100:5.1f}%   {first['pos_error_mm']['p50']:.2f} mm"
            in text)
    assert "pybullet (block solid)" in text and "pybullet (block a marker)" in text
