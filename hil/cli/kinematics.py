"""``fkdrl calibrate kinematics``: a corrected robot file from recorded episodes.

Pairs each recorded joint reading with the tool pose the camera observed through the tool
marker (:mod:`calibration.recorded_poses`), fits the robot's zero offsets and D-H lengths
(:func:`calibration.kinematics_id.identify_kinematics`) and writes a robot file that records
what it was derived from. A fit the data cannot support is refused, naming the parameters and
what to record. The recordings are only read.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from hil.cli import CliError, float_list, number, out_file, robot_arg

EPILOG = """\
samples: every tick whose joint read succeeded and whose camera frame showed the tool
marker (recorded by `fkdrl run` / `fkdrl demo` with a marker in the calibration file),
one per camera frame; ticks whose marker reprojects worse than --max-reprojection are
dropped. Spread the recorded targets over the workspace: a joint that hardly moves
cannot have its zero offset identified, and the refusal says so. Reach episodes take the
arm through a narrow family of poses: fit them with --prior, which corrects the tool
position near those poses and keeps what they cannot separate near the robot file.

base frame: by default the fit also corrects the observation frame (the camera
extrinsics are measured too, so the base frame is known only to millimetres); the
correction is printed as base.* and belongs to the camera extrinsics, not to the robot
file. --base known trusts the extrinsics exactly.

The corrected file keeps the robot's name and records its origin (derived_from):
policies and calibrations made for the original file hold for it.

example:
  fkdrl calibrate kinematics --robot arm4 --episodes runs/demo/recording \\
      --out arm4-corrected.yaml
"""


def register(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser(
        "kinematics", help="corrected robot file (zero offsets, link lengths) from recordings",
        description="Kinematic identification: fit per-joint zero offsets and D-H length "
                    "corrections by least squares to recorded pairs of measured joints and "
                    "camera-observed tool poses; print the residual before and after and every "
                    "parameter with its uncertainty; write a corrected robot file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", type=robot_arg, required=True,
                   help="built-in robot name or robot YAML the recordings were made with")
    p.add_argument("--episodes", type=Path, nargs="+", required=True, metavar="DIR",
                   help="recording directories (a run's run.json and episode files)")
    p.add_argument("--out", type=out_file, required=True, metavar="FILE",
                   help="corrected robot YAML to write")
    p.add_argument("--base", choices=("estimate", "known"), default="estimate",
                   help="estimate the observation frame too, or trust the camera "
                        "extrinsics exactly")
    p.add_argument("--params", default=None, metavar="NAMES",
                   help="comma-separated parameters to fit, e.g. dh[1].theta,dh[2].a "
                        "(default: every zero offset and length the data can identify)")
    p.add_argument("--max-reprojection", type=number(0.0, 100.0, "px", lo_open=True),
                   default=2.0, metavar="PX",
                   help="drop marker views that reproject worse than this (default 2 px)")
    p.add_argument("--prior", type=prior_arg, default=None, metavar="DEG,MM",
                   help="fit with a prior: corrections spread DEG (zero offsets) and MM "
                        "(lengths), e.g. 1,1; what the poses leave undetermined then stays "
                        "near the robot file instead of refusing the fit (default: no prior)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_kinematics)


def prior_arg(text: str) -> Any:
    """argparse type for ``--prior DEG,MM``: two positive numbers."""
    from calibration.kinematics_id import IdentificationError, Prior

    values = float_list(text)
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected DEG,MM (2 numbers), got {text!r}")
    try:
        return Prior(math.radians(values[0]), values[1] * 1e-3)
    except IdentificationError as err:
        raise argparse.ArgumentTypeError(f"{err} (in {text!r})") from err


def _result_json(result: Any, out: Path, poses: Any) -> dict[str, Any]:
    return {
        "robot": result.nominal.name, "out": str(out), "sha256": result.model.sha256,
        "samples": result.samples, "rotation_samples": result.rotation_samples,
        "recordings": [{"directory": d, "episodes": e, "samples": s}
                       for d, e, s in poses.per_directory],
        "dropped_ticks": poses.dropped, "base": result.base,
        "residual_mm": {"before": result.residual_before.to_dict(),
                        "after": result.residual_after.to_dict()},
        "condition_number": result.condition_number, "sigma0": result.sigma0,
        "parameters": [{"name": p.name, "unit": p.unit, "nominal": p.nominal,
                        "correction": p.correction, "std": p.std, "meaning": p.meaning}
                       for p in result.parameters],
        "not_estimated": [{"name": e.name, "reason": e.reason} for e in result.excluded],
        "prior": None if result.prior is None else {
            "angle_deg": math.degrees(result.prior.angle), "length_mm": result.prior.length * 1e3},
        "held_by_prior": list(result.held_by_prior),
    }


def cmd_kinematics(args: argparse.Namespace) -> int:
    from calibration.kinematics_id import (
        IdentificationError,
        format_identification,
        identify_kinematics,
        write_corrected_robot,
    )
    from calibration.recorded_poses import RecordedPosesError, poses_from_recordings

    model = args.robot
    for d in args.episodes:
        if not d.is_dir():
            raise CliError(f"--episodes: {str(d)!r} is not a directory")
    params = None
    if args.params is not None:
        params = [s.strip() for s in args.params.split(",") if s.strip()]
        if not params:
            raise CliError(f"--params: no parameter names in {args.params!r}")
    try:
        poses = poses_from_recordings(model, args.episodes,
                                      max_reprojection_px=args.max_reprojection)
        rotations = poses.rotations if poses.rotation_count else None
        result = identify_kinematics(model, poses.q, poses.positions, rotations=rotations,
                                     params=params, base=args.base, prior=args.prior)
        corrected = write_corrected_robot(result, args.out, derived_from=poses.description())
    except RecordedPosesError as err:
        raise CliError(f"kinematic identification refused: {err}") from err
    except IdentificationError as err:
        hint = ("; or fit with a prior (--prior 1,1) to keep what these poses cannot determine "
                "near the robot file" if err.parameters and args.prior is None else "")
        raise CliError(f"kinematic identification refused: {err}{hint}") from err
    if args.json:
        print(json.dumps(_result_json(result, args.out, poses), indent=2,
                         default=lambda v: None if isinstance(v, float) and math.isnan(v) else v))
        return 0
    for d, e, s in poses.per_directory:
        print(f"{d}: {e} episodes, {s} samples")
    if poses.dropped:
        print("ticks left out: " + ", ".join(f"{k} {v}" for k, v in poses.dropped.items()))
    print(format_identification(result))
    print(f"wrote {args.out} (robot {corrected.name!r}, sha256 {corrected.sha256[:12]}, "
          f"derived from sha256 {model.sha256[:12]})")
    return 0
