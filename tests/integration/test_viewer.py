"""The node's viewer (gleam-node run --serve) against a real gleam-node process and real Chromium.

One synthetic node (camera facing the scene's lamp, the lamp switching off at ``lamp_off_s``) serves
its page; the stream test reads /ws and compares the float16 faces with the node's cubemap.npz at
the same map time; the browser test drives headless Chromium over the DevTools protocol (aiohttp's
WebSocket client; no Playwright), screenshots the page before and after the lamp goes off, checks
the mirror ball is drawn and changes, then restarts the node and checks the page reconnects.
Skips with a reason where there is no Chromium (.ci/run installs Debian's package when missing).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp")

ROOT = Path(__file__).resolve().parents[2]
LAMP_OFF_S = 20.0  # scene seconds after the node's camera opens (a loaded machine's start-up: ~10 s)
# The camera sits at the lamp's azimuth (215°, 12° up) so the lamp is in the measured part of the map.
CAMERA = f"synthetic:azimuth=215,elevation=20,lamp_off_s={LAMP_OFF_S:g},fps=10"
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Node:
    """A gleam-node process with --serve on a fixed loopback port (so a restart keeps the URL)."""

    def __init__(self, out: Path, port: int, log: Path) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.log = log
        with open(log, "ab") as err:
            self.popen = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "gleam_node.cli",
                    "run",
                    "--camera",
                    CAMERA,
                    "--node-id",
                    "viewer-test",
                    "--out",
                    str(out),
                    "--write-interval-s",
                    "0",
                    "--serve",
                    f"127.0.0.1:{port}",
                    "--no-quality",
                    "--seconds",
                    "120",
                ],
                stdout=subprocess.DEVNULL,
                stderr=err,
                cwd=ROOT,
                env=env,
            )

    def stop(self) -> int:
        if self.popen.poll() is None:
            self.popen.terminate()
        try:
            return self.popen.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            raise AssertionError("gleam-node did not stop within 15 s of SIGTERM") from None

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    port = _free_port()
    state = {
        "proc": Node(tmp / "out", port, tmp / "node.log"),
        "port": port,
        "url": f"http://127.0.0.1:{port}/",
        "out": tmp / "out",
        "tmp": tmp,
    }
    try:
        yield state
    finally:
        state["proc"].stop()  # the browser test may have restarted it


async def _maps(url: str, count: int, timeout_s: float) -> list[tuple[dict, bytes]]:
    """The next `count` (header, payload) pairs of /ws (retrying the connect while the node starts)."""
    deadline = time.monotonic() + timeout_s
    out: list[tuple[dict, bytes]] = []
    async with aiohttp.ClientSession() as http:
        while True:
            try:
                ws = await http.ws_connect(url.replace("http", "ws", 1) + "ws", max_msg_size=0)
                break
            except aiohttp.ClientError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"no /ws at {url} within {timeout_s} s") from None
                await asyncio.sleep(0.1)
        async with ws:
            hello = json.loads((await ws.receive(timeout=timeout_s)).data)
            assert hello["type"] == "hello" and hello["node_id"] == "viewer-test"
            header = None
            while len(out) < count:
                msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
                if msg.type == aiohttp.WSMsgType.TEXT:
                    header = json.loads(msg.data)
                    assert header["type"] == "map"
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    assert header is not None, "a binary message without its header"
                    out.append((header, msg.data))
                    header = None
                else:
                    raise AssertionError(f"unexpected message {msg.type}")
    return out


# --------------------------------------------------------------------------------- the browser


def _chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """Headless Chromium driven over the DevTools protocol (one page)."""

    def __init__(self, executable: str, width: int, height: int) -> None:
        self.profile = tempfile.mkdtemp(prefix="gleam-chromium-")
        self.stderr = open(Path(self.profile) / "stderr.log", "wb+")
        self.proc = subprocess.Popen(
            [
                executable,
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--no-default-browser-check",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--user-data-dir={self.profile}",
                f"--window-size={width},{height}",
                "--hide-scrollbars",
                "--remote-debugging-port=0",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=self.stderr,
        )
        self._id = 0
        self.width, self.height = width, height
        self.http = self.ws = None

    async def start(self, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        endpoint = None
        while endpoint is None:
            self.stderr.seek(0)
            m = re.search(rb"DevTools listening on (ws://\S+)", self.stderr.read())
            if m:
                endpoint = m.group(1).decode()
            elif self.proc.poll() is not None or time.monotonic() > deadline:
                self.stderr.seek(0)
                raise AssertionError(f"chromium did not start: {self.stderr.read()[-2000:]!r}")
            else:
                await asyncio.sleep(0.05)
        port = int(re.search(r":(\d+)/", endpoint).group(1))
        self.http = aiohttp.ClientSession()
        async with self.http.get(f"http://127.0.0.1:{port}/json/list") as resp:
            pages = [t for t in await resp.json() if t["type"] == "page"]
        self.ws = await self.http.ws_connect(pages[0]["webSocketDebuggerUrl"], max_msg_size=0)
        # The viewport exactly (--window-size counts the window's frame too), one device pixel per CSS px.
        await self.send(
            "Emulation.setDeviceMetricsOverride",
            width=self.width,
            height=self.height,
            deviceScaleFactor=1,
            mobile=False,
        )

    async def send(self, method: str, **params):
        self._id += 1
        my_id = self._id
        await self.ws.send_str(json.dumps({"id": my_id, "method": method, "params": params}))
        while True:
            msg = json.loads((await self.ws.receive(timeout=30)).data)
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                return msg["result"]

    async def evaluate(self, expression: str):
        res = await self.send("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in res:
            raise AssertionError(f"{expression}: {res['exceptionDetails']}")
        return res["result"].get("value")

    async def wait_js(self, expression: str, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while True:
            value = await self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what} ({expression})")
            await asyncio.sleep(0.1)

    async def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode((await self.send("Page.captureScreenshot", format="png"))["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            if self.ws is not None:
                await self.ws.close()
            if self.http is not None:
                await self.http.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.stderr.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def _disc(image: np.ndarray, circle: dict, scale: float = 0.85) -> np.ndarray:
    """The pixels (N, 3) float inside the circle (CSS px = screenshot px at device scale 1), shrunk by scale."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    inside = (xx + 0.5 - circle["x"]) ** 2 + (yy + 0.5 - circle["y"]) ** 2 <= (scale * circle["r"]) ** 2
    assert inside.sum() > 1000, f"mirror ball too small on screen: {circle}"
    return image[inside].astype(np.float64)


