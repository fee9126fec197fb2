"""One lock for output folders (:mod:`policies.locks`): a held folder refused at once naming
its holder (pid, what, start, command line), a dead holder's lock taken over, an earlier
fkdrl's pid-only lock file and a damaged one still read, and every writer (study, finetune,
improve) holding the same lock."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from policies.locks import (
    LOCK_NAME,
    FolderBusyError,
    Holder,
    command_line,
    hold,
    is_lock_file,
    read_holder,
)
from policies.study import StudyDir, StudyError


@contextlib.contextmanager
def _holder(folder: Path, what: str = "fkdrl improve") -> Iterator[subprocess.Popen[str]]:
    """Another process holding ``folder``'s lock until it is killed."""
    code = ("import sys, time\n"
            "from policies.locks import hold\n"
            "with hold(sys.argv[1], sys.argv[2]):\n"
            "    print('held', flush=True)\n"
            "    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder), what],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_a_held_folder_is_refused_naming_its_holder(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    with _holder(folder) as proc:
        with pytest.raises(FolderBusyError) as busy, hold(folder, "fkdrl finetune"):
            pytest.fail("a second writer got the lock")
        err = busy.value
        assert err.errno == errno.EBUSY and isinstance(err, OSError)
        text = str(err)
        assert text.startswith(f"{folder} is in use by pid {proc.pid} (fkdrl improve, since ")
        assert "UTC: python -c ..." in text and text.endswith("choose another folder")
        assert "\n" not in text
        assert err.holder is not None and err.holder.pid == proc.pid
        assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]


def test_a_dead_holders_lock_is_taken_over(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    with _holder(folder) as proc:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert read_holder(folder) == Holder(proc.pid, "fkdrl improve", "python -c ...",
                                             read_holder(folder).started)  # type: ignore[union-attr]
        with hold(folder, "fkdrl study", command="fkdrl study --out x") as path:
            assert path == folder / LOCK_NAME and is_lock_file(path)
            mine = read_holder(folder)
            assert mine is not None and mine.pid == os.getpid() and mine.what == "fkdrl study"
            assert mine.command == "fkdrl study --out x"
    # Released on exit; the file stays (naming its last holder), and the next takes it.
    with hold(folder):
        pass


@pytest.mark.parametrize(("content", "holder"), [
    ("4242\n", Holder(4242)),  # an earlier fkdrl's lock: the pid alone
    ("", None),
    ("\xff\xfe garbage", None),
    ("[1, 2]", None),
    ('{"pid": true, "what": 3, "command": "x"}', Holder(None, "", "x", "")),
    ('{"pid": -5}', Holder(None)),
])
def test_a_lock_file_of_another_shape_is_read_as_far_as_it_goes(
        tmp_path: Path, content: str, holder: Holder | None) -> None:
    (tmp_path / LOCK_NAME).write_text(content, encoding="utf-8")
    assert read_holder(tmp_path) == holder


def test_a_holder_of_unknown_name_is_another_process_and_a_long_command_is_cut() -> None:
    assert FolderBusyError(Path("x"), None).args[1] == (
        "x is in use by another process; wait for it to end or choose another folder")
    long = Holder(7, "fkdrl study", "fkdrl study " + "--seeds 1 " * 100, "2025-01-01")
    text = long.describe()
    assert text.startswith("pid 7 (fkdrl study, since 2025-01-01: fkdrl study --seeds 1")
    assert text.endswith("...)") and len(text) < 250


def test_the_command_line_as_typed() -> None:
    assert command_line(["/x/hil/__main__.py", "improve", "--out", "a b"]) == \
        "python -m hil improve --out 'a b'"
    assert command_line(["/usr/bin/fkdrl", "study"]) == "fkdrl study"


def test_a_study_and_another_writer_share_the_lock(tmp_path: Path) -> None:
    folder = tmp_path / "study"
    with _holder(folder, "fkdrl improve") as proc, \
            pytest.raises(StudyError, match=rf"in use by pid {proc.pid} \(fkdrl improve"), \
            StudyDir(folder).lock():
        pytest.fail("the study locked a folder another writer holds")
    with StudyDir(folder).lock():
        holder = read_holder(folder)
        assert holder is not None and holder.what == "fkdrl study"
        with pytest.raises(FolderBusyError, match=r"in use by pid \d+ \(fkdrl study"), \
                hold(folder, "fkdrl improve"):
            pass
    assert json.loads((folder / LOCK_NAME).read_text())["pid"] == os.getpid()
