"""A headless Rerun viewer renders a real twin recording to PNG, and the image shows the run.

Needs a Vulkan driver for the viewer's renderer: on Debian/Ubuntu
`apt-get install -y mesa-vulkan-drivers libvulkan1` (software rendering, no GPU, no display).
Skips, saying why, only where the viewer cannot start.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import teleop

PIL = pytest.importorskip("PIL.Image")

MASTER_BLUE = (31, 119, 180)  # shared/blueprint.py COLOR
SLAVE_ORANGE = (230, 110, 20)


def rerun_exe() -> str | None:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun")


def screenshot(rrd: Path, png: Path, timeout_s: float = 90.0) -> subprocess.CompletedProcess:
    """`rerun FILE --headless --screenshot-to PNG`, in its own process group, always killed."""
    env = dict(os.environ, WGPU_BACKEND="vulkan")
    p = subprocess.Popen(
        [
            rerun_exe(),
            str(rrd),
            "--port",
            "auto",
            "--headless",
            "--screenshot-to",
            str(png),
            "--window-size",
            "1280x720",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    try:
        out, _ = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        out = b"(timed out)"
    finally:
        try:  # the wrapper may leave the real viewer behind: kill the whole group
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(10)
    return subprocess.CompletedProcess(p.args, p.returncode, out.decode(errors="replace"), "")


def near(img: np.ndarray, rgb, tol: int = 40) -> int:
    return int(np.sum(np.all(np.abs(img[..., :3].astype(int) - np.array(rgb)) <= tol, axis=-1)))


def test_headless_viewer_renders_a_twin_run(tmp_path):
    if rerun_exe() is None:
        pytest.skip("no rerun executable next to the interpreter or on PATH")
    r = teleop(
        "sim",
        "paper-damping",
        "--set",
        "run.duration_s=2.0",
        "--out",
        str(tmp_path),
        "--save",
        str(tmp_path / "run.rrd"),
    )
    assert r.returncode == 0, r.stderr
    png = tmp_path / "shot.png"
    # `--screenshot-to` fires once the viewer is up, which on a loaded machine can be before it
    # has ingested the file (seen once in CI: a blank frame). Up to three tries, each a fresh
    # viewer; the asserts below judge the last one.
    for _attempt in range(3):
        png.unlink(missing_ok=True)
        res = screenshot(tmp_path / "run.rrd", png)
        if not png.is_file():
            break
        shot = np.asarray(PIL.open(png).convert("RGB"))
        n = shot.shape[0] * shot.shape[1]
        if near(shot, MASTER_BLUE) > 0.0025 * n and near(shot, SLAVE_ORANGE) > 0.0025 * n:
            break
    if not png.is_file():
        low = res.stdout.lower()
        if any(k in low for k in ("no graphics adapter", "failed to create", "vulkan", "adapter")):
            pytest.skip(
                "the headless viewer cannot start here (no Vulkan driver: "
                "apt-get install -y mesa-vulkan-drivers libvulkan1): "
                + res.stdout.strip().splitlines()[-1][:200]
            )
        pytest.fail(f"viewer exited {res.returncode} without a screenshot:\n{res.stdout[-2000:]}")
    img = np.asarray(PIL.open(png).convert("RGB"))
    assert img.shape[0] >= 720 and img.shape[1] >= 1280
    # not blank: many colours, and the background is far from covering everything
    flat = img.reshape(-1, 3)
    colours = np.unique(flat[::7], axis=0)
    assert len(colours) > 200, len(colours)
    _, counts = np.unique(flat[::7], axis=0, return_counts=True)
    assert counts.max() / counts.sum() < 0.9
    # and the data is drawn: master (blue) and slave (orange) series and arms cover > 0.25 % of
    # the image each (a screenshot of a recording without them: < 0.1 %, from warning icons)
    n_px = img.shape[0] * img.shape[1]
    assert near(img, MASTER_BLUE) > 0.0025 * n_px, near(img, MASTER_BLUE) / n_px
    assert near(img, SLAVE_ORANGE) > 0.0025 * n_px, near(img, SLAVE_ORANGE) / n_px