@pytest.mark.timeout(90)
def test_browser_draws_the_mirror_ball_and_sees_the_lamp_go_off(node):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium; .ci/run does it)")
    asyncio.run(_browser_session(exe, node))


async def _wait_http(url: str, timeout_s: float, node: dict) -> None:
    deadline = time.monotonic() + timeout_s
    async with aiohttp.ClientSession() as http:
        while True:
            try:
                async with http.get(url) as resp:
                    if resp.status == 200:
                        return
            except aiohttp.ClientError:
                pass
            if node["proc"].popen.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{url} not served within {timeout_s} s\n{node['proc'].tail()}")
            await asyncio.sleep(0.1)


async def _scene_time(b: Browser) -> float:
    return await b.evaluate("gleamViewer.header && gleamViewer.header.scene_time_s") or 0.0


async def _browser_session(exe: str, node: dict) -> None:
    b = Browser(exe, 1280, 720)
    try:
        await b.start()
        await _wait_http(node["url"] + "api/state", 30, node)
        await b.send("Page.enable")
        await b.send("Page.navigate", url=node["url"])
        await b.wait_js("window.gleamViewer && gleamViewer.updates >= 3", 40, "3 map updates")
        assert await _scene_time(b) < LAMP_OFF_S - 1.0, "the node was too slow: the lamp was off before the first look"
        circle = await b.evaluate("gleamViewer.mirrorRect()")
        shot_on = await b.screenshot()
        n = await b.evaluate("gleamViewer.updates")
        await b.wait_js(f"gleamViewer.updates >= {n + 2}", 10, "2 more maps")
        shot_on2 = await b.screenshot()
        # (a loaded machine's slow maps could put the steady reference after the lamp went off)
        assert await _scene_time(b) < LAMP_OFF_S, "the node was too slow: the lamp was off before the steady look"
        # Off, and the last lamp samples aged out (coverage-4 keeps 500 ms), plus two more maps.
        await b.wait_js(f"gleamViewer.header.scene_time_s > {LAMP_OFF_S + 1.0}", 30, "the lamp to go off")
        n = await b.evaluate("gleamViewer.updates")
        await b.wait_js(f"gleamViewer.updates >= {n + 2}", 10, "2 maps after the lamp went off")
        shot_off = await b.screenshot()
        # GLEAM_VIEWER_SHOTS=DIR keeps the two screenshots (pytest removes a passed test's tmp dir).
        save = Path(os.environ.get("GLEAM_VIEWER_SHOTS") or node["tmp"])
        save.mkdir(parents=True, exist_ok=True)
        from PIL import Image

        for name, img in (("on", shot_on), ("off", shot_off)):
            Image.fromarray(img).save(save / f"viewer-lamp-{name}.png")

        ball, ball2, ball_off = (_disc(s, circle) for s in (shot_on, shot_on2, shot_off))
        background = shot_on[int(circle["y"]) - 5 : int(circle["y"]) + 5, 5:15].reshape(-1, 3).astype(np.float64)
        # Drawn: a textured ball (a mirror shows the whole room), not a flat fill or the clear colour.
        assert ball.std(axis=0).mean() > 15, f"mirror ball looks blank: sd {ball.std(axis=0)}"
        assert np.abs(ball.mean(axis=0) - background.mean(axis=0)).max() > 3 or ball.std() > 25
        steady = np.abs(ball2 - ball).mean()
        change = np.abs(ball_off - ball).mean()
        hot = (np.abs(ball_off - ball).max(axis=1) > 60).sum()
        steady_hot = (np.abs(ball2 - ball).max(axis=1) > 60).sum()
        # The lamp is a small source and the map keeps it small (energy-preserving texel means), so
        # its reflection is a few hundred pixels of the disc: judge the pixels that change a lot.
        assert change > 3 * steady + 0.1, f"mirror ball: change at lamp-off {change:.2f} vs steady {steady:.2f}"
        assert hot > 20 and hot > 5 * steady_hot, (
            f"{hot} mirror-ball pixels changed by > 60 levels when the lamp went off, {steady_hot} when steady"
        )

        # The node restarts on the same port: the page reconnects and keeps updating.
        connects = await b.evaluate("gleamViewer.connects")
        assert node["proc"].stop() == 0
        await b.wait_js("document.getElementById('conn').className.includes('down')", 10, "the page to see the node go")
        node["proc"] = Node(node["out"], node["port"], node["tmp"] / "node2.log")
        await b.wait_js(f"gleamViewer.connects > {connects}", 40, "the page to reconnect")
        n = await b.evaluate("gleamViewer.updates")
        await b.wait_js(f"gleamViewer.updates >= {n + 2}", 15, "maps from the restarted node")
    finally:
        await b.close()


