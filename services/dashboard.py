"""The Rerun dashboard: a sink like the others.

Sensors (one plot per channel), the normalized innovations of the filter in force, the
log-posteriors and CUSUM statistics of every hypothesis, the model in force and the
detections as a text log. The blueprint is code (below). Live logging is decimated to
``rate_hz`` of stand time; the gRPC server binds 127.0.0.1 with a memory limit. A ``save:``
file rotates like the MCAP recording, by size or age: ``live.rrd``, then ``live-001.rrd``,
... All of them are one recording, which the viewer, given several, shows as one. Each
file starts with the series names and the model in force; the blueprint (the layout) is
in the first file only (see `RrdFiles.open`): a later file opened alone shows the
viewer's own layout.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from kfbank import ConfigError

from ._rotation import rotation_due

__all__ = ["Dashboard", "RrdFiles", "blueprint"]

SERVER_MEMORY_LIMIT = "512MiB"


def blueprint(outputs) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*[rrb.TimeSeriesView(origin=f"/sensors/{o}", name=o) for o in outputs], name="sensors"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/innovations", name="normalized innovations (model in force)"),
                rrb.TimeSeriesView(origin="/log_posterior", name="log posterior per hypothesis"),
                rrb.TimeSeriesView(origin="/cusum", name="CUSUM statistic per hypothesis"),
                rrb.TextLogView(origin="/events", name="model in force and detections"),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


class RrdFiles:
    """The ``.rrd`` files of a ``save:PATH`` dashboard: PATH first, then ``STEM-001.rrd``, ...
    beside it, a new one when the open one reaches ``rotate_mb`` or ``rotate_s`` seconds of
    wall time (``None``: never)."""

    def __init__(self, path: str | Path, blueprint: rrb.Blueprint, *, footer: bool,
                 rotate_mb: float | None = None, rotate_s: float | None = None) -> None:
        self.path = Path(path)
        self.blueprint, self.footer = blueprint, footer
        self.rotate_bytes = None if rotate_mb is None else rotate_mb * 2**20
        self.rotate_s = rotate_s
        self.files: list[Path] = []

    def open(self, rec: rr.RecordingStream) -> None:
        n = len(self.files)
        path = self.path if n == 0 else self.path.with_name(f"{self.path.stem}-{n:03d}{self.path.suffix}")
        if n:
            rec.flush()  # what the old file's sink holds goes to the old file
        path.parent.mkdir(parents=True, exist_ok=True)
        # the blueprint in the first file only: each save with one leaves a blueprint stream
        # in the SDK (rerun-sdk 0.41: about 2 MiB a rotation, measured), and the viewer applies
        # an application's blueprint to all of its recordings
        rec.save(path, default_blueprint=self.blueprint if n == 0 else None, write_footer=self.footer)
        self.files.append(path)
        self._opened = time.monotonic()

    def due(self) -> bool:
        return rotation_due(self.files[-1], self._opened, rotate_bytes=self.rotate_bytes, rotate_s=self.rotate_s)


class Dashboard:
    def __init__(self, rec: rr.RecordingStream, names, outputs, *, rate_hz: float = 10.0,
                 files: RrdFiles | None = None) -> None:
        self.rec = rec
        self.names = list(names)
        self.outputs = list(outputs)
        self.period = 1.0 / rate_hz
        self.files = files
        self._next_t = -np.inf
        self._active = None
        self._viewer = None
        self.url = None
        self._log_static()

    def _log_static(self) -> None:
        rec = self.rec
        rec.log("/innovations", rr.SeriesLines(names=self.outputs), static=True)
        rec.log("/log_posterior", rr.SeriesLines(names=self.names), static=True)
        rec.log("/cusum", rr.SeriesLines(names=self.names), static=True)

    @classmethod
    def from_spec(cls, spec: str, names, outputs, *, out=print, application: str = "kfbank",
                  footer: bool = False, rotate_mb: float | None = None,
                  rotate_s: float | None = None) -> "Dashboard":
        """``save:PATH`` (footerless by default: flat memory on a long-running node; rotated
        at ``rotate_mb`` or ``rotate_s``, see `RrdFiles`), ``connect:URL``, ``serve`` or
        ``serve:PORT`` (a web viewer on 127.0.0.1:PORT, default 9090, and its gRPC proxy on a
        free port; the URL is printed)."""
        rec = rr.RecordingStream(application)
        bp = blueprint(outputs)
        if spec.startswith("save:"):
            files = RrdFiles(spec[5:], bp, footer=footer, rotate_mb=rotate_mb, rotate_s=rotate_s)
            files.open(rec)
            return cls(rec, names, outputs, files=files)
        elif spec.startswith("connect:"):
            rec.connect_grpc(spec[8:], default_blueprint=bp)
        elif spec == "serve" or spec.startswith("serve:"):
            # the rerun CLI hosts the gRPC proxy and the web viewer, both on 127.0.0.1 (the SDK's
            # own serve helpers bind every interface); the node streams to it
            web = int(spec[6:]) if spec.startswith("serve:") else 9090
            grpc = _free_port()
            viewer = subprocess.Popen(
                [str(Path(sys.executable).with_name("rerun")), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                 "--web-viewer-port", str(web), "--server-memory-limit", SERVER_MEMORY_LIMIT],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            proxy = f"rerun+http://127.0.0.1:{grpc}/proxy"
            _wait_port(grpc, viewer)
            rec.connect_grpc(proxy, default_blueprint=bp)
            url = f"http://127.0.0.1:{web}/?url={quote(proxy, safe='')}"
            out(f"rerun: web viewer at {url}")
            dash = cls(rec, names, outputs)
            dash._viewer = viewer
            dash.url = url
            return dash
        else:
            raise ConfigError(f"rerun must be off, save:PATH, serve or connect:URL, got {spec!r}")
        return cls(rec, names, outputs)

    def log(self, sample, res) -> None:
        rec = self.rec
        r = res.record
        if sample.t >= self._next_t and self.files is not None and self.files.due():
            self.files.open(rec)
            self._log_static()
            self._active = None  # the new file says which model is in force
        if res.detection is not None:
            d = res.detection
            rec.set_time("stand_time", duration=sample.t)
            rec.log("/events", rr.TextLog(f"DETECTION {d.from_} -> {d.to} (onset {d.t_onset:.3f} s, "
                                          f"llr {d.llr:.1f} nats)", level="WARN"))
        active = (r["active"], r["unexplained"])
        if active != self._active:
            self._active = active
            rec.set_time("stand_time", duration=sample.t)
            rec.log("/events", rr.TextLog(
                "no hypothesis explains the data (run kfbank msd on the recording)" if r["unexplained"]
                else f"in force: {r['active']}", level="WARN" if r["unexplained"] else "INFO"))
        if sample.t < self._next_t:
            return
        self._next_t = sample.t + self.period
        rec.set_time("stand_time", duration=sample.t)
        for o in self.outputs:
            v = sample.y.get(o)
            if v is not None:
                rec.log(f"/sensors/{o}", rr.Scalars(float(v)))
        if r["nis"] is not None and res.z is not None:
            rec.log("/innovations", rr.Scalars(np.nan_to_num(res.z, nan=0.0)))
        rec.log("/log_posterior", rr.Scalars(np.asarray(r["log_post"], float)))
        rec.log("/cusum", rr.Scalars(np.asarray(r["cusum"], float)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self._viewer is not None:  # the viewer we started: its whole process group
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self._viewer.pid, sig)
                    self._viewer.wait(timeout=10)
                    break
                except ProcessLookupError:
                    break
                except subprocess.TimeoutExpired:
                    continue
            self._viewer = None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ConfigError("the rerun web viewer exited at start")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise ConfigError(f"the rerun web viewer did not listen on 127.0.0.1:{port} within {timeout:.0f} s")
