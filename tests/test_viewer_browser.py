"""The web viewer in Debian's headless Chromium, driven by Playwright: the printed address
opens the recording (not Rerun's welcome page), and every tab shows data when opened.

A screenshot of each tab is kept under a temporary folder (its path is printed) as a CI
artefact. Needs ``/usr/bin/chromium`` (``apt-get install chromium``) and the ``playwright``
package; no browser is downloaded.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import require

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1400, "height": 900}
TABS = ["experiments", "model vs measurement", "estimates", "step response", "session"]

pytestmark = pytest.mark.slow


def _palette() -> np.ndarray:
    from motorid.colors import ESTIMATOR_COLORS, EXPERIMENT_CYCLE, rgb

    names = [c for c in ESTIMATOR_COLORS.values() if c not in ("#000000", "#a0a0a0", "#7f7f7f")]
    return np.array([rgb(c) for c in [*names, *EXPERIMENT_CYCLE]], dtype=float)


def _series_pixels(png: bytes) -> int:
    """Pixels of the views' area in one of motorid's series colours."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)
    area = img[60:740:2, 205:1095:2]  # the views (every other pixel), above the time panel
    d = np.min(np.linalg.norm(area[:, :, None, :] - _palette()[None, None], axis=-1), axis=-1)
    return int(np.count_nonzero(d < 30))


def _tab_centres(png: bytes) -> list[int]:
    """x of each tab label in the tab bar (runs of dark pixels split by wide gaps)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    band = img[42:58, 205:1095]
    ink = (band.max(axis=0) - band.min(axis=0)) > 60
    groups, start, gap = [], None, 0
    for x, on in enumerate(ink):
        if on:
            start = x if start is None else start
            gap, end = 0, x
        elif start is not None:
            gap += 1
            if gap > 14:
                groups.append((start, end))
                start = None
    if start is not None:
        groups.append((start, end))
    return [205 + (a + b) // 2 for a, b in groups if b - a > 20]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("browser")
    r = subprocess.run([sys.executable, "-m", "motorid", "run", "--sim", "--experiments", "12",
                        "--no-plots", "--quiet", "--out", str(out)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return next(out.iterdir())


def test_the_printed_address_opens_the_recording_and_every_tab_shows_data(session, capsys):
    require(os.access(CHROMIUM, os.X_OK), f"{CHROMIUM} missing (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        require(False, "playwright missing (pip install -e '.[test]')")
    shots = Path(tempfile.mkdtemp(prefix="motorid-viewer-"))
    with capsys.disabled():
        print(f"\nviewer screenshots: {shots}")
    view = subprocess.Popen([sys.executable, "-m", "motorid", "view", "--web", str(session)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            start_new_session=True)
    try:
        line = view.stdout.readline()
        assert line.startswith("web viewer: "), line
        url = line.split(": ", 1)[1].strip()
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                str(shots / "profile"), executable_path=CHROMIUM, headless=True, args=FLAGS,
                viewport=VIEWPORT)
            try:
                page = ctx.new_page()
                page.goto(url)
                deadline = time.monotonic() + 90
                png = page.screenshot()
                while _series_pixels(png) < 100 or len(_tab_centres(png)) != len(TABS):
                    assert time.monotonic() < deadline, "the recording did not load"
                    page.wait_for_timeout(500)
                    png = page.screenshot()
                (shots / "loaded.png").write_bytes(png)
                centres = _tab_centres(png)
                seen = []
                for name, x in zip(TABS, centres, strict=True):
                    page.mouse.click(x, 50)
                    deadline = time.monotonic() + 30
                    while True:
                        page.wait_for_timeout(400)
                        png = page.screenshot()
                        if _series_pixels(png) >= 50 and png not in seen[-1:]:
                            break
                        assert time.monotonic() < deadline, f"tab {name!r} shows no data"
                    seen.append(png)
                    (shots / f"tab-{TABS.index(name) + 1}-{name.replace(' ', '-')}.png"
                     ).write_bytes(png)
            finally:
                ctx.close()
    finally:
        os.killpg(view.pid, signal.SIGTERM)
        view.wait(timeout=20)
        view.stdout.close()
    assert len({bytes(p) for p in seen}) == len(TABS)  # five different pictures