def test_ws_faces_equal_the_cubemap_file_at_the_same_map_time(node):
    from gleam_node.viewer.stream import faces_float16_bytes, faces_from_payload, unpack_mask

    maps = _maps_until_file_matches(node)
    header, payload, npz = maps
    r = header["face_size"]
    assert header["shape"] == [6, r, r, 3] and header["dtype"] == "float16" and len(payload) == header["byte_length"]
    faces = faces_from_payload(payload, r)
    np.testing.assert_allclose(faces, npz["faces"], rtol=2**-10, atol=1e-6)  # float16: 11 significant bits
    assert payload == faces_float16_bytes(npz["faces"])  # and bit-exact as the documented conversion
    assert np.array_equal(unpack_mask(header["coverage"]["mask"], r), npz["idw_mask"])
    meta = json.loads(str(npz["metadata"]))
    assert header["frame"] == meta["frame"] == "target"
    sh9 = json.loads((node["out"] / "sh9.json").read_text())
    assert len(header["sh9"]) == 9 and all(len(c) == 3 for c in header["sh9"])
    assert 0 < header["coverage"]["measured_fraction"] <= 1
    st = header["stats"]
    assert st["samples_in_map"] > 0 and st["update_interval_target_ms"] == 200
    assert sh9["order"] == header["sh9_order"]


