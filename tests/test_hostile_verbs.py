"""A hostile pass over every verb's options and input files, generated as the fault storms are.

For ``export``, ``finetune``, ``improve``, ``study``, ``report``, ``episodes ls|show|export-lerobot|
diagnose``, ``calibrate import-lerobot``, ``run --config``, ``demo --config`` and ``train --set``,
a seeded generator (:data:`SEED`; ``FKDRL_HOSTILE_SEED`` picks another) makes the cases: each
numeric option with values that are no number, not finite, negative, huge (and some that a
range may or may not take); each input file damaged (empty, truncated, random or flipped
bytes, not UTF-8, nested 200,000 deep, a 5,000-digit number, NaN, a key given twice, fields of
the wrong type, 40 MB of blanks, YAML tags, aliases and alias bombs); paths that are folders,
missing, a FIFO, ``/dev/null``, or inside a run directory; outputs that already exist.

Each case calls ``hil.cli.main`` in this process, under a watchdog (:data:`CASE_TIMEOUT_S`),
and must end with exit status 2 and one ``fkdrl: error:`` line (or, where a user may want it,
do its work: exit 0, or reach the stand-in for a session on the arm or the study's workers,
:class:`hostile.Reached`), with no traceback, no internal error and no crash log, and without
changing any file it was given (the shared inputs by mtime, ctime and size; a case's own
existing outputs by sha256). A failure names the seed and the case: ``pytest
tests/test_hostile_verbs.py -k 'CASE'`` runs it again, alone, byte for byte.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from hostile import (
    BINARY_DAMAGE,
    CSV_DAMAGE,
    JSON_DAMAGE,
    YAML_DAMAGE,
    Damage,
    Hung,
    Reached,
    damaged,
    digest,
    linked_copy,
    numbers,
    state_diff,
    tree_state,
    watchdog,
)
from lerobot_calibration import LEROBOT_FILE

from hil.cli import main
from policies.onnx_policy import shipped_policy_path

pytest.importorskip("torch")

SEED = int(os.environ.get("FKDRL_HOSTILE_SEED", "29"))
CASE_TIMEOUT_S = 30.0
"""Longest a case may take before it counts as a hang (the slowest that does its work, a
fine-tune of one update or an export, takes about a second)."""
MAX_LINE = 1300
"""Longest line a refusal may print: a foreign value is shown shortened, never whole."""
SIM = "simservo://arm4?protocol=feetech"
TARGET = "0.17,0.05,0.03,0.286,0.710,1.571"
RUN_CONFIG = "runner: {rate_hz: 100, max_bus_failures: 5}\nsafety: {limit_margin: 0.05}\n" \
             "bus: {retries: 3}\n"


# -- the world every case starts from --------------------------------------------------------


@dataclass(frozen=True)
class World:
    """The valid inputs the cases damage (copies of them; these stay as they are)."""

    root: Path
    run: Path        # a run of fkdrl train (64 steps)
    policy: Path     # its export
    rec: Path        # a recording of three episodes
    study: Path      # a study of two finished runs (their results written as the study does)
    lerobot: Path    # a LeRobot calibration of so101
    cal: Path        # the fkdrl calibration imported from it
    config: Path     # a run config
    robot: Path      # arm4's robot file


def _write_study(root: Path) -> None:
    import csv

    from policies.study import Budget, StudySpec, write_json_atomic

    spec = StudySpec(robots=("arm4",), labels=("td3",), seeds=(0, 1), budget=Budget(steps=4000),
                     test_episodes=100)
    root.mkdir(parents=True)
    write_json_atomic(root / "study.json", {
        "format": "fkdrl-study/1", "study": spec.to_dict(), "created": "t",
        "invocations": [{"command": ["fkdrl", "study"], "workers": 1, "engine": "local",
                         "versions": {}, "machine": {"cpu_model": "Test CPU", "cpu_count": 2,
                                                     "memory_gib": 8, "system": "Linux"}}]})
    for seed in (0, 1):
        key = f"arm4/td3/seed{seed}"
        run_dir = root / "runs" / key
        run_dir.mkdir(parents=True)
        fields = ["time_s", "env_steps", "episodes", "updates", "eval_success", "eval_reward",
                  "eval_pos_p50_mm"]
        with (run_dir / "metrics.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            for i, s in enumerate((0.1, 0.5, 0.9), 1):
                w.writerow({"time_s": 30.0 * i, "env_steps": 1000 * i, "episodes": 60 * i,
                            "updates": 100 * i, "eval_success": s, "eval_reward": 20 * s,
                            "eval_pos_p50_mm": 50 * (1.01 - s)})
        (run_dir / "config.json").write_text(json.dumps({"algo": "td3", "seed": seed}))
        (run_dir / "actor.pt").write_bytes(b"weights")
        write_json_atomic(run_dir / "result.json", {
            "run": {"robot": "arm4", "algo": "td3", "seed": seed, "update_matched": False},
            "key": key, "label": "td3", "train_wall_s": 120.0,
            "summary": {"env_steps": 3000, "updates": 300, "minutes": 2.0,
                        "best_eval_success": 0.9},
            "test": {"success_rate": 0.8, "average_reward": 10.0, "pos_error_mm": {"p50": 3.0},
                     "episodes": 100, "seed": 12345}})


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    from runner.test_finetune import _synthetic_recording

    root = tmp_path_factory.mktemp("hostile-world")
    logs = root.parent / "hostile-world-logs"
    os.environ.setdefault("FKDRL_LOG_DIR", str(logs))
    run, policy = root / "run", root / "policy.onnx"
    assert main(["train", "--robot", "arm4", "--steps", "64", "--out", str(run),
                 "--no-progress", "--set", "eval_episodes=2"]) == 0
    assert main(["export", "--run", str(run), "--out", str(policy),
                 "--parity-samples", "100"]) == 0
    _synthetic_recording(root / "rec", [3, 3, 2], ["complete", "complete", "stopped"])
    _write_study(root / "study")
    lerobot = root / "lerobot.json"
    lerobot.write_text(json.dumps(LEROBOT_FILE, indent=4))
    cal = root / "so101-cal.json"
    assert main(["calibrate", "import-lerobot", str(lerobot), "--robot", "so101", "--out",
                 str(cal)]) == 0
    config = root / "run.yaml"
    config.write_text(RUN_CONFIG)
    robot = root / "arm4.yaml"
    robot.write_bytes((resources.files("policies") / "robots" / "arm4.yaml").read_bytes())
    return World(root, run, policy, root / "rec", root / "study", lerobot, cal, config, robot)


# -- the cases ---------------------------------------------------------------------------------


Build = Callable[[World, Path, random.Random], list[str]]
Before = Callable[[World, Path, random.Random], object]
"""What a case makes before it runs (its value, if any, unused)."""


@dataclass(frozen=True)
class Case:
    """``build(world, case folder, rng) -> argv``; ``refuse``: exit status 2 is the only
    right end (else 0, 2, a safe stop's 3, or reaching a stand-in are all right); ``protect``:
    files of the case folder (relative) that must keep their bytes; ``stubs``: the costly
    parts stood in for (:data:`STUBS`)."""

    name: str
    verb: str
    build: Build
    refuse: bool = True
    protect: tuple[str, ...] = ()
    stubs: tuple[str, ...] = ()


def _fill(argv: list[str], world: World, case: Path) -> list[str]:
    names = {"{case}": str(case), **{"{" + k + "}": str(v) for k, v in vars(world).items()}}
    out = []
    for a in argv:
        for key, value in names.items():
            a = a.replace(key, value)
        out.append(a)
    return out


def _base(*argv: str) -> Build:
    return lambda world, case, rng: _fill(list(argv), world, case)


def _with(base: Build, *extra: str, before: Before | None = None) -> Build:
    """``base`` with ``extra`` appended (a repeated option overrides the one before it);
    ``before(world, case, rng)`` makes the case's files first."""
    def build(world: World, case: Path, rng: random.Random) -> list[str]:
        if before is not None:
            before(world, case, rng)
        return base(world, case, rng) + _fill(list(extra), world, case)
    return build


def _files(named: dict[str, str | bytes]) -> Before:
    """Make files in the case folder (``"a/b.txt": "text"``; a name ending in ``/``: a
    folder), their folders with them."""
    def before(world: World, case: Path, rng: random.Random) -> None:
        for rel, content in named.items():
            path = case / rel
            if rel.endswith("/"):
                path.mkdir(parents=True)
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return before


def _chain(*befores: Before) -> Before:
    def before(world: World, case: Path, rng: random.Random) -> None:
        for b in befores:
            b(world, case, rng)
    return before


def _copy_and_damage(source: str, rel: str, damage: Damage, dest: str) -> Before:
    """Copy the world's ``source`` folder (hard links) to ``case/dest`` and damage its file
    ``rel``."""
    def before(world: World, case: Path, rng: random.Random) -> None:
        copy = linked_copy(getattr(world, source), case / dest)
        damaged(copy / rel, damage, rng)
    return before


def _damaged_file(source: str, damage: Damage, dest: str) -> Before:
    """``case/dest``: the world's file ``source``, damaged."""
    def before(world: World, case: Path, rng: random.Random) -> None:
        shutil.copyfile(getattr(world, source), case / dest)
        damaged(case / dest, damage, rng)
    return before


def _bad_paths(base: Build, option: str | None, verb: str, what: str = "file",
               stubs: tuple[str, ...] = (), taken: tuple[str, ...] = ()) -> Iterator[Case]:
    """``option`` (``None``: a positional argument appended) naming a path that is missing,
    a folder or a file where the other is wanted, a FIFO, ``/dev/null``, or a folder of
    another kind; ``taken``: those of them the verb may take (a missing output folder, an
    empty config)."""
    def mk(path_of: Callable[[Path], str], setup: Callable[[Path], None] | None = None
           ) -> Build:
        def before(world: World, case: Path, rng: random.Random) -> None:
            if setup is not None:
                setup(case)
        def build(world: World, case: Path, rng: random.Random) -> list[str]:
            before(world, case, rng)
            return base(world, case, rng) + ([option] if option else []) + [path_of(case)]
        return build

    def fifo(case: Path) -> None:
        os.mkfifo(case / "fifo")

    def afile(case: Path) -> None:
        (case / "afile").write_text("not what you want\n")

    def adir(case: Path) -> None:
        (case / "adir").mkdir()
        (case / "adir" / "notes.txt").write_text("hello\n")

    def case(kind: str, build: Build) -> Case:
        return Case(f"{verb} {option or what}={kind}", verb, build, refuse=kind not in taken,
                    stubs=stubs)

    yield case("missing", mk(lambda c: str(c / "nope")))
    yield case("fifo", mk(lambda c: str(c / "fifo"), fifo))
    yield case("dev-null", mk(lambda c: "/dev/null"))
    if what == "file":
        yield case("folder", mk(lambda c: str(c / "adir"), adir))
    else:
        yield case("file", mk(lambda c: str(c / "afile"), afile))
        yield case("other-folder", mk(lambda c: str(c / "adir"), adir))


def _numeric(base: Build, option: str, verb: str, rng: random.Random, never: int = 5,
             maybe: int = 2, stubs: tuple[str, ...] = ()) -> Iterator[Case]:
    for value, must in numbers(rng, never, maybe):
        yield Case(f"{verb} {option}={value[:12]!r}", verb, _with(base, option, value),
                   refuse=must, stubs=stubs)


def _damages(base: Build, verb: str, source: str, rel: str, damages: tuple[Damage, ...],
             dest: str, rng: random.Random, k: int | None = None,
             stubs: tuple[str, ...] = ()) -> Iterator[Case]:
    """``base`` (which names ``{case}/dest``) with the file ``rel`` of a copy of ``source``
    damaged, one case per damage (``k`` of them, drawn)."""
    picked = damages if k is None else tuple(rng.sample(damages, min(k, len(damages))))
    for d in picked:
        yield Case(f"{verb} {source}/{rel}={d.name}", verb,
                   _with(base, before=_copy_and_damage(source, rel, d, dest)),
                   refuse=d.refuse, stubs=stubs)


def export_cases(rng: random.Random) -> Iterator[Case]:
    stubs = ("onnx-export",)  # the run read and checked whole; the graph stood in for
    base = _base("export", "--run", "{case}/run", "--out", "{case}/out.onnx",
                 "--parity-samples", "100")
    plain = _with(base, before=lambda w, c, r: linked_copy(w.run, c / "run"))
    yield from _numeric(plain, "--parity-samples", "export", rng, never=6, maybe=1, stubs=stubs)
    for rel, damages in (("config.json", JSON_DAMAGE), ("actor.pt", BINARY_DAMAGE)):
        yield from _damages(base, "export", "run", rel, damages, "run", rng, stubs=stubs)
    yield from _damages(base, "export", "run", "lineage.json", JSON_DAMAGE, "run", rng, k=6,
                        stubs=stubs)
    yield from _bad_paths(_base("export", "--out", "{case}/out.onnx"), "--run", "export",
                          what="folder")
    # Outputs that exist and are no earlier export; a stray OUT.onnx.tmp of the user's.
    for name, content in (("out.onnx", b"my notes\n"), ("out.onnx", bytes(range(256)))):
        yield Case(f"export --out=existing-{len(content)}", "export",
                   _with(plain, before=_files({name: content})), protect=(name,))
    yield Case("export --out=existing-tmp-sibling", "export",
               _with(plain, before=_files({"out.onnx.tmp": b"mine"})),
               refuse=False, protect=("out.onnx.tmp",))
    yield Case("export --out=folder", "export",
               _with(plain, before=_files({"out.onnx/": ""})))
    yield Case("export --out=the-runs-checkpoint", "export",
               _with(plain, "--out", "{case}/run/checkpoint.pt"), protect=("run/checkpoint.pt",))
    yield Case("export --out=under-a-file", "export",
               _with(plain, "--out", "{case}/run/config.json/x.onnx"))


def finetune_cases(rng: random.Random) -> Iterator[Case]:
    # Every case to its training (the run, the recordings, the out folder read and checked,
    # the trainer built); that one update stood in for.
    for c in _finetune_cases(rng):
        yield Case(c.name, c.verb, c.build, c.refuse, c.protect, ("training",))


def _finetune_cases(rng: random.Random) -> Iterator[Case]:
    base = _base("finetune", "--run", "{case}/run", "--episodes", "{case}/rec", "--out",
                 "{case}/ft", "--updates", "1", "--no-progress")

    def copies(world: World, case: Path, rng: random.Random) -> None:
        linked_copy(world.run, case / "run")
        linked_copy(world.rec, case / "rec")

    plain = _with(base, before=copies)
    for option in ("--updates", "--minutes", "--real-ratio"):
        yield from _numeric(plain, option, "finetune", rng, never=4, maybe=1)
    rec_only = _with(_base("finetune", "--run", "{run}", "--episodes", "{case}/rec", "--out",
                           "{case}/ft", "--updates", "1", "--no-progress"))
    run_only = _with(_base("finetune", "--run", "{case}/run", "--episodes", "{rec}", "--out",
                           "{case}/ft", "--updates", "1", "--no-progress"))
    yield from _damages(run_only, "finetune", "run", "config.json", JSON_DAMAGE, "run", rng,
                        k=10)
    yield from _damages(run_only, "finetune", "run", "checkpoint.pt", BINARY_DAMAGE, "run", rng)
    # A fine-tune reads neither the trainer's resume state nor, here, its buffer: damage to
    # them may go unseen, and must do no harm.
    for rel, damages in (("state.json", JSON_DAMAGE), ("buffer.npz", BINARY_DAMAGE)):
        for c in _damages(run_only, "finetune", "run", rel, damages, "run", rng, k=3):
            yield Case(c.name, c.verb, c.build, refuse=False)
    yield from _damages(rec_only, "finetune", "rec", "run.json", JSON_DAMAGE, "rec", rng, k=10)
    yield from _damages(rec_only, "finetune", "rec", "episode_0000.parquet", BINARY_DAMAGE,
                        "rec", rng)
    yield from _bad_paths(_base("finetune", "--run", "{run}", "--out", "{case}/ft",
                                "--updates", "1", "--episodes"), None, "finetune",
                          what="folder")
    yield from _bad_paths(_base("finetune", "--episodes", "{rec}", "--out", "{case}/ft",
                                "--updates", "1", "--run"), None, "finetune", what="folder")
    for d in rng.sample(YAML_DAMAGE, 6):
        yield Case(f"finetune --robot={d.name}", "finetune",
                   _with(base, "--robot", "{case}/robot.yaml",
                         before=_chain(copies, _damaged_file("robot", d, "robot.yaml"))))
    yield Case("finetune --out=the-run-itself", "finetune",
               _with(plain, "--out", "{case}/run"), protect=("run/config.json",))
    yield Case("finetune --out=inside-the-run", "finetune",
               _with(plain, "--out", "{case}/run/ft"))
    yield Case("finetune --out=inside-the-recording", "finetune",
               _with(plain, "--out", "{case}/rec/ft"))
    yield Case("finetune --out=a-file", "finetune",
               _with(plain, "--out", "{case}/notes.txt",
                     before=_files({"notes.txt": "mine"})),
               protect=("notes.txt",))
    yield Case("finetune --episodes=twice", "finetune",
               _with(plain, "--episodes", "{case}/rec", "{case}/rec"))


def improve_cases(rng: random.Random) -> Iterator[Case]:
    stubs = ("session",)
    base = _base("improve", "--robot", "arm4", "--policy", "{policy}", "--run", "{run}",
                 "--mock", "--rounds", "1", "--episodes-per-round", "1", "--updates", "1",
                 "--out", "{case}/imp")
    for option in ("--rounds", "--episodes-per-round", "--updates", "--seed",
                   "--warmup-updates", "--max-steps", "--probe-episodes", "--probe-spread",
                   "--realism-seed"):
        yield from _numeric(base, option, "improve", rng, never=3, maybe=1, stubs=stubs)
    for d in rng.sample(BINARY_DAMAGE, 5):
        yield Case(f"improve --policy={d.name}", "improve",
                   _with(base, "--policy", "{case}/p.onnx",
                         before=_damaged_file("policy", d, "p.onnx")), refuse=d.refuse,
                   stubs=stubs)
    yield Case("improve --policy=another-robots", "improve",
               _with(base, "--policy", str(shipped_policy_path("arm7"))), stubs=stubs)
    for d in rng.sample(YAML_DAMAGE, 6):
        yield Case(f"improve --robot={d.name}", "improve",
                   _with(base, "--robot", "{case}/robot.yaml",
                         before=_damaged_file("robot", d, "robot.yaml")),
                   refuse=d.refuse, stubs=stubs)
    run_only = _base("improve", "--robot", "arm4", "--policy", "{policy}", "--run",
                     "{case}/run", "--mock", "--rounds", "1", "--episodes-per-round", "1",
                     "--updates", "1", "--out", "{case}/imp")
    yield from _damages(run_only, "improve", "run", "config.json", JSON_DAMAGE, "run", rng, k=6,
                        stubs=stubs)
    yield from _damages(run_only, "improve", "run", "checkpoint.pt", BINARY_DAMAGE, "run", rng,
                        k=3, stubs=stubs)
    yield from _bad_paths(_base("improve", "--robot", "arm4", "--policy", "{policy}", "--mock",
                                "--rounds", "1", "--out", "{case}/imp", "--run"), None,
                          "improve", what="folder", stubs=stubs)
    yield from _bad_paths(_base("improve", "--robot", "arm4", "--run", "{run}", "--mock",
                                "--out", "{case}/imp", "--policy"), None, "improve",
                          stubs=stubs)
    for d in rng.sample(JSON_DAMAGE, 8):
        def before(world: World, case: Path, rng: random.Random, d: Damage = d) -> None:
            (case / "imp").mkdir()
            (case / "imp" / "improve.json").write_text(json.dumps(
                {"format": "fkdrl-improve/1", "settings": {}, "rounds": []}))
            damaged(case / "imp" / "improve.json", d, rng)
        yield Case(f"improve --out/improve.json={d.name}", "improve", _with(base, before=before),
                   refuse=d.refuse, protect=("imp/improve.json",) if d.refuse else (),
                   stubs=stubs)
    yield Case("improve --out=inside-the-run", "improve",
               _with(run_only, "--out", "{case}/run/imp",
                     before=lambda w, c, r: linked_copy(w.run, c / "run")), stubs=stubs)
    yield Case("improve --out=a-file", "improve",
               _with(base, "--out", "{case}/notes.txt",
                     before=_files({"notes.txt": "mine"})),
               protect=("notes.txt",), stubs=stubs)
    yield Case("improve --out=a-folder-of-other-things", "improve",
               _with(base, before=_files({"imp/a.txt": "x"})),
               protect=("imp/a.txt",), stubs=stubs)
    for d in rng.sample(JSON_DAMAGE, 4):
        yield Case(f"improve --calibration={d.name}", "improve",
                   _with(base, "--calibration", "{case}/cal.json",
                         before=_damaged_file("cal", d, "cal.json")), refuse=d.refuse,
                   stubs=stubs)


def study_cases(rng: random.Random) -> Iterator[Case]:
    stubs = ("study-workers",)
    base = _base("study", "--robots", "arm4", "--algos", "td3", "--seeds", "1", "--steps",
                 "64", "--test-episodes", "1", "--out", "{case}/study")
    for option in ("--steps", "--episodes", "--minutes", "--test-episodes", "--workers"):
        yield from _numeric(base, option, "study", rng, never=4, maybe=1, stubs=stubs)
    for value, must in (("-1", True), ("1-0", True), ("nan", True), ("9" * 30, True),
                        ("0,0", False), ("", True), ("1-100000000", True), ("a,b", True),
                        (",", True), ("0-", True)):
        yield Case(f"study --seeds={value[:12]!r}", "study", _with(base, "--seeds", value),
                   refuse=must, stubs=stubs)
    for value in ("td4", "", ",", "td3,td3", "td3-um-um", "x" * 5000, "fk-", "-um"):
        yield Case(f"study --algos={value[:12]!r}", "study", _with(base, "--algos", value),
                   refuse=value != "td3,td3", stubs=stubs)
    for value in ("arm99", "", ",", "arm4,arm4", "../../etc/passwd", "x" * 5000):
        yield Case(f"study --robots={value[:12]!r}", "study", _with(base, "--robots", value),
                   refuse=value != "arm4,arm4", stubs=stubs)
    for d in rng.sample(YAML_DAMAGE, 5):
        yield Case(f"study --robots=yaml-{d.name}", "study",
                   _with(base, "--robots", "{case}/robot.yaml",
                         before=_damaged_file("robot", d, "robot.yaml")),
                   refuse=d.refuse, stubs=stubs)
    for kv in ("gamma", "gamma=", "=5", "gamma=nan", "gamma=5", "num_envs=1000000",
               "actor_lr=inf", "batch_size=0.5", "nokey=1", "task.eps=-1", "planner.horizon=0",
               "seed=-1", "heads=1e9", "eval_episodes=0", "hidden=[1e9]", "hidden=x",
               "gamma=" + "9" * 5000):
        yield Case(f"study --set={kv[:20]!r}", "study", _with(base, "--set", kv), stubs=stubs)
    yield from _bad_paths(_base("study", "--robots", "arm4", "--algos", "td3", "--seeds", "1",
                                "--steps", "64", "--out"), None, "study", what="folder",
                          stubs=stubs, taken=("missing", "other-folder"))
    yield Case("study --out=inside-a-run", "study",
               _with(base, "--out", "{case}/run/study",
                     before=lambda w, c, r: linked_copy(w.run, c / "run")), stubs=stubs)
    yield Case("study --out=inside-another-study", "study",
               _with(base, "--out", "{case}/study/runs/sub",
                     before=lambda w, c, r: linked_copy(w.study, c / "study")), stubs=stubs)
    for d in rng.sample(JSON_DAMAGE, 8):
        yield Case(f"study --out/study.json={d.name}", "study",
                   _with(base, before=_copy_and_damage("study", "study.json", d, "study")),
                   refuse=d.refuse, protect=("study/study.json",) if d.refuse else (),
                   stubs=stubs)
    for d in rng.sample(JSON_DAMAGE, 6):
        yield Case(f"study --out/result.json={d.name}", "study",
                   _with(_base("study", "--robots", "arm4", "--algos", "td3", "--seeds", "0-1",
                               "--steps", "4000", "--out", "{case}/study"),
                         before=_copy_and_damage("study", "runs/arm4/td3/seed0/result.json", d,
                                                 "study")), refuse=False, stubs=stubs)


def report_cases(rng: random.Random) -> Iterator[Case]:
    stubs = ("report-figures",)
    base = _base("report", "{case}/study", "--out", "{case}/report")
    plain = _with(base, before=lambda w, c, r: linked_copy(w.study, c / "study"))
    yield from _numeric(plain, "--criterion", "report", rng, never=5, maybe=1, stubs=stubs)
    for value, must in (("-1", True), ("nan", True), ("9" * 30, True), ("", True),
                        ("5", False), ("0-1", False)):
        yield Case(f"report --seeds={value[:12]!r}", "report", _with(plain, "--seeds", value),
                   refuse=must, stubs=stubs)
    yield from _damages(base, "report", "study", "study.json", JSON_DAMAGE, "study", rng, k=10,
                        stubs=stubs)
    for rel in ("result.json", "config.json"):
        for c in _damages(base, "report", "study", f"runs/arm4/td3/seed0/{rel}", JSON_DAMAGE,
                          "study", rng, k=8, stubs=stubs):
            yield Case(c.name, c.verb, c.build, refuse=False, stubs=stubs)
    for c in _damages(base, "report", "study", "runs/arm4/td3/seed0/metrics.csv", CSV_DAMAGE,
                      "study", rng, stubs=stubs):
        yield Case(c.name, c.verb, c.build, refuse=False, stubs=stubs)
    yield from _bad_paths(_base("report", "--out", "{case}/report"), None, "report",
                          what="folder")
    yield Case("report --out=a-file", "report",
               _with(plain, "--out", "{case}/notes.txt",
                     before=_files({"notes.txt": "mine"})),
               protect=("notes.txt",), stubs=stubs)
    yield Case("report --out=the-study-itself", "report", _with(plain, "--out", "{case}/study"),
               refuse=False, protect=("study/study.json",), stubs=stubs)
    yield Case("report --out=a-run-of-the-study", "report",
               _with(plain, "--out", "{case}/study/runs/arm4/td3/seed0"),
               protect=("study/runs/arm4/td3/seed0/result.json",), stubs=stubs)


def episodes_cases(rng: random.Random) -> Iterator[Case]:
    for sub in ("ls", "show"):
        base = _base("episodes", sub, "{case}/rec")
        # The viewers read every episode file on its own when run.json is damaged, naming it.
        for c in _damages(base, f"episodes {sub}", "rec", "run.json", JSON_DAMAGE, "rec", rng,
                          k=8):
            yield Case(c.name, c.verb, c.build, refuse=False)
        for rel in ("episode_0000.parquet", "episode_0002.parquet"):
            for c in _damages(base, f"episodes {sub}", "rec", rel, BINARY_DAMAGE, "rec", rng,
                              k=3):
                yield Case(c.name, c.verb, c.build, refuse=False)
        yield from _bad_paths(_base("episodes", sub), None, f"episodes {sub}", what="folder")
    show = _with(_base("episodes", "show", "{case}/rec"),
                 before=lambda w, c, r: linked_copy(w.rec, c / "rec"))
    for value in ("-1", "99", "9" * 40, "nan", "1.5", "", "0x1"):
        yield Case(f"episodes show episode={value[:12]!r}", "episodes show",
                   _with(show, value))
    lerobot = _base("episodes", "export-lerobot", "{case}/rec", "--out", "{case}/ds")
    plain = _with(lerobot, before=lambda w, c, r: linked_copy(w.rec, c / "rec"))
    yield from _numeric(plain, "--fps", "episodes export-lerobot", rng, never=5, maybe=1)
    for value in ("", "\n\n", "x" * (1 << 20), "\x1b[2J", "\ud800" * 0 + "\u202e evil"):
        yield Case(f"episodes export-lerobot --task={value[:8]!r}", "episodes export-lerobot",
                   _with(plain, "--task", value), refuse=False)
    yield from _damages(lerobot, "episodes export-lerobot", "rec", "run.json", JSON_DAMAGE,
                        "rec", rng, k=8)
    yield from _damages(lerobot, "episodes export-lerobot", "rec", "episode_0001.parquet",
                        BINARY_DAMAGE, "rec", rng, k=4)
    yield Case("episodes export-lerobot --out=existing", "episodes export-lerobot",
               _with(plain, before=_files({"ds/a.txt": "x"})),
               protect=("ds/a.txt",))
    yield Case("episodes export-lerobot --out=a-file", "episodes export-lerobot",
               _with(plain, "--out", "{case}/notes.txt",
                     before=_files({"notes.txt": "mine"})),
               protect=("notes.txt",))
    yield Case("episodes export-lerobot --out=inside-the-recording", "episodes export-lerobot",
               _with(plain, "--out", "{case}/rec/ds"))
    diag = _base("episodes", "diagnose", "{case}/rec")
    plain = _with(diag, before=lambda w, c, r: linked_copy(w.rec, c / "rec"))
    for option in ("--motion-floor", "--max-episodes"):
        yield from _numeric(plain, option, "episodes diagnose", rng, never=5, maybe=1)
    for c in _damages(diag, "episodes diagnose", "rec", "run.json", JSON_DAMAGE, "rec", rng,
                      k=6):
        yield Case(c.name, c.verb, c.build, refuse=False)
    for c in _damages(diag, "episodes diagnose", "rec", "episode_0000.parquet", BINARY_DAMAGE,
                      "rec", rng, k=3):
        yield Case(c.name, c.verb, c.build, refuse=False)
    yield Case("episodes diagnose --out=a-file", "episodes diagnose",
               _with(plain, "--out", "{case}/notes.txt",
                     before=_files({"notes.txt": "mine"})),
               protect=("notes.txt",))
    yield Case("episodes diagnose twice", "episodes diagnose", _with(plain, "{case}/rec"),
               refuse=False)


FIELD_VALUES: list[Any] = [-1, 2**31, 10**400, 1e308, 0.5, "1", None, [], True, 4096, 65536]
"""Values of a LeRobot motor's field: of the wrong type, sign or size, and two in range."""


def lerobot_cases(rng: random.Random) -> Iterator[Case]:
    base = _base("calibrate", "import-lerobot", "{case}/lr.json", "--robot", "so101", "--out",
                 "{case}/cal.json")
    for d in JSON_DAMAGE:
        yield Case(f"calibrate import-lerobot file={d.name}", "calibrate import-lerobot",
                   _with(base, before=_damaged_file("lerobot", d, "lr.json")),
                   refuse=d.refuse)
    for motor, key, value in ((rng.choice(sorted(LEROBOT_FILE)), k, v) for k in
                              ("id", "drive_mode", "homing_offset", "range_min", "range_max")
                              for v in rng.sample(FIELD_VALUES, 3)):
        def before(world: World, case: Path, rng: random.Random, motor: str = motor,
                   key: str = key, value: Any = value) -> None:
            data = json.loads(json.dumps(LEROBOT_FILE))
            data[motor][key] = value
            (case / "lr.json").write_text(json.dumps(data))
        yield Case(f"calibrate import-lerobot {motor}.{key}={str(value)[:10]}",
                   "calibrate import-lerobot", _with(base, before=before),
                   refuse=value is None or isinstance(value, bool | str | list | float)
                   or abs(value) > 2**31)
    yield from _bad_paths(_base("calibrate", "import-lerobot", "--robot", "so101", "--out",
                                "{case}/cal.json"), None, "calibrate import-lerobot")
    good = _with(base, before=lambda w, c, r: shutil.copyfile(w.lerobot, c / "lr.json"))
    for d in rng.sample(JSON_DAMAGE, 8):
        yield Case(f"calibrate import-lerobot --out={d.name}", "calibrate import-lerobot",
                   _with(good, before=_damaged_file("cal", d, "cal.json")),
                   refuse=d.refuse, protect=("cal.json",) if d.refuse else ())
    yield Case("calibrate import-lerobot --out=not-a-calibration", "calibrate import-lerobot",
               _with(good, before=lambda w, c, r: (c / "cal.json").write_text('{"mine": 1}')),
               protect=("cal.json",))
    yield Case("calibrate import-lerobot --out=another-robots", "calibrate import-lerobot",
               _with(good, before=lambda w, c, r: shutil.copyfile(
                   str(resources.files("calibration") / "shipped" / "arm4-mock.json"),
                   c / "cal.json")), protect=("cal.json",))
    yield Case("calibrate import-lerobot --out=a-folder", "calibrate import-lerobot",
               _with(good, "--out", "{case}"))
    yield Case("calibrate import-lerobot --out=the-input", "calibrate import-lerobot",
               _with(good, "--out", "{case}/lr.json"), protect=("lr.json",))
    for value in ("arm99", "", "{case}/lr.json"):
        yield Case(f"calibrate import-lerobot --robot={value[:8]!r}", "calibrate import-lerobot",
                   _with(good, "--robot", value))


def config_cases(rng: random.Random) -> Iterator[Case]:
    run = _base("run", "--robot", "arm4", "--port", SIM, "--protocol", "feetech", "--policy",
                str(shipped_policy_path("arm4")), "--target", TARGET, "--episodes", "1",
                "--max-steps", "1", "--no-home", "--out", "{case}/run", "--config",
                "{case}/cfg.yaml")
    for d in YAML_DAMAGE:
        yield Case(f"run --config={d.name}", "run",
                   _with(run, before=_damaged_file("config", d, "cfg.yaml")), refuse=d.refuse,
                   protect=("cfg.yaml",))
    yield Case("run --config=over-1-MiB", "run", _with(run, before=lambda w, c, r: (
        c / "cfg.yaml").write_bytes(RUN_CONFIG.encode() + b"#" + b" " * (2 << 20) + b"\n")),
               protect=("cfg.yaml",))
    from hil.bus.config import BusConfig
    from hil.runner import RunnerConfig
    from hil.safety import SafetyConfig

    sections = {"runner": RunnerConfig, "safety": SafetyConfig, "bus": BusConfig}
    values = ("nan", ".nan", ".inf", "-.inf", "-1", "0", "1.0e308", "1e400", "x", "[]", "{}",
              "~", "true", "9" * 5000, "[1, 2]", "0x10", "1_000", "'5'")
    for section, cls in sections.items():
        for f in rng.sample(sorted(fld.name for fld in dataclasses.fields(cls)), 5):
            for value in rng.sample(values, 2):
                def before(world: World, case: Path, rng: random.Random, text: str =
                           f"{section}:\n  {f}: {value}\n") -> None:
                    (case / "cfg.yaml").write_text(text)
                yield Case(f"run --config {section}.{f}={value[:10]}", "run",
                           _with(run, before=before), refuse=False)
    yield from _bad_paths(_base("run", "--robot", "arm4", "--port", SIM, "--protocol",
                                "feetech", "--policy", str(shipped_policy_path("arm4")),
                                "--target", TARGET, "--episodes", "1", "--max-steps", "1",
                                "--no-home", "--out", "{case}/run", "--config"), None, "run",
                          taken=("dev-null",))
    demo = _base("demo", "--episodes", "1", "--max-steps", "1", "--out", "{case}/demo",
                 "--config", "{case}/cfg.yaml")
    for d in rng.sample([d for d in YAML_DAMAGE if d.refuse], 4):
        yield Case(f"demo --config={d.name}", "demo",
                   _with(demo, before=_damaged_file("config", d, "cfg.yaml")),
                   protect=("cfg.yaml",), stubs=("demo-session",))
    yield Case("demo --config=the-issues-unstoppable", "demo",
               _with(demo, before=lambda w, c, r: (c / "cfg.yaml").write_text(
                   "bus: {retries: 1000000000, call_budget_s: 1.0e9}\n"
                   "runner: {max_bus_failures: 1000000}\n")), stubs=("demo-session",))


def train_cases(rng: random.Random) -> Iterator[Case]:
    from policies.algos.config import PLANNER_BOUNDS, TRAIN_BOUNDS

    base = _base("train", "--robot", "arm4", "--steps", "64", "--out", "{case}/t",
                 "--no-progress")
    keys = [*TRAIN_BOUNDS, *(f"planner.{k}" for k in PLANNER_BOUNDS), "task.eps",
            "task.max_steps", "hidden", "heads", "arrival_noise", "step.max_time"]
    for key in keys:
        for value in rng.sample(("nan", "inf", "-inf", "-1", "1e308", "x", "", "[]", "{}",
                                 "9" * 5000, "1e-320", "null"), 2):
            yield Case(f"train --set {key}={value[:10]}", "train",
                       _with(base, "--set", f"{key}={value}"),
                       refuse=value not in ("-1", "1e-320", "null"))
    for kv in ("=1", "noequals", "nokey=1", "task.nokey=1", "planner=1", "task=1",
               "gamma=0.5=0.5", "GAMMA=0.5"):
        yield Case(f"train --set {kv}", "train", _with(base, "--set", kv))


GENERATORS = (export_cases, finetune_cases, improve_cases, study_cases, report_cases,
              episodes_cases, lerobot_cases, config_cases, train_cases)


def generate(seed: int) -> list[Case]:
    """Every case, in a stable order; names made unique."""
    cases: list[Case] = []
    for gen in GENERATORS:
        rng = random.Random(f"{seed}:{gen.__name__}")
        cases.extend(gen(rng))
    seen: dict[str, int] = {}
    out = []
    for c in cases:
        n = seen.get(c.name, 0)
        seen[c.name] = n + 1
        out.append(c if n == 0 else Case(f"{c.name}#{n}", c.verb, c.build, c.refuse, c.protect,
                                         c.stubs))
    return out


CASES = generate(SEED)


# -- the stand-ins -----------------------------------------------------------------------------


def _stand_in(what: str) -> Callable[..., Any]:
    def reached(*args: Any, **kwargs: Any) -> Any:
        raise Reached(what)
    return reached


def _figure_stand_in(*args: Any, **kwargs: Any) -> None:
    """A report's figure, written as a few bytes where matplotlib would take a second."""
    path = next(a for a in (*args, *kwargs.values()) if isinstance(a, Path))
    path.write_bytes(b"\x89PNG stand-in")


STUBS: dict[str, list[tuple[str, str, Callable[..., Any]]]] = {
    "session": [("hil.cli.improve", "_session", _stand_in("session"))],
    "study-workers": [("policies.study", "_run_local", _stand_in("study workers"))],
    "demo-session": [("hil.runner", "run_lifecycle", _stand_in("demo session"))],
    "report-figures": [("policies.report", "curves_figure", _figure_stand_in),
                       ("policies.report", "bars_figure", _figure_stand_in)],
    "onnx-export": [("policies.export", "export_policy", _stand_in("onnx export"))],
    "training": [("policies.algos.trainer.Trainer", "run", _stand_in("training"))],
}
"""What a stub stands in for: a session on the arm (improve), the study's worker processes,
the demo's session, an export's ONNX graph, a fine-tune's training (each reached is the verb
having taken every input), and the report's figures (matplotlib: seconds a report; the
report itself is written). An export's and a fine-tune's outputs are tested whole elsewhere
(the --out cases run the export for real)."""


# -- the pass ----------------------------------------------------------------------------------


@dataclass
class Result:
    status: int | str
    err: str
    seconds: float
    problems: list[str] = field(default_factory=list)


def _check_lines(case: Case, status: int | str, err: str) -> list[str]:
    problems = []
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if "Traceback" in err:
        problems.append("a traceback on stderr")
    if "internal error" in err:
        problems.append("an internal error")
    long = [ln for ln in lines if len(ln) > MAX_LINE]
    if long:
        problems.append(f"a line of {len(long[0])} characters")
    if status == 2:
        errors = [ln for ln in lines if ln.startswith("fkdrl: error: ")]
        if len(errors) != 1 or lines[-1] != errors[0]:
            problems.append("not one closing 'fkdrl: error:' line")
    return problems


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_hostile_invocation_is_refused_in_one_line_or_done(
        case: Case, world: World, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import importlib

    logs = tmp_path / "logs"
    monkeypatch.setenv("FKDRL_LOG_DIR", str(logs))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    for stub in case.stubs:
        for module, name, replacement in STUBS[stub]:
            owner: Any = None
            try:
                owner = importlib.import_module(module)
            except ModuleNotFoundError:  # a class in a module: "pkg.mod.Class"
                mod, cls = module.rsplit(".", 1)
                owner = getattr(importlib.import_module(mod), cls)
            monkeypatch.setattr(owner, name, replacement)
    folder = tmp_path / "case"
    folder.mkdir()
    rng = random.Random(f"{SEED}:{case.name}")
    argv = case.build(world, folder, rng)
    shown = " ".join(a if len(a) < 80 else a[:60] + f"...({len(a)} chars)" for a in argv)
    where = f"seed {SEED}, case {case.name!r}: fkdrl {shown}"
    world_before = tree_state(world.root)
    protected = {p: digest(folder / p) for p in case.protect}
    assert all(protected.values()), f"{where}: the case made no {case.protect}"
    t0 = time.monotonic()
    status: int | str
    try:
        with watchdog(CASE_TIMEOUT_S):
            status = main(argv)
    except Hung as err:
        status = f"hung ({err})"
    except Reached as stub:
        status = f"reached {stub}"
    took = time.monotonic() - t0
    stderr = capsys.readouterr().err
    problems = _check_lines(case, status, stderr)
    if isinstance(status, str) and status.startswith("hung"):
        problems.append(status)
    elif case.refuse and status != 2:
        problems.append(f"not refused (exit {status})")
    elif status not in (0, 2, 3) and not str(status).startswith("reached"):
        problems.append(f"exit {status}")
    if logs.exists() and any(logs.iterdir()):
        log = sorted(logs.iterdir())[0].read_text(encoding="utf-8").strip().splitlines()
        problems.append(f"a crash log ending {' | '.join(ln.strip() for ln in log[-3:])}")
    problems += [f"the world: {d}" for d in state_diff(world_before, tree_state(world.root))]
    problems += [f"{p} changed" for p, h in protected.items() if digest(folder / p) != h]
    if (folder / "PWNED").exists() or (cwd / "PWNED").exists():
        problems.append("a YAML tag ran a command")
    if any(cwd.iterdir()):
        problems.append(f"wrote into the working folder: {sorted(p.name for p in cwd.iterdir())}")
    tail = stderr.strip().splitlines()[-3:]
    assert not problems, f"{where}\n  -> {'; '.join(problems)} after {took:.1f} s\n  stderr: " \
                         + "\n          ".join(ln[:300] for ln in tail)


def test_the_pass_covers_every_verb_and_is_reproducible() -> None:
    verbs = {c.verb for c in CASES}
    assert verbs >= {"export", "finetune", "improve", "study", "report", "episodes ls",
                     "episodes show", "episodes export-lerobot", "episodes diagnose",
                     "calibrate import-lerobot", "run", "demo", "train"}
    assert len(CASES) >= 500
    again = generate(SEED)
    assert [c.name for c in again] == [c.name for c in CASES]
    assert hashlib.sha256(" ".join(c.name for c in generate(SEED + 1)).encode()).hexdigest() != \
        hashlib.sha256(" ".join(c.name for c in CASES).encode()).hexdigest()
