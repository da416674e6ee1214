"""``fovden view`` in a real browser: Debian's headless Chromium driven by Selenium.

The page is opened paused; the pointer is put on a fixed region, one pass of the (6-frame) loop is
single-stepped, then the pointer is moved away and the next pass stepped. On the server's float
frames (``--dump-frames``) the region's error against the reference is lower in the pass whose
gaze was on it; switching the method changes the frame on the canvas; the recorded trace (the
page's download and ``--record``) replays through ``fovden denoise --gaze-file`` to the same
float frames. ``make test`` installs ``chromium`` and ``chromium-driver`` (apt-get) when missing;
without them this test skips. ``FOVDEN_SCREENSHOT=PATH`` also saves the page's screenshot there
(``docs/img/viewer.png`` was made so).
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette", reason="fovden view needs the 'view' extra (pip install -e '.[view]')")
pytest.importorskip("selenium", reason="selenium is not installed (the 'test' extra)")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="Debian's chromium and chromium-driver are not installed "
                                       "(make test installs them with apt-get as root)")

from test_view_server import ViewerProcess, assert_replays, read_rgb  # noqa: E402

W, H, FRAMES = 128, 72, 6
#: The fixed region (x0, x1, y0, y1): the left edge of the synthetic scene's moving square, where
#: the illumination has detail that the coarse layers blur.
REGION = (40, 56, 28, 44)
ON, AWAY = (48.0, 36.0), (112.0, 36.0)   # the pointer on the region, and 64 px away (beyond layer 3)


@pytest.fixture
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1100,760", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    try:
        driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    except Exception as exc:   # a driver that does not match the browser, no display libraries, ...
        pytest.skip(f"headless chromium did not start: {str(exc).splitlines()[0]}")
    driver.set_script_timeout(30)
    yield driver
    driver.quit()


def region_error(radiance: np.ndarray, reference: np.ndarray) -> float:
    """relMSE over :data:`REGION` of (3, H, W) linear radiance."""
    x0, x1, y0, y1 = REGION
    a, r = radiance[:, y0:y1, x0:x1], reference[:, y0:y1, x0:x1]
    return float(((a - r) ** 2 / (r ** 2 + 1e-2)).mean())


def test_browser_pointer_is_the_gaze(make_sequence, tmp_path, browser):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from fovden.sequence import open_sequence

    seq_dir = make_sequence(name="view", width=W, height=H, frames=FRAMES)
    rec, dump, cache = tmp_path / "rec.csv", tmp_path / "dump", tmp_path / "cache"
    server = ViewerProcess(seq_dir, "--record", str(rec), "--dump-frames", str(dump), "--cache-dir", str(cache))
    d = browser
    try:
        d.get(server.url + "?paused=1")
        js = d.execute_script
        wait = WebDriverWait(d, 60)
        wait.until(lambda _: js("return window.fovden.hello !== null"))
        box = d.find_element(By.ID, "frame-box")

        def point(xy):   # the pointer at frame pixel xy (offsets are from the element's centre)
            size = box.size
            ActionChains(d, duration=0).move_to_element_with_offset(
                box, int(round((xy[0] / W - 0.5) * size["width"])), int(round((xy[1] / H - 0.5) * size["height"]))).perform()

        def shown():
            return js("return window.fovden.meta ? window.fovden.meta.seq : 0")

        def key(k):
            n = shown()
            ActionChains(d).send_keys(k).perform()
            wait.until(lambda _: shown() > n)
            return js("return window.fovden.meta")

        def canvas() -> np.ndarray:
            from PIL import Image
            import base64

            url = js("return document.getElementById('frame').toDataURL('image/png')")
            return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"), np.float32)

        point(ON)
        metas = [key(".") for _ in range(3)]                       # pass 0, frames 0-2: gaze on the region
        assert [(m["pass"], m["frame"]) for m in metas] == [(0, 0), (0, 1), (0, 2)]
        assert all(abs(m["gaze"][0] - ON[0]) < 1.5 and abs(m["gaze"][1] - ON[1]) < 1.5 for m in metas), metas
        foveated = canvas()
        m = key("1")                                               # the method switch: noisy input
        assert m["views"] == ["noisy"] and m["rerender"] and m["frame"] == 2
        noisy = canvas()
        assert np.abs(noisy - foveated).mean() > 5.0               # 8-bit levels: a different picture
        assert key("5")["views"] == ["oidn"]                       # OIDN, computed on first use ...
        assert (cache / "oidn").is_dir() and not list(seq_dir.glob("**/oidn*"))   # ... cached outside the input
        assert key("4")["views"] == ["reference"]
        key("2")
        assert np.abs(canvas() - foveated).mean() < 0.5           # back to the same foveated frame
        m = key("x")                                               # split view: foveated | reference
        assert m["views"] == ["foveated", "reference"]
        d.find_element(By.ID, "layers").click()                   # the layer map overlay
        js("document.activeElement.blur()")                       # keys to the page, not the checkbox
        point(ON)
        d.save_screenshot(str(tmp_path / "viewer.png"))
        if os.environ.get("FOVDEN_SCREENSHOT"):
            shutil.copy(tmp_path / "viewer.png", os.environ["FOVDEN_SCREENSHOT"])
        key("x")
        metas = [key(".") for _ in range(3)]                       # pass 0, frames 3-5
        point(AWAY)
        metas += [key(".") for _ in range(FRAMES)]                 # pass 1: the pointer away
        assert [(m["pass"], m["frame"]) for m in metas] == [(0, k) for k in range(3, 6)] + [(1, k) for k in range(6)]
        assert all(abs(m["gaze"][0] - AWAY[0]) < 1.5 for m in metas[3:]), metas
        ActionChains(d).send_keys(" ").perform()                  # play: latency from pointer moves
        for xy in [(30.0, 20.0), (90.0, 50.0), (60.0, 30.0)]:
            n = shown()
            point(xy)
            wait.until(lambda _: shown() > n + 2)
        wait.until(lambda _: js("return window.fovden.latencies.length") > 0)
        lat = js("return window.fovden.latencies")
        assert all(0 < v < 10_000 for v in lat), lat
        assert "gaze→display" in d.find_element(By.ID, "st-lat").text
        ActionChains(d).send_keys(" ").perform()
        download = js("return fetch(document.getElementById('download').href).then(r => r.text())")
    finally:
        rc = server.interrupt()
    assert rc == 0 and "Traceback" not in server.output, server.output
    assert download.splitlines()[0] == "pass,frame,x,y" and rec.read_text().startswith(download)

    # sharper where the pointer is: the server's float frames against the reference
    seq = open_sequence(seq_dir)
    on = [region_error(read_rgb(dump / "s1" / "pass0" / "foveated" / f"frame_{k:04d}.exr"),
                       seq.read_frame(k).reference[0].numpy()) for k in range(1, FRAMES)]
    away = [region_error(read_rgb(dump / "s1" / "pass1" / "foveated" / f"frame_{k:04d}.exr"),
                         seq.read_frame(k).reference[0].numpy()) for k in range(1, FRAMES)]
    assert np.mean(on) < 0.7 * np.mean(away), (on, away)
    # the recorded trace replays to the same foveated frames
    (tmp_path / "download.csv").write_text(download)
    assert_replays(seq_dir, tmp_path / "download.csv", dump / "s1", [0, 1], tmp_path)
