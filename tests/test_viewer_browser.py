"""``ns-viewer`` on a run trained by ``ns-train mvsa-splatfacto``, looked at in a real browser.

Headless Chromium (Debian's ``chromium``; ``make test`` installs it when missing) is driven over
its DevTools protocol: it loads the viser page the viewer serves, connects, and its screenshots
must show a render — first the default output (rgb), then, picked in the "Output type" list as a
user does, the rendered Gaussian normals, whose pixels must decode to unit vectors. The MVSA prior
panel must show an image. WebGL runs on SwiftShader (no GPU).
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from ns_tiny_run import free_port, ns_command, tiny_run, tool_env

WINDOW = (1200, 800)
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-extensions", "--no-first-run", "--mute-audio")


def _wait(condition, timeout: float, what, poll: float = 0.25):
    """The first true value of ``condition()`` within ``timeout`` seconds; ``what`` (a string, or a
    function giving one) names what was awaited, and what was last seen, in the error."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if isinstance(value, np.ndarray) or value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what() if callable(what) else what}")


class Page:
    """The one tab of a headless Chromium, over the DevTools protocol (websockets, which viser needs)."""

    def __init__(self, profile: Path):
        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        if chromium is None:
            pytest.fail("chromium is not installed: `make test` installs it as root with apt "
                        "(or: apt-get install chromium)")
        self.process = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, "--remote-debugging-port=0", f"--user-data-dir={profile}",
             f"--window-size={WINDOW[0]},{WINDOW[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        _wait(lambda: port_file.is_file() and port_file.read_text().strip(), 60, "Chromium's DevTools port")
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        from websockets.sync.client import connect

        self.socket = connect([t for t in targets if t["type"] == "page"][0]["webSocketDebuggerUrl"], max_size=None)
        self.calls = 0

    def call(self, method: str, **params):
        self.calls += 1
        self.socket.send(json.dumps({"id": self.calls, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.calls:
                assert "error" not in message, message["error"]
                return message["result"]

    def js(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return result["result"].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def close(self) -> None:
        self.socket.close()
        self.process.terminate()
        self.process.wait(timeout=30)


# what a user reads and clicks: the label of viser's dropdown, its options
_OUTPUT_TYPE = "document.getElementById([...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'Output type').htmlFor)"


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    """(page, url) of ns-viewer serving the tiny run, loaded in Chromium."""
    run = tiny_run(tmp_path_factory)
    tmp = tmp_path_factory.mktemp("viewer")
    port = free_port()
    log = open(tmp / "ns-viewer.log", "w")
    server = subprocess.Popen([ns_command("ns-viewer"), "--load-config", str(run), "--viewer.websocket-port", str(port)],
                              stdout=log, stderr=subprocess.STDOUT, env=tool_env(tmp))
    page = None
    try:
        url = f"http://127.0.0.1:{port}"

        def serving():
            assert server.poll() is None, (tmp / "ns-viewer.log").read_text()[-3000:]
            try:
                return urllib.request.urlopen(url, timeout=2).status == 200
            except OSError:
                return False

        _wait(serving, 300, f"ns-viewer to serve {url}", poll=0.5)
        page = Page(tmp / "chromium")
        page.call("Page.navigate", url=url)
        yield page, tmp
    finally:
        if page is not None:
            page.close()
        server.terminate()
        server.wait(timeout=30)
        log.close()


def _viewport(page: Page, image: np.ndarray) -> np.ndarray:
    """The middle of the 3D view (left of the control panel, below the title bar)."""
    left, top, width, height = page.js(
        "(() => { const r = document.querySelector('canvas').getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; })()")
    panel_left = page.js("[...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'Output type')"
                         ".getBoundingClientRect().left")
    right = min(left + width, panel_left) - 20
    return image[int(top + 0.25 * height): int(top + 0.85 * height), int(left + 0.1 * width): int(right)]


def _normal_map_fraction(pixels: np.ndarray) -> float:
    """Fraction of RGB pixels that look like a normal map facing the camera: they decode, as
    (1 - n) / 2, to unit vectors whose z is not positive (blue >= 1/2; a dark grey decodes to a
    unit vector too, but one facing away)."""
    return float(np.mean(_facing_unit_normals(pixels)))


def _facing_unit_normals(pixels: np.ndarray) -> np.ndarray:
    n = 1.0 - 2.0 * pixels.astype(np.float64) / 255.0
    unit = np.abs(np.linalg.norm(n, axis=-1) - 1.0) < 0.12
    return unit & (n[..., 2] <= 0.1)


def _covered(pixels: np.ndarray) -> np.ndarray:
    """Pixels the Gaussians cover in a normals render (``normal_colours`` leaves the rest black)."""
    return pixels.astype(int).max(-1) > 24


def _rendered(page: Page) -> bool:
    """The viewer reports a render it sent (its stats say "Resolution: WxHpx")."""
    text = page.js("document.body ? document.body.innerText : ''") or ""
    return "Resolution:" in text and "Resolution: 0x0px" not in text


def _pick_output(page: Page, name: str) -> None:
    """Open the "Output type" list and click ``name`` in it."""
    page.js(f"{_OUTPUT_TYPE}.click()")
    options = _wait(lambda: page.js("[...document.querySelectorAll('[role=option]')].map(o => o.textContent)"), 30,
                    "the Output type list to open")
    assert {"rgb", "gaussian_normals", "surface_depth", "depth_normal_consistency"} <= set(options)
    assert page.js("(() => { const o = [...document.querySelectorAll('[role=option]')]"
                   f".find(o => o.textContent === {name!r}); o.click(); return true; }})()")
    _wait(lambda: page.js(f"{_OUTPUT_TYPE}.value") == name, 30, f"{name} to be selected")


def test_viewer_connects_and_shows_the_render_and_the_normals(viewer):
    from PIL import Image

    page, tmp = viewer
    _wait(lambda: "Connected" in (page.js("document.body ? document.body.innerText : ''") or ""), 120,
          "the page to connect to the viewer")
    _wait(lambda: _rendered(page) and page.js(f"{_OUTPUT_TYPE}.value") == "rgb", 180, "the first render (rgb)")

    def colour_view():
        crop = _viewport(page, page.screenshot())
        blank = np.abs(crop.astype(int) - crop.reshape(-1, 3)[0]).max(-1) <= 8  # the empty canvas is one colour
        return crop if blank.mean() < 0.5 and crop.std() > 8 else None

    rgb = _wait(colour_view, 120, "a non-blank rgb render in the screenshot")
    Image.fromarray(page.screenshot()).save(tmp / "viewer_rgb.png")
    assert _normal_map_fraction(rgb) < 0.3

    # how much of the view the Gaussians cover depends on the viewer's start camera and on the few
    # training steps (it differs between CPU families): judge the covered pixels, of which there must
    # be a good part of the view, and keep what was seen for the error
    seen = {"covered": 0.0, "unit": 0.0}

    def normals_view():
        crop = _viewport(page, page.screenshot())
        covered = _covered(crop)
        seen["covered"] = float(covered.mean())
        seen["unit"] = float(_facing_unit_normals(crop)[covered].mean()) if covered.any() else 0.0
        seen["crop"] = crop
        return crop if seen["covered"] > 0.2 and seen["unit"] > 0.8 else None

    def normals_missing() -> str:
        if "crop" in seen:
            Image.fromarray(seen["crop"]).save(tmp / "viewer_normals_last.png")
        changed = float(np.abs(seen["crop"].astype(float) - rgb.astype(float)).mean()) if "crop" in seen else 0.0
        log = (tmp / "ns-viewer.log").read_text()[-2000:]
        return (f"the normals render: last seen {seen['covered']:.0%} of the view covered, {seen['unit']:.0%} of it "
                f"decoding to unit normals facing the camera (need > 20 % and > 80 %), {changed:.1f} grey levels "
                f"from the rgb view, 'Output type' showing {page.js(f'{_OUTPUT_TYPE}.value')!r} (screenshot "
                f"{tmp / 'viewer_normals_last.png'}); ns-viewer's log ends:\n{log}")

    # pick the normals as a user does: open the "Output type" list, click the option; a user whose
    # pick shows nothing for a while picks again (once)
    for attempt, patience in enumerate((120, 150)):
        _pick_output(page, "rgb" if attempt else "gaussian_normals")
        if attempt:
            _pick_output(page, "gaussian_normals")
        try:
            normals = _wait(normals_view, patience, normals_missing)
            break
        except AssertionError as missed:
            if attempt:
                raise
            print(f"picking the normals again: {missed}")  # shown with a later failure
    Image.fromarray(page.screenshot()).save(tmp / "viewer_normals.png")
    assert normals.std() > 8 and np.abs(normals.astype(float) - rgb.astype(float)).mean() > 20

    # the MVSA prior panel shows training view 0's maps
    size = page.js("(() => { const i = [...document.images].find(i => i.alt.startsWith('MVSA prior')); "
                   "return i ? [i.naturalWidth, i.naturalHeight] : null; })()")
    assert size and size[0] > 0 and size[1] > 0
