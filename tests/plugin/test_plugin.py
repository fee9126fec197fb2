"""The pytest plugin (:mod:`hil.pytest_plugin`), used by this suite as by any other: its
fixtures on the lock-step mock, its marker, the runner on the bus's clock, the mock-only skip
and the hardware marker under ``--hil-port``, and an import that loads nothing heavy."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import hil.bus
import hil.pytest_plugin
from hil.bus import open_bus
from hil.cli import build_parser
from hil.pytest_plugin import RobotSpec
from hil.runner import PolicyRunner, run_lifecycle
from policies.targets import target_pose_for_block


def test_plugin_import_loads_neither_torch_nor_pybullet() -> None:
    code = ("import sys, hil.pytest_plugin\n"
            "print(','.join(m for m in ('torch', 'pybullet', 'numpy') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_plugin_protocols_are_the_bus_protocols() -> None:
    assert hil.pytest_plugin.PROTOCOLS == hil.bus.PROTOCOLS


def test_default_is_an_ideal_lock_step_arm4(fkdrl_mock: Any, fkdrl_model: Any,
                                            fkdrl_port: str, fkdrl_bus: Any) -> None:
    assert fkdrl_model.name == "arm4" and not fkdrl_mock.realtime
    assert fkdrl_port == fkdrl_mock.url and fkdrl_bus.transport.clock() == fkdrl_mock.clock()
    t0 = fkdrl_mock.clock()
    fkdrl_bus.transport.sleep(5.0)  # simulated: costs no wall time
    assert fkdrl_mock.clock() - t0 == pytest.approx(5.0)


@pytest.mark.fkdrl_robot("so101", missing=(3,), torque=False, drop=0.0)
def test_marker_sets_robot_and_mock_options(fkdrl_mock: Any, fkdrl_bus: Any,
                                            fkdrl_robot_spec: RobotSpec) -> None:
    assert fkdrl_mock.model.name == "so101"
    assert [sid for sid in (1, 2, 3, 4, 5) if fkdrl_bus.ping(sid)] == [1, 2, 4, 5]
    assert not fkdrl_mock.torque_enabled().any()
    query = urllib.parse.parse_qs(urllib.parse.urlsplit(fkdrl_robot_spec.url).query)
    assert query == {"realtime": ["0"], "missing": ["3"], "torque": ["0"], "drop": ["0.0"]}


@pytest.mark.parametrize("fkdrl_robot_spec", [RobotSpec("arm7"), RobotSpec("so101", {"seed": 2})],
                         ids=["arm7", "so101"])
def test_spec_parametrized_runs_each_robot(fkdrl_robot_spec: RobotSpec, fkdrl_mock: Any,
                                          fkdrl_bus: Any) -> None:
    family = {"arm7": "dynamixel", "so101": "feetech"}[fkdrl_robot_spec.robot]
    assert fkdrl_mock.protocol_name == family and not fkdrl_mock.realtime
    assert all(fkdrl_bus.ping(sid) for sid in fkdrl_bus.ids)


@pytest.mark.fkdrl_robot("arm4", no_such_option=1)
def test_unknown_marker_option_fails_naming_it(request: pytest.FixtureRequest) -> None:
    with pytest.raises(pytest.fail.Exception, match="no_such_option"):
        request.getfixturevalue("fkdrl_mock")


def test_runner_runs_on_the_bus_clock(fkdrl_runner: Any, fkdrl_bus: Any,
                                      fkdrl_model: Any) -> None:
    # No clock given: the lock-step mock's, so an ideal arm is not taken for a stalled one.
    assert fkdrl_runner.clock == fkdrl_bus.transport.clock
    target = target_pose_for_block(fkdrl_model, np.array([0.17, 0.05]), 0.0)
    outcome = run_lifecycle(fkdrl_runner, 1, target=target)
    assert outcome.stop is None and outcome.results[0].success


def test_explicit_clock_still_wins(fkdrl_bus: Any, fkdrl_model: Any, fkdrl_policy: Any) -> None:
    def clock() -> float:
        return 7.0

    runner = PolicyRunner(fkdrl_bus, fkdrl_model, fkdrl_policy, clock=clock)
    assert runner.clock is clock and runner.sleep == fkdrl_bus.transport.sleep


@pytest.mark.fkdrl_robot("arm4", missing=(2,), drop=0.0, backlash=2, friction=0.05,
                         torque_limit=0.9, stall=(4,), stall_after_s=100, timing=False)
def test_pty_serves_the_marker_mock(fkdrl_pty: str, fkdrl_model: Any) -> None:
    # With the bus's retries: the server keeps wall time, and a machine busy elsewhere can
    # make one reply miss its deadline (a present servo missed once in a loaded clean clone).
    with open_bus(fkdrl_pty, "feetech", fkdrl_model) as bus:
        assert [sid for sid in (1, 2, 3, 4) if bus.ping(sid, retries=True)] == [1, 3, 4]


def test_every_option_maps_to_a_mock_serve_flag() -> None:
    spec = RobotSpec("arm4", {
        "protocol": "scs", "realtime": "0", "timing": "0", "torque": "0", "baud": "500000",
        "seed": "3", "realism": "worn", "realism_seed": "2", "drop": "0.1", "corrupt": "0.1",
        "garbage": "0.1", "delay": "0.1", "delay_s": "0.2", "missing": "3", "stall": "1,2",
        "stall_after_s": "1", "encoder_noise": "1", "zero_offset": "1,2,3,4",
        "zero_offset_max": "5", "sag": "0.1", "deadband": "2", "backlash": "3",
        "friction": "0.1", "torque_limit": "0.5", "echo": "1"})
    args = build_parser().parse_args(["mock", "serve", *spec.serve_args()])
    assert (args.protocol, args.baud, args.seed, args.realism, args.realism_seed) == (
        "scs", 500000, 3, "worn", 2)
    assert args.no_timing and args.torque_off and args.echo
    assert (args.stall, args.stall_after, args.zero_offset, args.torque_limit) == (
        [1, 2], 1.0, [1, 2, 3, 4], 0.5)


OPTIONS_FILE = textwrap.dedent("""\
    import pytest


    def test_needs_the_mock(fkdrl_mock):
        pass


    @pytest.mark.hardware
    def test_hardware_only(fkdrl_port):
        assert fkdrl_port == "loop://"
""")


def test_hil_port_skips_mock_only_tests_and_runs_hardware_ones(tmp_path: Path) -> None:
    (tmp_path / "test_options.py").write_text(OPTIONS_FILE, encoding="utf-8")
    (tmp_path / "pytest.ini").write_text("[pytest]\n", encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HIL_", "PYTEST_"))}
    base = [sys.executable, "-m", "pytest", "-rs", "--strict-markers", "-p", "no:cacheprovider",
            "--rootdir", str(tmp_path), "test_options.py"]

    def run(*args: str, **extra_env: str) -> str:
        out = subprocess.run([*base, *args], cwd=tmp_path, env={**env, **extra_env},
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "1 passed, 1 skipped" in out.stdout
        return out.stdout

    assert "hardware: run with --hil-port PORT" in run()
    skipped = "mock only: fkdrl_mock needs the mock robot, and --hil-port loop://"
    assert skipped in run("--hil-port", "loop://")
    assert skipped in run(HIL_PORT="loop://")  # the environment variable is an alias
