"""The run config file: runner, safety and bus settings from one YAML file, errors naming the
field, unknown keys refused by name; ``fkdrl run --config`` with flags overriding the file."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.bus import BusConfig
from hil.cli import main
from hil.run_config import RunConfigError, load_run_config, section_from_dict
from hil.runner import RunnerConfig
from hil.safety import SafetyConfig
from policies.episodes import load_run
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)

EXAMPLE = """\
version: 1
runner:
  rate_hz: 50
  max_bus_failures: 7
  tracking_error_rad: 0.08
  observe_pose: [0, 1.5708, 0, 0]
safety:
  max_speed_rad_s: 1.0
  limit_margin: 0.02
  max_tool_height: 1e-1
bus:
  retries: 6
  margin_s: 0.02
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def test_example_file_loads(tmp_path: Path) -> None:
    cfg = load_run_config(_write(tmp_path, EXAMPLE))
    assert cfg.runner == RunnerConfig(rate_hz=50, max_bus_failures=7, tracking_error_rad=0.08,
                                      observe_pose=(0.0, 1.5708, 0.0, 0.0))
    assert cfg.safety == SafetyConfig(max_speed_rad_s=1.0, limit_margin=0.02,
                                      max_tool_height=0.1)
    assert cfg.bus == BusConfig(retries=6, margin_s=0.02)
    assert cfg.given["runner"] == {"rate_hz", "max_bus_failures", "tracking_error_rad",
                                   "observe_pose"}
    assert isinstance(cfg.runner.rate_hz, float) and isinstance(cfg.runner.max_bus_failures, int)


def test_empty_file_is_the_defaults(tmp_path: Path) -> None:
    cfg = load_run_config(_write(tmp_path, ""))
    assert (cfg.runner, cfg.safety, cfg.bus) == (RunnerConfig(), SafetyConfig(), BusConfig())


@pytest.mark.parametrize(("text", "message"), [
    ("safety:\n  max_speed_rad_s: fast\n",
     "safety.max_speed_rad_s: expected a number > 0, or null, got 'fast'"),
    ("runner:\n  max_bus_failures: 2.5\n",
     "runner.max_bus_failures: expected an integer >= 1 and <= 100, got 2.5"),
    ("runner:\n  safe_stop: limp\n",
     "runner.safe_stop: expected one of 'hold', 'torque_off', got 'limp'"),
    ("runner:\n  observe_pose: upright\n",
     "runner.observe_pose: expected a list of numbers, or null, got 'upright'"),
    ("bus:\n  retries: many\n", "bus.retries: expected an integer >= 0 and <= 50, got 'many'"),
    ("bus:\n  echo: 3\n", "bus.echo: expected true or false, got 3"),
    ("bus:\n  bits_per_byte: 9\n", "bus.bits_per_byte: expected an integer >= 10 and <= 12, got 9"),
    ("bus:\n  late_reply_s: 0.3\n",
     "bus.late_reply_s: expected a time shorter than call_budget_s (0.25), got 0.3"),
    ("safety:\n  max_sped: 1\n", "safety: unknown setting(s) max_sped; known: max_step,"),
    ("servo:\n  id: 1\n", "unknown section(s) servo; known: runner, safety, bus"),
    ("safety: 3\n", "safety: expected a mapping of settings, got 3"),
    ("version: 2\n", "version: expected 1, got 2"),
    ("runner: [1\n", "not valid YAML"),
], ids=["number", "integer", "choice", "list", "bus-type", "bus-bool", "bus-range", "bus-across",
        "unknown-key", "unknown-section", "not-a-mapping", "version", "yaml"])
