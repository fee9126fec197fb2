"""``fkdrl mock serve`` in a subprocess, for tests that talk to it over its pseudo-terminal,
and the CLI runner those tests start against it."""

from __future__ import annotations

import select
import signal
import subprocess
import sys

STARTUP_TIMEOUT_S = 60.0

CLI_REPORTING_IMPORTS = (
    "import sys\n"
    "from hil.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "bad = sorted(m for m in ('torch', 'pybullet') if m in sys.modules)\n"
    "print('FORBIDDEN_MODULES=' + ','.join(bad), file=sys.stderr)\n"
    "sys.exit(rc)\n"
)
"""``python -c`` source that runs the fkdrl CLI on its arguments, then reports on stderr which
modules the on-robot path must not load (torch, pybullet) the process had loaded."""


class MockServer:
    """``fkdrl mock serve --robot R --protocol P [extra]`` in a subprocess; :attr:`path` is the
    pty device it printed as its first line."""

    def __init__(self, robot: str = "arm4", protocol: str = "feetech", *extra: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil", "mock", "serve", "--robot", robot,
             "--protocol", protocol, *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], STARTUP_TIMEOUT_S)
        line = self.proc.stdout.readline().strip() if ready else ""
        if not line.startswith("/dev/"):
            self.stop()
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise RuntimeError(f"mock serve printed {line!r}; stderr: {err}")
        self.path = line

    def stop(self) -> int:
        """SIGTERM (as a service manager would stop it), then the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None and not stream.closed:
                stream.close()
        return int(self.proc.returncode)
