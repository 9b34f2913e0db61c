"""The node's recording: MCAP files in a directory, rotated by size or age, written by a
process of their own.

``RotatingRecorder`` (in the node) frames each message and hands it to a feeder thread
that writes the frames down a pipe; the recorder process (``python -m services.recorder``)
reads them and writes the files (``Rotator``: mcap's writer, zstd, the flush about once a
second and the rotation). Why a process: the mcap writer is pure Python, and in the node's
process it held the GIL about 70 us per sample at 1 kHz, in front of the zenoh callback
of the next sample (the node's latency tail, session 11: p99 0.5 to 0.6 ms without
recording, 0.7 to 4.8 ms with it in a thread). What stays in the node per message: its
JSON (orjson, 4 us for a /bank record), a 21-byte header, a queue put; the pipe write
releases the GIL.

Nothing is lost when the node dies: the recorder process reads the pipe to its end (the
kernel closes it with the node, whatever killed it) and finishes the file, index and
summary included. It ignores SIGINT and SIGTERM for that reason (a Ctrl-C reaches the
terminal's whole process group): the node's end is its signal.

Frames, node -> recorder (stdin): ``<BIqq`` (topic index in ``TOPICS``, payload length,
publish time ns, log time ns), then the payload; the first frame (topic ``CONFIG``) is a
JSON object {dir, stand, metadata, rotate_bytes, rotate_s}. Recorder -> node (stdout),
one line each: ``open PATH`` when a file is opened, ``error TEXT`` before it exits on an
error.
"""
from __future__ import annotations

import json
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from .recording import McapRecorder, RecordingError, _ns, encode_record

__all__ = ["CONFIG", "TOPICS", "RotatingRecorder", "Rotator"]

TOPICS = ("/samples", "/rejects", "/bank", "/detections")
CONFIG = 255
_HEAD = struct.Struct("<BIqq")
START_TIMEOUT_S = 60.0  # for the recorder process to open its first file
CLOSE_TIMEOUT_S = 120.0  # for it to write what is queued and finish the file


