"""What ``fkdrl bus scan`` and ``bus read`` tell a person: model names, the servos that
answered and the ids that did not, and a ``--set-latency`` that cannot apply."""

from __future__ import annotations

import json

import pytest

from hil.bus.profiles import MODEL_NAMES, PROTOCOLS, model_name, profile_for
from hil.cli import main

URL = "simservo://arm4?protocol={p}&realtime=0"


def test_each_family_names_its_own_servo() -> None:
    # The mock answers with each family's model number; its name is the profile's model.
    for protocol in PROTOCOLS:
        p = profile_for(protocol)
        if protocol != "lx":
            name = model_name(protocol, p.model_number)
            assert name is not None and name.lower().startswith(p.model), protocol
    assert model_name("feetech", 2825) == "STS3250"
    assert model_name("dynamixel", 1200) == "XL330-M288"
    assert model_name("feetech", 1060) is None  # numbers are per protocol
    assert model_name("dynamixel", None) is None
    assert set(MODEL_NAMES) == set(PROTOCOLS)


@pytest.mark.parametrize(("protocol", "name"), [("feetech", "STS3215 (777)"),
                                                ("scs", "SCS0009 (1284)"),
                                                ("dynamixel", "XL430-W250 (1060)")])
def test_scan_prints_model_names(protocol: str, name: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bus", "scan", "--port", URL.format(p=protocol), "--protocol", protocol,
                 "--ids", "0-12"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[:4] == [f"id {i:3d}  baud 1000000  model {name}" for i in (1, 2, 3, 4)]
    assert lines[4].startswith("4 servo(s) found")
    assert main(["bus", "scan", "--port", URL.format(p=protocol), "--protocol", protocol,
                 "--ids", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["servos"][0]["model"] == name.split(" (")[0]


def test_set_latency_says_when_the_adapter_has_none(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bus", "scan", "--port", URL.format(p="feetech"), "--protocol", "feetech",
                 "--ids", "1", "--set-latency"]) == 0
    err = capsys.readouterr().err
    assert "--set-latency" in err and "not an FTDI USB adapter" in err and "nothing was set" in err


def test_read_shows_who_answered_and_names_the_missing(capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    url = "simservo://arm4?protocol=feetech&realtime=0&missing=3"
    assert main(["bus", "read", "--port", url, "--protocol", "feetech"]) == 1
    out, err = capsys.readouterr()
    assert [ln.split()[0] for ln in out.splitlines()[1:]] == ["1", "2", "4"]
    assert "missing: id 3 did not answer (3 of 4 answered)" in err
    assert main(["bus", "read", "--port", url, "--protocol", "feetech", "--json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert [s["id"] for s in data["servos"]] == [1, 2, 4]
    assert [m["id"] for m in data["missing"]] == [3] and "did not answer" in data["missing"][0][
        "error"]


def test_read_with_no_servo_answering_is_a_refusal(capsys: pytest.CaptureFixture[str]) -> None:
    url = "simservo://arm4?protocol=feetech&realtime=0&missing=1,2"
    assert main(["bus", "read", "--port", url, "--protocol", "feetech", "--ids", "1,2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fkdrl: error: no servo answered on") and err.count("\n") == 1
