"""What watching costs the daemon: `weldctl demo` welds with nothing attached, then the same weld with `weldctl ui`,
five WebSocket clients and one Chromium page attached, and the daemon's own `stats` of both side by side.

Run: `python3 -m weldctl.ui.bench [--pairs N] [--no-browser]`. Prints one JSON object per weld, then a table.
Chromium (via Playwright) is optional: without it the attached runs have the UI and the five clients only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync"]
WS_CLIENTS = 5


def _cpu_s(pids) -> float:
    total = 0
    for pid in pids:
        with contextlib.suppress(OSError, IndexError):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def _descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout.split()
    kids = [int(x) for x in out]
    return kids + [g for k in kids for g in _descendants(k)]


class _Clients(threading.Thread):
    """WS_CLIENTS WebSocket clients reading the push in their own event loop; counts messages per client."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.counts = [0] * WS_CLIENTS
        self._stop = threading.Event()

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as session:
            async def one(i):
                async with session.ws_connect(self.url + "ws") as ws:
                    while not self._stop.is_set():
                        with contextlib.suppress(TimeoutError):
                            msg = await ws.receive(timeout=0.5)
                            if msg.type == aiohttp.WSMsgType.TEXT:
                                self.counts[i] += 1
                            elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                                return

            await asyncio.gather(*(one(i) for i in range(WS_CLIENTS)), return_exceptions=True)

    def stop(self) -> None:
        self._stop.set()
        self.join(timeout=5)


def run_weld(work: Path, attach: bool, browser: bool) -> dict:
    """One `weldctl demo` into `work`; attach: the UI, the clients (and Chromium) from the daemon's start."""
    log = open(work / "demo.stderr", "wb")
    demo = subprocess.Popen([sys.executable, "-m", "weldctl.cli", "demo", "--json", "--keep", str(work)],
                            stdout=subprocess.PIPE, stderr=log, text=True)
    ui = clients = pw = page = None
    extra = {}
    try:
        if attach:
            sock = work / "weldctl.sock"
            while not sock.exists():
                if demo.poll() is not None:
                    break
                time.sleep(0.2)
            ui = subprocess.Popen([sys.executable, "-m", "weldctl.cli", "ui", "--socket", str(sock), "--port", "0",
                                   "--config", str(work / "cell.toml")], stdout=subprocess.PIPE,
                                  stderr=open(work / "ui.log", "wb"), text=True)
            line = ui.stdout.readline()
            url = line.split()[3]
            clients = _Clients(url)
            clients.start()
            if browser:
                from playwright.sync_api import sync_playwright

                pw = sync_playwright().start()
                b = pw.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
                page = b.new_page(viewport={"width": 1500, "height": 1250})
                page.goto(url)
            cpu0 = _cpu_s([ui.pid]), _cpu_s(_descendants(os.getpid()) if browser else [])
            t0 = time.monotonic()
        while demo.poll() is None:
            if page is not None:
                page.wait_for_timeout(500)
            else:
                time.sleep(0.5)
        if attach:
            dt = time.monotonic() - t0
            extra = {"ui_cpu_fraction": (_cpu_s([ui.pid]) - cpu0[0]) / dt,
                     "ws_messages_per_s": [round(c / dt, 1) for c in clients.counts]}
            if browser:
                chrome = [p for p in _descendants(os.getpid()) if p not in (ui.pid, demo.pid)]
                extra["browser_and_driver_cpu_fraction"] = (_cpu_s(chrome) - cpu0[1]) / dt
    finally:
        if pw is not None:
            with contextlib.suppress(Exception):
                pw.stop()
        if clients is not None:
            clients.stop()
        if ui is not None:
            ui.terminate()
            ui.wait(timeout=10)
        if demo.poll() is None:
            demo.terminate()
            demo.wait(timeout=30)
        log.close()
    out = demo.stdout.read().strip().splitlines()
    s = json.loads(out[-1]) if out else {}
    keys = ("completed", "cycles", "overruns", "compute_us_p50", "compute_us_p99", "compute_us_p999",
            "compute_us_max", "lateness_us_p50", "lateness_us_p99", "lateness_us_max", "ipc_max_us",
            "max_internal_force_error_n", "rms_internal_force_error_n")
    row = {"attached": attach, **{k: s.get(k) for k in keys}, **extra}
    if "stages_us" in s:
        row["publish_us"] = s["stages_us"]["publish"]
    if not s.get("completed"):
        row["failure"] = (work / "demo.stderr").read_text()[-600:]
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m weldctl.ui.bench", description=__doc__)
    parser.add_argument("--pairs", type=int, default=1, help="welds of each kind, alternating (default 1)")
    parser.add_argument("--no-browser", action="store_true")
    args = parser.parse_args(argv)
    browser = not args.no_browser and os.path.exists(CHROMIUM)
    if browser:
        try:
            import playwright  # noqa: F401
        except ImportError:
            browser = False
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    rows = []
    for _ in range(args.pairs):
        for attach in (False, True):
            work = Path(tempfile.mkdtemp(prefix="weldctl-ui-bench-", dir=base))
            try:
                row = run_weld(work, attach, browser)
            finally:
                shutil.rmtree(work, ignore_errors=True)
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(f"{'attached':>9} {'done':>5} {'overruns':>8} {'compute p50/p99/max us':>24} {'lateness p99/max us':>20} "
          f"{'ipc max us':>10} {'publish p50/p99 us':>18}")
    for r in rows:
        pub = r.get("publish_us") or {}
        print(f"{str(r['attached']):>9} {str(r['completed']):>5} {r['overruns']!s:>8} "
              f"{r['compute_us_p50']!s:>7}/{r['compute_us_p99']!s}/{r['compute_us_max']!s} "
              f"{r['lateness_us_p99']!s:>9}/{r['lateness_us_max']!s} {r['ipc_max_us']!s:>10} "
              f"{pub.get('p50')!s}/{pub.get('p99')!s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