def _maps_until_file_matches(node, timeout_s: float = 30.0):
    """(header, payload, npz) for a map whose time equals cubemap.npz's (the file is rewritten after
    every update here, so one of a few consecutive maps matches)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        maps = asyncio.run(_maps(node["url"], 4, timeout_s))
        by_time = {h["time_s"]: (h, p) for h, p in maps}
        for _ in range(20):
            try:
                with np.load(node["out"] / "cubemap.npz") as data:
                    npz = {k: data[k] for k in data.files}
            except (FileNotFoundError, OSError, ValueError):
                time.sleep(0.05)
                continue
            t = json.loads(str(npz["metadata"]))["time_s"]
            if t in by_time:
                return (*by_time[t], npz)
            if t > max(by_time):
                break
            time.sleep(0.05)
    raise AssertionError(f"no /ws map had the time of cubemap.npz within {timeout_s} s\n{node['proc'].tail()}")


# ------------------------------------------------------------------ the docs' three.js example

PROBE_PAGE = """<!doctype html><html><body><canvas id="c" width="64" height="64"></canvas>
<script type="module">
import * as THREE from "./three.module.min.js";
%(function)s
const buf = await (await fetch("faces.bin")).arrayBuffer();
const renderer = new THREE.WebGLRenderer({canvas: document.getElementById("c"), preserveDrawingBuffer: true});
renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
const scene = new THREE.Scene();
scene.background = toCubeTexture({face_size: %(r)d}, buf);
const cam = new THREE.PerspectiveCamera(10, 1, 0.1, 10);
const gl = renderer.getContext(), out = [];
for (const d of %(directions)s) {
  cam.up.set(0, Math.abs(d[1]) > 0.9 ? 0 : 1, Math.abs(d[1]) > 0.9 ? 1 : 0);
  cam.lookAt(d[0], d[1], d[2]);
  renderer.render(scene, cam);
  const px = new Uint8Array(4); gl.readPixels(32, 32, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
  out.push(Array.from(px.slice(0, 3)));
}
window.result = out;
</script></body></html>"""


@pytest.mark.timeout(60)
def test_readme_threejs_example_puts_every_direction_where_it_belongs():
    """docs/outputs.md's toCubeTexture, run in Chromium on a map whose colour is its direction
    (r, g, b) = max(d, 0) in the y-up frame: three.js's background, looked at along d, shows it."""
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium; .ci/run does it)")
    from aiohttp import web

    from gleam_node.mapping import cubemap
    from gleam_node.viewer.server import STATIC_DIR
    from gleam_node.viewer.stream import faces_float16_bytes

    page_text = (ROOT / "docs" / "outputs.md").read_text(encoding="utf-8")
    m = re.search(r"^function toCubeTexture\(.*?^}\n", page_text, re.S | re.M)
    assert m, "docs/outputs.md has no toCubeTexture example"
    r = 16
    d = cubemap.face_texel_directions(r)
    faces = np.maximum(d / np.linalg.norm(d, axis=-1, keepdims=True), 0.0).astype(np.float32)
    directions = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 0.5, -1], [-0.3, 1, 0.6]]
    page = PROBE_PAGE % {"function": m.group(0), "r": r, "directions": json.dumps(directions)}

    async def run():
        async def index(_):
            return web.Response(text=page, content_type="text/html")

        async def faces_bin(_):
            return web.Response(body=faces_float16_bytes(faces))

        async def three(_):
            return web.FileResponse(STATIC_DIR / "three.module.min.js")

        app = web.Application()
        app.router.add_get("/", index)
        app.router.add_get("/faces.bin", faces_bin)
        app.router.add_get("/three.module.min.js", three)
        runner = web.AppRunner(app, access_log=None)
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        port = runner.addresses[0][1]
        b = Browser(exe, 200, 200)
        try:
            await b.start()
            await b.send("Page.navigate", url=f"http://127.0.0.1:{port}/")
            return await b.wait_js("window.result", 30, "the probe page's pixels")
        finally:
            await b.close()
            await runner.cleanup()

    pixels = np.array(asyncio.run(run()), dtype=np.float64) / 255.0
    for direction, got in zip(directions, pixels):
        v = np.array(direction, dtype=np.float64)
        want = np.maximum(v / np.linalg.norm(v), 0.0)  # linear; the page writes linear values
        np.testing.assert_allclose(got, want, atol=0.05, err_msg=f"looking along {direction}")
