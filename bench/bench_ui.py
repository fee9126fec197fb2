"""The 100 Hz loop's jitter with the Run page open against without it.

Run from the repository root (needs the ui and sim extras; playwright and Debian's chromium
for the page, else a poller that asks what the page asks, at the page's rates)::

    python bench/bench_ui.py [--rounds 3] [--episodes 3] [--run-in process|thread]
                             [--loop-priority N] [--poller]

Starts ``fkdrl ui --mock --robot arm4`` on a free port, then per round two runs of the same
episodes: one with nothing watching but a long-poll on the run's state, one with the Run page
open in a headless Chromium (the live image, the plots, the status). Printed: each run's
loop jitter p50/p99 and achieved rate (the runner's own figures, from the recording's
run.json), its overruns and the machine's load average, and the median p99 of each side.
Nothing is asserted: on a machine shared with other work the figures move with the load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from statistics import median
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ui.conftest import CHROMIUM, UiServer, get_json  # the tests' server


def _post(url: str, body: dict[str, Any]) -> Any:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _wait_ended(server: UiServer, last: int) -> dict[str, Any]:
    """Follow the run by long-polling its events after ``last``: no load to speak of."""
    while True:
        r = get_json(f"{server.url}/api/events?since={last}&wait=5", timeout=10)
        last = r["last"]
        for e in r["events"]:
            if e["kind"] == "state" and e["data"]["state"] in (
                    "finished", "stopped", "refused", "failed"):
                return get_json(server.url + "/api/status")


def _poller(server: UiServer, stop: threading.Event) -> None:
    """What the Run page asks, at its rates, where no browser can be had."""
    last, t_frame = 0, 0.0
    while not stop.is_set():
        status = get_json(server.url + "/api/status")
        r = get_json(f"{server.url}/api/events?since={last}&wait=0.4", timeout=10)
        last = r["last"]
        if status.get("frame_seq") is not None and time.monotonic() - t_frame > 1.0:
            t_frame = time.monotonic()
            try:
                with urllib.request.urlopen(server.url + "/api/frame.jpg", timeout=10) as f:
                    f.read()
            except urllib.error.HTTPError:  # between runs: no frame yet
                pass


def _loop(status: dict[str, Any]) -> dict[str, Any]:
    meta = json.loads((Path(status["recording"]) / "run.json").read_text())
    return meta["summary"]["loop"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--poller", action="store_true",
                    help="watch with the poller instead of a browser (the server's share alone)")
    ap.add_argument("--run-in", choices=("process", "thread"), default="process",
                    help="fkdrl ui's --run-in: the loop in a child process (default) or on "
                         "a thread of the server")
    ap.add_argument("--loop-priority", type=int, default=None, metavar="N",
                    help="fkdrl ui's --loop-priority (real-time priority of the loop)")
    ap.add_argument("--config", type=Path, default=None, metavar="YAML",
                    help="fkdrl ui's --config (runner settings, e.g. runner.observe_in)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-ui-"))
    ui_args = ["--run-in", args.run_in]
    if args.config is not None:
        ui_args += ["--config", str(args.config)]
    if args.loop_priority is not None:
        ui_args += ["--loop-priority", str(args.loop_priority)]
    server = UiServer(tmp / "runs", *ui_args)
    browser = pw = None
    try:
        try:
            if args.poller:
                raise RuntimeError("--poller given")
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
            watcher = "the Run page in headless Chromium"
        except Exception as err:  # no playwright or no browser: the poller stands in
            print(f"(no browser: {type(err).__name__}: {err}; polling as the page does)")
            watcher = "a poller at the page's rates"
        p99: dict[str, list[float]] = {"without": [], "with": []}
        for rnd in range(args.rounds):
            for side in ("without", "with"):
                stop = threading.Event()
                page = thread = None
                if side == "with" and browser is not None:
                    page = browser.new_page()
                    page.goto(server.url + "/run")
                elif side == "with":
                    thread = threading.Thread(target=_poller, args=(server, stop), daemon=True)
                    thread.start()
                last = get_json(server.url + "/api/events")["last"]
                _post(server.url + "/api/run", {"episodes": args.episodes})
                status = _wait_ended(server, last)
                stop.set()
                if page is not None:
                    page.close()
                if thread is not None:
                    thread.join(10)
                loop = _loop(status)
                p99[side].append(loop["jitter_p99_s"])
                # A tick later than a whole period counts as an overrun and its lateness is
                # taken from the next deadline (hil/timing.py), so where most ticks overrun the
                # p99 stays under one period whatever the load: the overruns and the load
                # average say whether the jitter figures mean anything.
                print(f"round {rnd} {side:7s} the page: {status['state']}, "
                      f"{loop['achieved_hz']:.1f} Hz, jitter p50 "
                      f"{loop['jitter_p50_s'] * 1e3:.3f} ms p99 {loop['jitter_p99_s'] * 1e3:.3f} ms, "
                      f"overruns {loop['overruns']} of {loop['ticks']} ticks, load average "
                      f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
        print(f"watcher: {watcher}; fkdrl ui {' '.join(ui_args)}")
        print(f"median p99 jitter without the page {median(p99['without']) * 1e3:.3f} ms, "
              f"with it {median(p99['with']) * 1e3:.3f} ms "
              f"({args.rounds} rounds of {args.episodes} episodes)")
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        server.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
