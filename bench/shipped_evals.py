"""Measure a shipped policy and write its ``policies/shipped/NAME.eval.json``.

Runs, for ``NAME`` (arm4, arm7, so101), the evaluations ``fkdrl policies list`` and the
README report: 100 seeded episodes in the FK model, in PyBullet with the block solid (the
default) and in PyBullet with the block a marker the arm passes through, each as the
``fkdrl eval ... --json`` command stored beside its result, so that any figure can be
reproduced by pasting its command. The training and export commands are kept from the file
already there unless ``--train`` / ``--export`` give new ones.

    python bench/shipped_evals.py arm4 [--train "fkdrl train ..."] [--note "..."]

Takes about a minute per policy (the PyBullet episodes).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "shipped"


def evals(name: str) -> list[str]:
    base = f"fkdrl eval --policy policies/shipped/{name}.onnx --robot {name} --episodes 100"
    return [f"{base} --env fk", f"{base} --env pybullet",
            f"{base} --env pybullet --no-block-collision"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("name", choices=["arm4", "arm7", "so101"])
    ap.add_argument("--train", help="the training command (default: the one on file)")
    ap.add_argument("--export", help="the export command (default: the one on file)")
    ap.add_argument("--note", help="a note on the training (kept as train_note)")
    args = ap.parse_args(argv)
    path = SHIPPED / f"{args.name}.eval.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    out = {"policy": f"{args.name}.onnx",
           "train": args.train or old.get("train"),
           **({"train_note": args.note or old["train_note"]}
              if args.note or "train_note" in old else {}),
           "export": args.export or old.get("export")
           or f"fkdrl export --run runs/{args.name}-fkg-td3 --out policies/shipped/{args.name}.onnx",
           "evals": []}
    for command in evals(args.name):
        print(command, flush=True)
        done = subprocess.run([sys.executable, "-m", "hil", *shlex.split(command)[1:], "--json"],
                              cwd=ROOT, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return done.returncode
        result = json.loads(done.stdout)
        out["evals"].append({"command": command, "result": result})
        print(f"  success {result['success_rate'] * 100:.1f} %"
              + (f", block knocked {result['block_knocked_rate'] * 100:.1f} %"
                 if "block_knocked_rate" in result else ""), flush=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