class RotatingRecorder:
    """The node's side: ``write`` frames a message and queues it (never blocks), a feeder
    thread writes the queue down the recorder process's pipe. ``files`` lists the files
    the process has opened, ``counts`` the messages handed to it per topic; ``close`` sends the
    end and waits for the process to finish the file. A recorder process that died is
    reported (``error``) and the node goes on without recording."""

    def __init__(self, directory: str | Path, stand: str, metadata: dict, *, rotate_mb: float,
                 rotate_s: float) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.files: list[Path] = []
        self.counts: dict[str, int] = {}
        self.error: str | None = None
        self._index = {t: i for i, t in enumerate(TOPICS)}
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._opened = threading.Event()
        self._closing = False
        self._proc = subprocess.Popen([sys.executable, "-m", "services.recorder"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, bufsize=0)  # its stderr: the node's
        self._reader = threading.Thread(target=self._read_replies, name="kfbank-recorder-replies", daemon=True)
        self._reader.start()
        cfg = json.dumps({"dir": str(self.dir), "stand": stand, "metadata": metadata,
                          "rotate_bytes": rotate_mb * 2**20, "rotate_s": rotate_s}).encode()
        self._send([_HEAD.pack(CONFIG, len(cfg), 0, 0) + cfg])
        if not self._opened.wait(START_TIMEOUT_S) or self.error is not None:
            self._stop_process()
            raise RecordingError(f"cannot record to {self.dir}: {self.error or 'the recorder process did not start'}")
        self._feeder = threading.Thread(target=self._feed, name="kfbank-recorder-feed", daemon=True)
        self._feeder.start()

    def write(self, topic: str, data, *, t: float, log_time_ns: int) -> None:
        data = encode_record(data)
        self._q.put(_HEAD.pack(self._index[topic], len(data), _ns(t), log_time_ns) + data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _send(self, frames) -> bool:
        if self.error is not None:
            return False
        buf = memoryview(b"".join(frames))
        try:
            while buf:  # (the pipe unbuffered, the GIL released while it writes; a signal can cut a write short)
                buf = buf[self._proc.stdin.write(buf):]
            return True
        except (BrokenPipeError, OSError) as exc:
            if self.error is None:
                self.error = f"the recorder process ended ({exc.__class__.__name__}); not recording"
                print(f"kfbank node: {self.error}", file=sys.stderr)
            return False

    def _feed(self) -> None:
        while True:
            frames = [self._q.get()]
            while True:  # what else is queued goes in the same write
                try:
                    frames.append(self._q.get_nowait())
                except queue.Empty:
                    break
            end = frames[-1] is None
            if end:
                frames.pop()
            if frames:
                self._send(frames)
            if end:
                return

    def _read_replies(self) -> None:
        for line in self._proc.stdout:
            kind, _, text = line.decode("utf-8", "replace").rstrip("\n").partition(" ")
            if kind == "open":
                self.files.append(Path(text))
                self._opened.set()
            elif kind == "error":
                self.error = text
                self._opened.set()
        if not self._opened.is_set():
            self.error = self.error or "the recorder process ended before it opened a file (its error is above)"
            self._opened.set()
        elif not self._closing and self.error is None:
            self.error = "the recorder process ended; not recording"
            print(f"kfbank node: {self.error}", file=sys.stderr)

    def _stop_process(self) -> None:
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout=10)
        self._reader.join(timeout=10)
        self._proc.stdout.close()

    def close(self) -> None:
        """Write what is queued, finish the file, wait for the recorder process."""
        if self._proc is None:
            return
        self._closing = True
        self._q.put(None)
        self._feeder.join(timeout=CLOSE_TIMEOUT_S)
        self._stop_process()
        if self._proc.returncode not in (0, None) and self.error is None:
            self.error = f"the recorder process exited with {self._proc.returncode}"
        self._proc = None


class Rotator:
    """The recorder process's files: ``write`` adds a message, ``tick`` flushes about once a
    second and rotates by size or age, ``close`` finishes the file. ``on_open(path)`` is
    told of each file opened."""

    def __init__(self, directory: str | Path, stand: str, metadata: dict, *, rotate_bytes: float,
                 rotate_s: float, on_open) -> None:
        self.dir = Path(directory)
        self.stand, self.meta = stand, metadata
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        self.on_open = on_open
        self.files: list[Path] = []
        self._rec = None
        self._open()

    def _open(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        path = self.dir / f"{self.stand}-{stamp}-{len(self.files):03d}.mcap"
        self._rec = McapRecorder(path)
        self._rec.metadata("kfbank", self.meta)
        self.files.append(path)
        self._opened = self._flushed = time.monotonic()
        self.on_open(path)

    def write(self, topic: str, data: bytes, publish_ns: int, log_ns: int) -> None:
        self._rec.write_raw(topic, data, log_time_ns=log_ns, publish_time_ns=publish_ns)

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._flushed >= 1.0:
            self._rec.flush()
            self._flushed = now
            if now - self._opened >= self.rotate_s or self.files[-1].stat().st_size >= self.rotate_bytes:
                self._rec.close()
                self._open()

    def close(self) -> None:
        if self._rec is not None:
            self._rec.close()
            self._rec = None


def _read_exact(fh, n: int) -> bytes | None:
    parts, got = [], 0
    while got < n:
        b = fh.read(n - got)
        if not b:
            return None  # the end (a frame cut short is dropped: the node died writing it)
        parts.append(b)
        got += len(b)
    return b"".join(parts) if len(parts) > 1 else parts[0]


def _frames(fh, q: queue.SimpleQueue) -> None:
    try:
        while True:
            head = _read_exact(fh, _HEAD.size)
            if head is None:
                break
            topic, n, pub, log = _HEAD.unpack(head)
            data = _read_exact(fh, n)
            if data is None:
                break
            q.put((topic, data, pub, log))
    finally:
        q.put(None)


def main() -> int:
    """The recorder process: frames from stdin to MCAP files until stdin ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    out = sys.stdout

    def reply(kind: str, text: str) -> None:
        out.write(f"{kind} {text}\n")
        out.flush()

    q: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_frames, args=(sys.stdin.buffer, q), daemon=True).start()
    first = q.get()
    if first is None or first[0] != CONFIG:
        reply("error", "no configuration frame")
        return 2
    cfg = json.loads(first[1])
    try:
        rot = Rotator(cfg["dir"], cfg["stand"], cfg["metadata"], rotate_bytes=cfg["rotate_bytes"],
                      rotate_s=cfg["rotate_s"], on_open=lambda p: reply("open", str(p)))
    except Exception as exc:  # noqa: BLE001 (told to the node, which raises it)
        reply("error", str(exc))
        return 1
    try:
        while True:
            try:
                item = q.get(timeout=0.2)
            except queue.Empty:
                rot.tick()
                continue
            if item is None:
                break
            topic, data, pub, log = item
            rot.write(TOPICS[topic], data, pub, log)
            rot.tick()
    finally:
        rot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
