#!/usr/bin/env python3
"""Open a fleet recording in the real Rerun web viewer, in headless Chromium, and save a
screenshot at a chosen tick: the recording as a person sees it, blueprint and all.

    python3 scripts/screenshot_rrd.py out/intersection4.rrd --tick 120 --out docs/intersection4.png

Needs Debian's `chromium` (`apt-get install chromium`) and `playwright` from PyPI (no browser
download: it drives /usr/bin/chromium). The viewer's wasm takes tens of seconds to start on
software rendering; `--wait` sets how long to give it. The native viewer renders black under Xvfb
with the software Vulkan driver here, and the web viewer's WebGPU path crashes, so this uses the
web viewer with `renderer=webgl` on SwiftShader.
"""
import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False


def last_tick(path: str) -> int:
    """The recording's last tick (where the viewer opens)."""
    from rerun.experimental import RrdReader

    robots = RrdReader(path).stream().collect().reader(index="tick", contents="/world/robots").to_arrow_table()
    return int(max(robots.column("tick").to_pylist()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rrd", help="the recording (.rrd)")
    ap.add_argument("--tick", type=int, help="put the time cursor here (default: the end)")
    ap.add_argument("--out", default="screenshot.png")
    ap.add_argument("--size", default="1600x900", help="window size, WIDTHxHEIGHT")
    ap.add_argument("--wait", type=float, default=45.0, help="seconds to let the viewer start and load")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = ap.parse_args()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("screenshot_rrd: needs playwright (pip install playwright)", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.split("x"))
    last = last_tick(args.rrd)
    web, grpc = free_port(), free_port()
    rerun = shutil.which("rerun")
    if rerun is None:
        print("screenshot_rrd: needs the `rerun` command (pip install rerun-sdk)", file=sys.stderr)
        return 2
    server = subprocess.Popen(
        [rerun, "--web-viewer", "--web-viewer-port", str(web), "--port", str(grpc), args.rrd],
        env={**os.environ, "RERUN_ANALYTICS": "off"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        # `rerun` may be a wrapper that starts the real server as its child: a group of its own
        # lets us stop both (terminating the wrapper alone left the servers running).
        start_new_session=True,
    )
    try:
        if not (wait_for_port(web, 30) and wait_for_port(grpc, 30)):
            print("screenshot_rrd: the rerun web viewer did not start", file=sys.stderr)
            return 1
        data = f"rerun+http://localhost:{grpc}/proxy"
        url = f"http://127.0.0.1:{web}/?url={urllib.parse.quote(data, safe='')}&renderer=webgl"
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=args.chromium,
                args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
            )
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            page.wait_for_timeout(int(args.wait * 1000))
            if args.tick is not None and args.tick != last:
                # The viewer opens at the recording's end, and neither its blueprint nor a URL
                # fragment sets the time cursor of a streamed file: click the time panel where
                # the tick is, as a person would. The panel's ruler runs from tick 0 at 12.6 %
                # of the window's width to the last tick at 98.1 % (Rerun 0.36's layout), so the
                # cursor lands within a tick or two of the one asked for.
                # The viewer plays on from a click: pause it (Space), then click again.
                x0, x1 = 0.1257 * width, 0.9808 * width
                at = (x0 + (x1 - x0) * args.tick / last, 0.93 * height)
                page.mouse.click(*at)
                page.keyboard.press("Space")
                page.wait_for_timeout(1000)
                page.mouse.click(*at)
                page.wait_for_timeout(3000)
            page.screenshot(path=args.out)
            browser.close()
        print(f"screenshot_rrd: wrote {args.out} ({url})")
        return 0
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)


if __name__ == "__main__":
    sys.exit(main())