def test_errors_name_file_and_field(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(RunConfigError) as err:
        load_run_config(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_section_from_dict_alone() -> None:
    assert section_from_dict("safety", {"max_step": 1}) == SafetyConfig(max_step=1.0)
    with pytest.raises(RunConfigError, match=r"^runner.rate_hz: expected a number >= 1 and <= 1000, got -1$"):
        section_from_dict("runner", {"rate_hz": -1})
    with pytest.raises(RunConfigError, match=r"^runner.rate_hz: .* got 0.001$"):
        section_from_dict("runner", {"rate_hz": 0.001})  # a loop that would never finish a step


def test_fkdrl_run_takes_the_file_and_flags_override_it(
        tmp_path: Path, constant_policy: Callable[..., Path]) -> None:
    path = _write(tmp_path, EXAMPLE.replace("  observe_pose: [0, 1.5708, 0, 0]\n", ""))
    out = tmp_path / "run"
    rc = main(["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0",
               "--protocol", "feetech", "--policy", str(constant_policy(ARM4, Q_STAR)),
               "--out", str(out), "--target", ",".join(f"{v:.6f}" for v in GOAL),
               "--config", str(path), "--rate", "100", "--no-home"])
    assert rc == 0
    meta = json.loads((out / "run.json").read_text())
    assert meta["runner"]["rate_hz"] == 100.0  # the flag
    assert meta["runner"]["max_bus_failures"] == 7 and meta["runner"]["tracking_error_rad"] == 0.08
    assert meta["safety"]["max_speed_rad_s"] == 1.0
    assert meta["bus"]["retries"] == 6 and meta["bus"]["baudrate"] == 1_000_000
    assert meta["config_file"]["path"] == str(path) and len(meta["config_file"]["sha256"]) == 64
    # The file's speed limit holds: 1 rad/s at 100 Hz is 0.01 rad per tick.
    cmd = np.array(load_run(out).episodes[0].table().to_pydict()["command"])
    steps = np.abs(np.diff(cmd, axis=0))
    assert steps.max() <= 0.01 + 1e-9 and steps.max() > 0.009


def test_fkdrl_run_refuses_a_bad_file_or_flag(tmp_path: Path,
                                              constant_policy: Callable[..., Path],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    base = ["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0", "--protocol",
            "feetech", "--policy", str(constant_policy(ARM4, Q_STAR)), "--out",
            str(tmp_path / "o"), "--target", ",".join(f"{v:.6f}" for v in GOAL)]
    bad = _write(tmp_path, "safety:\n  max_speed_rad_s: fast\n")
    assert main([*base, "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--config" in err and "safety.max_speed_rad_s: expected a number > 0" in err
    assert main([*base, "--rate", "-5"]) == 2
    assert "--rate: expected a number in [1, 1000] Hz, got -5" in capsys.readouterr().err
    short = _write(tmp_path, "runner:\n  observe_pose: [0, 1]\n")
    assert main([*base, "--config", str(short)]) == 2
    assert "runner.observe_pose needs 4 joint angles" in capsys.readouterr().err


def test_the_documented_example_loads(tmp_path: Path) -> None:
    doc = (Path(__file__).parents[2] / "docs" / "runner.md").read_text(encoding="utf-8")
    section = doc[doc.index("### The config file"):]
    example = section[section.index("```yaml\n") + 8:section.index("```", section.index("```yaml\n") + 8)]
    cfg = load_run_config(_write(tmp_path, example))
    assert cfg.safety.max_speed_rad_s == 1.5 and cfg.runner.tracking_error_rad == 0.1
    assert all(cfg.given[name] for name in ("runner", "safety", "bus"))


# -- a file from outside: bounded before any value is looked at ------------------------------

def _bomb(levels: int, head: str = "", indent: str = "") -> str:
    """A YAML alias bomb: each level a list of nine aliases of the one before, so ``levels``
    lines expand to 9**levels items (a few hundred bytes, gigabytes built)."""
    lines = [f"{indent}- &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"{indent}- &l{k} [{', '.join([f'*l{k - 1}'] * 9)}]" for k in range(1, levels)]
    return head + "\n".join(lines) + "\n"


@pytest.mark.timeout(30)
@pytest.mark.parametrize("head, indent", [("", ""), ("runner:\n  observe_pose:\n", "    ")],
                         ids=["top-level-list", "observe-pose"])
def test_alias_bomb_is_refused_without_expanding(tmp_path: Path, head: str, indent: str) -> None:
    text = _bomb(9, head, indent)
    assert len(text.encode()) < 800  # 9**9 = 387 million items once expanded
    path = _write(tmp_path, text)
    line = 2 + head.count("\n")  # the first alias
    with pytest.raises(RunConfigError, match=rf"line {line}: YAML aliases \(\*l0\) are not accepted"):
        load_run_config(path)


def test_an_anchor_alone_is_fine(tmp_path: Path) -> None:
    cfg = load_run_config(_write(tmp_path, "runner:\n  observe_pose: &pose [0, 1.5, 0, 0]\n"))
    assert cfg.runner.observe_pose == (0.0, 1.5, 0.0, 0.0)


@pytest.mark.timeout(30)
def test_a_large_file_is_refused_unread(tmp_path: Path) -> None:
    from hil.run_config import MAX_FILE_BYTES

    path = tmp_path / "big.yaml"
    with path.open("w", encoding="utf-8") as f:
        f.write("runner:\n  observe_pose: [")
        f.write("0, " * 16_000_000)  # 48 MB
        f.write("0]\n")
    with pytest.raises(RunConfigError, match=rf"^{path}: larger than 1 MiB"):
        load_run_config(path)
    path.write_text("# " + "x" * (MAX_FILE_BYTES - 3) + "\n", encoding="utf-8")  # just fits
    assert load_run_config(path).runner == RunnerConfig()


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("text", "message"), [
    ("runner:\n  observe_pose: [" + ", ".join(["0"] * 20_000) + "]\n",
     "more than 10000 YAML nodes"),
    ("runner:\n  observe_pose: " + "[" * 50 + "]" * 50 + "\n",
     "lists or mappings nested more than 16 deep"),
], ids=["nodes", "depth"])
def test_node_count_and_depth_are_bounded(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(RunConfigError, match=message):
        load_run_config(_write(tmp_path, text))


@pytest.mark.parametrize("text, line, first", [
    ("runner:\n  rate_hz: 5\n  rate_hz: 50\n", 3, 2),
    ("runner:\n  rate_hz: 5\nsafety: {}\nrunner:\n  rate_hz: 50\n", 4, 1),
    ("bus: {retries: 2, retries: 3}\n", 1, 1),
], ids=["key", "section", "flow"])
def test_a_key_given_twice_is_refused(tmp_path: Path, text: str, line: int, first: int) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(RunConfigError) as err:
        load_run_config(path)
    assert f"{path}: line {line}: key " in str(err.value)
    assert f"given twice (first on line {first})" in str(err.value)


def test_a_file_that_is_not_utf8_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes("runner:\n  rate_hz: 50  # café\n".encode("latin-1"))
    with pytest.raises(RunConfigError, match=rf"^{path}: not UTF-8 text \(byte 0xe9 at offset 28\)$"):
        load_run_config(path)


@pytest.mark.parametrize(("text", "shown"), [
    ("runner:\n  safe_stop: " + "x" * 100_000 + "\n", "got 'xxxxx"),
    ("runner:\n  observe_pose: [[" + ", ".join(["1"] * 5000) + "]]\n", "got [[1, 1, 1, 1, 1, 1, ...]]"),
    ("runner:\n  rate_hz: " + "1" * 5000 + "\n", "Exceeds the limit"),
    ("runner:\n  " + "\n  ".join(f"k{i}: 1" for i in range(3000)) + "\n",
     "unknown setting(s) k0, k1, k10, k100, k1000, k1001, k1002, k1003 and 2992 more"),
], ids=["long-string", "long-list", "long-integer", "many-unknown-keys"])
def test_a_refusal_never_prints_a_whole_foreign_value(tmp_path: Path, text: str,
                                                      shown: str) -> None:
    with pytest.raises(RunConfigError) as err:
        load_run_config(_write(tmp_path, text))
    message = str(err.value)
    assert shown in message and "\n" not in message
    assert len(message) < 700 + len(str(tmp_path))  # the known settings are named too


@pytest.mark.timeout(60)
def test_fkdrl_run_refuses_a_bomb_in_one_line(tmp_path: Path, constant_policy: Callable[..., Path],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    bomb = _write(tmp_path, _bomb(9, "runner:\n  observe_pose:\n", "    "))
    latin1 = tmp_path / "latin1.yaml"
    latin1.write_bytes(b"runner:\n  rate_hz: 50  # caf\xe9\n")
    base = ["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0", "--protocol",
            "feetech", "--policy", str(constant_policy(ARM4, Q_STAR)), "--out",
            str(tmp_path / "o"), "--target", ",".join(f"{v:.6f}" for v in GOAL)]
    for path, words in ((bomb, "YAML aliases (*l0) are not accepted"),
                        (latin1, "not UTF-8 text")):
        assert main([*base, "--config", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fkdrl: error: --config: ") and words in err, err
        assert err.count("\n") == 1 and "internal error" not in err
    assert not (tmp_path / "o").exists()


# -- every setting within a stated range ---------------------------------------------------

@pytest.mark.parametrize(("text", "message"), [
    ("bus: {retries: 1000000000, call_budget_s: 1.0e9}\n",
     "bus.retries: expected an integer >= 0 and <= 50, got 1000000000"),
    ("bus: {call_budget_s: 1.0e9}\n",
     "bus.call_budget_s: expected a number > 0 and <= 5, got '1.0e9'"),
    ("bus: {call_budget_s: 0}\n", "bus.call_budget_s: expected a number > 0 and <= 5, got 0"),
    ("bus: {baudrate: 12}\n",
     "bus.baudrate: expected an integer >= 9600 and <= 12000000, got 12"),
    ("bus: {margin_s: 60}\n", "bus.margin_s: expected a number >= 0 and <= 0.5, got 60"),
    ("bus: {backoff_s: 100}\n", "bus.backoff_s: expected a number >= 0 and <= 0.1, got 100"),
    ("bus: {backoff_factor: 1000}\n",
     "bus.backoff_factor: expected a number >= 1 and <= 10, got 1000"),
    ("bus: {late_reply_s: 5, call_budget_s: 5}\n",
     "bus.late_reply_s: expected a number >= 0 and <= 1, got 5"),
    ("runner: {max_bus_failures: 1000000}\n",
     "runner.max_bus_failures: expected an integer >= 1 and <= 100, got 1000000"),
    ("runner: {home_timeout: 1.0e9}\n",
     "runner.home_timeout: expected a number > 0 and <= 600, got '1.0e9'"),
    ("safety: {limit_margin: 10}\n",
     "safety.limit_margin: expected a number >= 0 and <= 1, got 10"),
    ("safety: {workspace_margin: 100}\n",
     "safety.workspace_margin: expected a number >= 0 and <= 1, or null, got 100"),
], ids=["retries", "call-budget", "no-call-budget", "baudrate", "margin", "backoff",
        "backoff-factor", "late-reply", "max-bus-failures", "home-timeout", "limit-margin",
        "workspace-margin"])
def test_settings_out_of_range_are_refused_by_name(tmp_path: Path, text: str,
                                                   message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(RunConfigError) as err:
        load_run_config(path)
    assert str(err.value) == f"{path}: {message}"


def test_the_ranges_hold_in_code_too() -> None:
    with pytest.raises(ValueError, match=r"^BusConfig.retries: expected an integer >= 0 and <= 50"):
        BusConfig(retries=10**9)
    with pytest.raises(ValueError, match=r"^RunnerConfig.max_bus_failures: .* got 1000000$"):
        RunnerConfig(max_bus_failures=10**6)
    with pytest.raises(ValueError, match=r"^SafetyConfig.workspace_margin: .* got 100$"):
        SafetyConfig(workspace_margin=100)
    # The ends of the ranges are settings like any other.
    top = BusConfig(retries=50, call_budget_s=5.0, margin_s=0.5, backoff_s=0.1,
                    backoff_factor=10, late_reply_s=1.0, baudrate=9600)
    assert top.retries == 50 and isinstance(top.backoff_factor, float)
    assert RunnerConfig(max_bus_failures=100).max_bus_failures == 100


def test_a_limit_margin_wider_than_a_joint_is_refused_by_name() -> None:
    import dataclasses

    from hil.fields import ConfigFieldError
    from hil.safety import SafetyFilter

    joints = list(ARM4.joints)
    joints[2] = dataclasses.replace(joints[2], lower=-0.2, upper=0.2)
    narrow = dataclasses.replace(ARM4, name="narrow", joints=tuple(joints))
    with pytest.raises(ConfigFieldError, match=r"^SafetyConfig.limit_margin: expected a margin "
                       r"that leaves room inside narrow's joint limits \(<= 0.2 rad\), got 0.3$"):
        SafetyFilter(narrow, SafetyConfig(limit_margin=0.3))


def test_fkdrl_run_refuses_an_unbounded_config_in_one_line(
        tmp_path: Path, constant_policy: Callable[..., Path],
        capsys: pytest.CaptureFixture[str]) -> None:
    base = ["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0", "--protocol",
            "feetech", "--policy", str(constant_policy(ARM4, Q_STAR)), "--out",
            str(tmp_path / "o"), "--target", ",".join(f"{v:.6f}" for v in GOAL)]
    for text, words in (
            ("bus: {retries: 1000000000, call_budget_s: 1.0e9}\n"
             "runner: {max_bus_failures: 1000000}\n", "runner.max_bus_failures: expected an"),
            ("bus: {retries: 1000000000, call_budget_s: 1.0e9}\n",
             "bus.retries: expected an integer"),
            ("safety: {limit_margin: 10}\n", "safety.limit_margin: expected a number"),
            ("safety: {workspace_margin: 100}\n", "safety.workspace_margin: expected a number")):
        assert main([*base, "--config", str(_write(tmp_path, text))]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fkdrl: error: --config: ") and words in err, err
        assert err.count("\n") == 1
    assert main([*base, "--max-bus-failures", "1000"]) == 2
    assert "--max-bus-failures: expected an integer in [1, 100], got 1000" in \
        capsys.readouterr().err
    assert not (tmp_path / "o").exists()
