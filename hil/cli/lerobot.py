"""LeRobot interop verbs: ``fkdrl calibrate import-lerobot`` and ``export-lerobot``.

The file formats and the mapping between LeRobot's joint zero and the robot file's are
:mod:`calibration.lerobot`'s; this module is the command line around them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any

from hil.cli import CliError, out_file, robot_arg


def register_calibrate(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add ``import-lerobot`` and ``export-lerobot`` to the ``calibrate`` verbs."""
    p = cs.add_parser(
        "import-lerobot", help="servo map from a LeRobot calibration file",
        description="Read a LeRobot calibration file (lerobot-calibrate's JSON: per motor id, "
                    "drive_mode, homing_offset, range_min, range_max) and write the servo map of "
                    "an fkdrl calibration: joint zero at LeRobot's zero (the middle of the "
                    "recorded range), direction -1 where drive_mode is 1, the motor's id. The "
                    "servos keep the Homing_Offset LeRobot wrote; nothing is written to them. "
                    "An existing --out for the same robot keeps its camera steps and gets the "
                    "new servo map. See docs/robots.md.")
    p.add_argument("file", type=Path, metavar="FILE.json", help="the LeRobot calibration file")
    p.add_argument("--robot", type=robot_arg, required=True, help="robot (e.g. so101)")
    p.add_argument("--out", type=out_file, required=True, metavar="CAL.json",
                   help="fkdrl calibration file to write or update")
    p.add_argument("--json", action="store_true", help="print the servo map as JSON")
    p.set_defaults(func=cmd_import_lerobot)

    p = cs.add_parser(
        "export-lerobot", help="LeRobot calibration file from a calibration's servo map",
        description="Write the servo map of an fkdrl calibration as a LeRobot calibration file. "
                    "Motors imported with import-lerobot and unchanged since are written as "
                    "they were read; others are derived: homing_offset 0 (the servo's factory "
                    "value), the range centred on the joint zero and as wide as the joint's "
                    "limits, drive_mode 1 for a reversed servo. See docs/robots.md.")
    p.add_argument("calibration", type=Path, metavar="CAL.json", help="fkdrl calibration file")
    p.add_argument("--robot", type=robot_arg, required=True, help="robot (e.g. so101)")
    p.add_argument("--out", type=out_file, required=True, metavar="FILE.json",
                   help="LeRobot calibration file to write (e.g. ~/.cache/huggingface/lerobot/"
                        "calibration/robots/so101_follower/my_arm.json)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.set_defaults(func=cmd_export_lerobot)


def _servo_rows(model: Any, cal: Any, motors: Any) -> list[dict[str, Any]]:
    rows = []
    for spec in cal.servo_map:
        m = motors[spec.joint]
        rows.append({"joint": spec.joint, "id": spec.id, "direction": spec.direction,
                     "zero_ticks": spec.zero_ticks, "lerobot_mid": m.mid,
                     "range_deg": [round(m.degrees(m.range_min), 2),
                                   round(m.degrees(m.range_max), 2)]})
    return rows


def cmd_import_lerobot(args: argparse.Namespace) -> int:
    from calibration.lerobot import (
        LeRobotCalibrationError,
        calibration_from_lerobot,
        read_lerobot_file,
    )
    from calibration.store import CalibrationFileError, load_calibration
    from hil.cli.calibrate import save_calibration_or_fail

    model = args.robot
    try:
        motors = read_lerobot_file(args.file)
        cal = calibration_from_lerobot(motors, model, source=str(args.file))
    except LeRobotCalibrationError as err:
        raise CliError(str(err)) from err
    updated = False
    if args.out.exists():
        try:
            old = load_calibration(args.out, model)
        except CalibrationFileError as err:
            raise CliError(f"--out {args.out} exists and cannot be updated: {err}") from err
        cal = old.with_step("servos", "done", servo_map=cal.servo_map,
                            servo_report=cal.servo_report)
        updated = True
    save_calibration_or_fail(args.out, cal)
    rows = _servo_rows(model, cal, motors)
    if args.json:
        print(json.dumps({"robot": model.name, "out": str(args.out), "updated": updated,
                          "servos": rows}, indent=2))
        return 0
    print(f"{model.name}: servo map from {args.file} ({'updated' if updated else 'written'} "
          f"{args.out})")
    print(f"  {'joint':<14} {'id':>3} {'dir':>4} {'zero':>5}  LeRobot range (deg)")
    for r in rows:
        print(f"  {r['joint']:<14} {r['id']:>3} {r['direction']:>+4d} {r['zero_ticks']:>5}  "
              f"{r['range_deg'][0]:+.1f} .. {r['range_deg'][1]:+.1f}")
    for h in model.held:
        m = motors[h.name]
        print(f"  {h.name:<14} {m.id:>3}  held at {math.degrees(h.angle):.1f} deg "
              "(kept in the report)")
    return 0


def cmd_export_lerobot(args: argparse.Namespace) -> int:
    from calibration.lerobot import LeRobotCalibrationError, lerobot_from_calibration
    from calibration.store import CalibrationFileError, load_calibration

    model = args.robot
    if args.out.exists() and not args.force:
        raise CliError(f"{args.out} exists; pass --force to replace it")
    try:
        cal = load_calibration(args.calibration, model)
        export = lerobot_from_calibration(cal, model)
    except (CalibrationFileError, LeRobotCalibrationError) as err:
        raise CliError(str(err)) from err
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(export.motors, f, indent=4)
            f.write("\n")
        os.replace(tmp, args.out)
    except OSError as err:
        raise CliError(f"cannot write {args.out}: {err}") from err
    print(f"{model.name}: LeRobot calibration of {len(export.motors)} motors -> {args.out}")
    if export.derived:
        print(f"  derived (not from an import): {', '.join(export.derived)}; homing_offset 0 "
              "assumes those servos' Homing_Offset registers hold 0, as fkdrl leaves them")
    return 0
