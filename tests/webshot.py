"""Drive headless Chromium over the DevTools protocol: open a page, wait until it shows
more than a loading screen, take a screenshot."""
import base64
import os
import signal
import io
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np
import websocket
from PIL import Image

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1600,1000"]


def chromium_path() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise RuntimeError("headless Chromium is needed for the web viewer test: apt-get install chromium "
                           "(./dev test and .ci/run install it when run as root)")
    return path


def image_stats(png: bytes) -> tuple[int, float]:
    """(distinct colours, share of the most common colour) of a screenshot."""
    img = Image.open(io.BytesIO(png)).convert("RGB")
    colors = img.getcolors(maxcolors=1 << 24)
    total = img.width * img.height
    return len(colors), max(c for c, _ in colors) / total


def coloured_cells(png: bytes, rows: int = 4, cols: int = 3, min_share: float = 0.002) -> int:
    """How many cells of a rows x cols grid over the screenshot hold plotted colour
    (saturated, not dark pixels): a page of plots fills most cells, a welcome or loading
    page one or two."""
    hsv = np.asarray(Image.open(io.BytesIO(png)).convert("HSV"))
    coloured = (hsv[:, :, 1] > 110) & (hsv[:, :, 2] > 80)
    h, w = coloured.shape
    n = 0
    for r in range(rows):
        for c in range(cols):
            cell = coloured[r * h // rows:(r + 1) * h // rows, c * w // cols:(c + 1) * w // cols]
            n += cell.mean() >= min_share
    return n


class Chromium:
    def __init__(self, port: int):
        self.profile = tempfile.mkdtemp(prefix="kfbank-chromium-")
        # Chromium 111 and later refuse a DevTools websocket whose origin they were not
        # told of; websocket-client sends the endpoint's own
        self.p = subprocess.Popen([chromium_path(), *CHROMIUM_FLAGS, f"--remote-debugging-port={port}",
                                   f"--remote-allow-origins=http://127.0.0.1:{port}",
                                   f"--user-data-dir={self.profile}", "about:blank"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.port = port
        self.ws = None
        self._id = 0

    def connect(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=30)
                    return
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("Chromium's DevTools endpoint did not come up")
            time.sleep(0.2)

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        try:
            if self.ws is not None:
                self.ws.close()
        finally:
            for sig in (signal.SIGTERM, signal.SIGKILL):  # the browser and its child processes
                try:
                    os.killpg(self.p.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.p.wait(timeout=10)
                    break
                except subprocess.TimeoutExpired:
                    continue
            shutil.rmtree(self.profile, ignore_errors=True)
