"""One lock per output folder, naming its holder: every verb that writes into a folder of its
own (``fkdrl study``, ``fkdrl finetune`` and the runs made from a policy, ``fkdrl improve``)
holds it while it writes; and :func:`enclosing_output`, which says when such a folder would lie
inside another verb's output (a training run, a study, a recording, an improve).

The lock is an ``flock`` on a file in the folder (:data:`LOCK_NAME`), taken without waiting:
a second writer is refused at once with :class:`FolderBusyError`, whose message names the
holder (its pid, what it is, when it started and its command line, as the holder wrote them
into the file). The kernel releases the lock when the holder's process ends however it ends
(SIGKILL, an out-of-memory kill), so a lock file left by a dead process is simply taken over
by the next writer, which writes itself into it. The file stays in the folder after the
holder ends (removing it would let a third writer lock a new file beside one still held);
readers of a folder skip it (:func:`is_lock_file`).

What the lock does not cover: folders on a network filesystem whose ``flock`` is local to
each machine, and writers of an fkdrl from before this module, which wrote only their pid
into the same file (still read, and still excluded: the ``flock`` is the same).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shlex
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

LOCK_NAME = "study.lock"
"""The lock file's name in every folder (the study's, which had the first lock: the folders
earlier versions wrote keep excluding their writers)."""
COMMAND_CHARS = 160
"""Most characters of the holder's command line a refusal shows."""
_MAX_READ = 4096


def is_lock_file(path: Path) -> bool:
    """Whether ``path`` is a lock file (this module's, or another ``*.lock`` beside it, as a
    study's ``workers.lock``): what a reader of the folder leaves out."""
    return path.suffix == ".lock" and path.is_file()


@dataclass(frozen=True)
class Holder:
    """Who holds (or last held) a folder's lock, as written into its lock file."""

    pid: int | None
    what: str = ""
    command: str = ""
    started: str = ""

    def describe(self) -> str:
        """``pid 123 (fkdrl improve, since 2025-01-02 03:04:05 UTC: fkdrl improve ...)``."""
        who = "another process" if self.pid is None else f"pid {self.pid}"
        parts = [p for p in (self.what, f"since {self.started}" if self.started else "") if p]
        detail = ", ".join(parts)
        if self.command:
            command = self.command if len(self.command) <= COMMAND_CHARS else \
                self.command[:COMMAND_CHARS - 3] + "..."
            detail = f"{detail}: {command}" if detail else command
        return f"{who} ({detail})" if detail else who


class FolderBusyError(OSError):
    """Another live process holds the folder's lock; ``holder`` says who (``None``: its file
    could not be read). An ``OSError`` (``EBUSY``) whose text is the one-line refusal."""

    def __init__(self, folder: Path, holder: Holder | None) -> None:
        self.folder = folder
        self.holder = holder
        who = holder.describe() if holder is not None else "another process"
        super().__init__(errno.EBUSY, f"{folder} is in use by {who}; wait for it to end or "
                                      "choose another folder")

    def __str__(self) -> str:
        return str(self.strerror)


def command_line(argv: list[str] | None = None) -> str:
    """This process's command line as its user typed it (``python -m hil`` for the module
    entry point), quoted for a shell."""
    argv = list(sys.argv if argv is None else argv) or ["python"]
    first = Path(argv[0])
    if first.name == "__main__.py":
        prog = f"python -m {first.parent.name}"
    elif argv[0] == "-c":
        prog = "python -c ..."
        argv = argv[:1]
    else:
        prog = first.name
    return " ".join([prog, *(shlex.quote(a) for a in argv[1:])])


def read_holder(folder: str | Path, name: str = LOCK_NAME) -> Holder | None:
    """The holder ``folder``'s lock file names (``None``: no file, or nothing readable in
    it). Reads at most 4 KiB: a lock file is one short line."""
    try:
        with (Path(folder) / name).open("rb") as fh:
            raw = fh.read(_MAX_READ)
    except OSError:
        return None
    text = raw.decode("utf-8", "replace").strip()
    if text.isdigit():  # an earlier fkdrl's lock: the pid alone
        return Holder(int(text))
    try:
        data = json.loads(text)
    except ValueError:
        return None
    if not isinstance(data, dict):
        return None
    pid = data.get("pid")

    def field(key: str) -> str:
        value = data.get(key)
        return value if isinstance(value, str) else ""

    return Holder(pid if isinstance(pid, int) and not isinstance(pid, bool) and pid > 0
                  else None, field("what"), field("command"), field("started"))


OUTPUT_KINDS = ("run", "study", "recording", "improve")


def _kind_of(folder: Path) -> str | None:
    """What fkdrl output ``folder`` is, by the files that make one (``None``: none)."""
    if (folder / "config.json").is_file() and any(
            (folder / n).exists() for n in ("metrics.csv", "checkpoint.pt", "actor.pt")):
        return "run"
    for kind, name in (("study", "study.json"), ("recording", "run.json"),
                       ("improve", "improve.json")):
        if (folder / name).is_file():
            return kind
    return None


_KIND_TEXT = {"run": "the training run", "study": "the study", "recording": "the recording",
              "improve": "the improve"}


def enclosing_output(path: str | Path, kinds: tuple[str, ...] = OUTPUT_KINDS, *,
                     itself: bool = False) -> str | None:
    """``"the training run /x/run"`` when ``path`` lies inside a folder that fkdrl wrote as
    one of ``kinds`` (a training run, a study, a recording, an improve; its parents are
    looked at, and with ``itself`` ``path`` too), else ``None``: a verb's output written
    there would be taken for a part of that one (a study's run, a recording's episode) or mix
    with it."""
    p = Path(path).resolve()
    for folder in (p, *p.parents) if itself else p.parents:
        kind = _kind_of(folder)
        if kind in kinds:
            return f"{_KIND_TEXT[kind]} {folder}"
    return None


@contextlib.contextmanager
def hold(folder: str | Path, what: str = "", *, name: str = LOCK_NAME,
         command: str | None = None) -> Iterator[Path]:
    """Hold ``folder``'s lock while the body runs (the folder made where missing); yields the
    lock file's path. Refused at once with :class:`FolderBusyError` naming the holder while
    another process holds it. ``what``: the kind of writer this is (``"fkdrl improve"``),
    written into the lock file with this process's pid, its ``command`` (default its command
    line) and the time it took the lock, for the refusal another writer gets."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    fh = path.open("a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = None
            for _ in range(3):  # the holder may be writing itself in this very moment
                holder = read_holder(folder, name)
                if holder is not None:
                    break
                time.sleep(0.01)
            raise FolderBusyError(folder, holder) from None
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps({
            "pid": os.getpid(), "what": what,
            "command": command if command is not None else command_line(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}) + "\n")
        fh.flush()
        yield path
    finally:
        fh.close()  # releases the flock


__all__ = ["LOCK_NAME", "OUTPUT_KINDS", "FolderBusyError", "Holder", "command_line",
           "enclosing_output", "hold", "is_lock_file", "read_holder"]
