"""The dashboard in Rerun's web viewer, opened in headless Chromium: the blueprint shows."""
import time

from kfbank import Turbofan
from kfbank._pipeline import Pipeline
from kfbank._samples import decode_sample
from services.dashboard import Dashboard
from services.recording import iter_messages

from conftest import ROOT
import os
import signal
import subprocess
import sys
from pathlib import Path

from nodeutil import free_port
from webshot import Chromium, coloured_cells, image_stats


def test_web_viewer_shows_the_dashboard(tmp_path):
    engine = Turbofan()
    outputs = tuple(c.name for c in engine.outputs)
    pipe = Pipeline(engine, engine.default_hypotheses())
    rrd = tmp_path / "dash.rrd"
    dash = Dashboard.from_spec(f"save:{rrd}", pipe.bank.names, outputs, footer=True)
    n = 0
    for _t, _l, _p, raw in iter_messages(ROOT / "recordings" / "sensor-bias.mcap", ["/samples"]):
        s = decode_sample(raw, stand=None, inputs=("Wf",), outputs=outputs)
        if s.t < 90.0:
            continue
        if s.t > 104.0:
            break
        dash.log(s, pipe.process(s))
        n += 1
    dash.close()
    assert n > 900 and rrd.stat().st_size > 10_000

    web, grpc, cdp = free_port(), free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    viewer = subprocess.Popen([str(rerun), str(rrd), "--web-viewer", "--bind", "127.0.0.1",
                               "--web-viewer-port", str(web), "--port", str(grpc), "--renderer", "webgl"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    browser = Chromium(cdp)
    try:
        browser.connect()
        browser.call("Page.enable")
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        browser.call("Page.navigate", url=url)
        deadline = time.monotonic() + 120
        first = None
        while True:
            time.sleep(2.0)
            png = browser.screenshot()
            colors, dominant = image_stats(png)
            cells = coloured_cells(png)
            first = first or (colors, cells)
            # the viewer's welcome/loading page: about 1000 colours, colour in 1-2 cells;
            # the dashboard: tens of thousands of colours, plots in most of the grid
            if colors > 10_000 and cells >= 9:
                break
            if time.monotonic() > deadline:
                (ROOT / "out").mkdir(exist_ok=True)
                (ROOT / "out" / "webviewer-blank.png").write_bytes(png)
                raise AssertionError(f"the web viewer never showed the dashboard: {colors} colours, "
                                     f"{cells}/12 cells with plots (first screenshot: {first})")
        assert first != (colors, cells)
        (tmp_path / "webviewer.png").write_bytes(png)
        (ROOT / "out").mkdir(exist_ok=True)
        (ROOT / "out" / "webviewer.png").write_bytes(png)
    finally:
        browser.close()
        # `rerun` is a launcher with the viewer binary as its child: stop the whole group
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(viewer.pid, sig)
            except ProcessLookupError:
                break
            try:
                viewer.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        assert not _group_alive(viewer.pid), "the rerun viewer outlived the test"


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    # zombies of the group count as gone once reaped; give the kernel a moment
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        time.sleep(0.1)
    return True


def test_node_serve_mode_hosts_the_web_viewer_on_loopback(tmp_path):
    import urllib.request

    from nodeutil import node

    web = free_port()
    with node(tmp_path, "--rerun", f"serve:{web}", stand="wv-1") as (proc, ep, rec):
        # printed before the node's ready line, which the fixture waited for
        line = next(ln for ln in proc.all if "rerun: web viewer at" in ln)
        url = line.split("web viewer at", 1)[1].strip()
        assert url.startswith(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert b"Rerun" in r.read()
        assert proc.stop() == 0
    # the viewer the node started is gone with it
    import socket

    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", web)) != 0
