"""Render a saved recording to PNG with a headless Rerun viewer (how docs/screenshot.png is made).

    WGPU_BACKEND=vulkan python docs/screenshot.py RUN.rrd OUT.png [--at S] [--size 1600x900]

Needs a Vulkan driver (Debian: mesa-vulkan-drivers libvulkan1). Starts `rerun --headless` on a
free port in its own process group, opens the file, waits for the notifications to fade, saves
the screenshot, and kills the viewer's whole process group.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd")
    ap.add_argument("png")
    ap.add_argument("--size", default="1600x900", help="window size in points")
    ap.add_argument("--wait", type=float, default=6.0, help="seconds before the screenshot")
    ap.add_argument(
        "--at",
        type=float,
        default=None,
        help="put the time cursor at this sim_time (s), paused; default: the end",
    )
    a = ap.parse_args()
    from rerun.experimental import ViewerClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = Path(sys.executable).with_name("rerun")
    env = dict(os.environ, WGPU_BACKEND=os.environ.get("WGPU_BACKEND", "vulkan"))
    p = subprocess.Popen(
        [
            str(exe) if exe.exists() else "rerun",
            "--headless",
            "--port",
            str(port),
            "--window-size",
            a.size,
            "--hide-welcome-screen",
            str(Path(a.rrd).resolve()),
        ],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        client = None
        for _ in range(150):
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                break
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.2)
        if client is None:
            print("the headless viewer did not start", file=sys.stderr)
            return 1
        time.sleep(1.0)
        if a.at is None:
            client.set_time(play_state="following")
        else:
            client.set_time("sim_time", duration=a.at, play_state="paused")
        time.sleep(max(0.0, a.wait - 1.0))
        client.save_screenshot(str(Path(a.png).resolve()))
        print(f"wrote {a.png}")
        return 0
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(10)


if __name__ == "__main__":
    sys.exit(main())
