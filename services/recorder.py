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
terminal's whole process group): the node's end is its signal. Nor when the recorder
process dies: the node starts another and sends it what the dead one had not flushed
(``RotatingRecorder``).

Frames, node -> recorder (stdin): ``<BIqq`` (topic index in ``TOPICS``, payload length,
publish time ns, log time ns), then the payload; the first frame (topic ``CONFIG``) is a
JSON object {dir, stand, metadata, rotate_bytes, rotate_s, first_index (of its file names)}. Recorder -> node (stdout),
one line each: ``open PATH`` when a file is opened, ``flushed N`` when the first N
frames after the configuration are in its files, ``error TEXT`` before it exits on an
error.
"""
from __future__ import annotations

import json
import math
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

from ._rotation import rotation_due
from .recording import McapRecorder, RecordingError, encode_record, time_ns_of

__all__ = ["CONFIG", "TOPICS", "RotatingRecorder", "Rotator"]

TOPICS = ("/samples", "/rejects", "/bank", "/detections")
CONFIG = 255
_HEAD = struct.Struct("<BIqq")
START_TIMEOUT_S = 60.0  # for the recorder process to open its first file
CLOSE_TIMEOUT_S = 120.0  # for it to write what is queued and finish the file
RESPAWN_S = 2.0  # at most one start of a recorder process in this time
MAX_PENDING = 200_000  # frames kept while no recorder process runs (about 100 s at 1 kHz)


class RotatingRecorder:
    """The node's side: ``write`` frames a message and queues it (never blocks), a feeder
    thread writes the queue down the recorder process's pipe. ``files`` lists the files
    the processes have opened; ``close`` sends the end and waits for the process to finish
    the file.

    A recorder process that dies is replaced (within about ``RESPAWN_S``, at most one start
    in that time; the new one starts a new file), and nothing is lost: the node keeps each
    frame until the process reports it flushed to its file (``flushed N``, about once a
    second) and sends the new process what the old one had not flushed. (A process killed
    between a flush and its report leaves that second in both files.) While no process
    runs, the frames wait, at most ``MAX_PENDING`` (beside the dead one's unflushed, until the
    next start); older ones are dropped and counted in ``lost``. ``error`` is the last
    failure while recording is down, else None; ``restarts`` counts the replacements;
    ``pending``, the frames kept."""

    def __init__(self, directory: str | Path, stand: str, metadata: dict, *, rotate_mb: float,
                 rotate_s: float) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.files: list[Path] = []
        self.error: str | None = None
        self.restarts = self.lost = 0
        self._index = {t: i for i, t in enumerate(TOPICS)}
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._cfg = {"dir": str(self.dir), "stand": stand, "metadata": metadata,
                     "rotate_bytes": rotate_mb * 2**20, "rotate_s": rotate_s}
        self._lock = threading.Lock()  # the frames kept and the count below (the replies' thread)
        self._unacked: deque = deque()  # sent to the current process, not reported flushed yet
        self._unsent: deque = deque()  # to send (while no process runs; and a dead one's unflushed)
        self._acked = 0  # frames the current process has reported flushed
        self._proc = self._reader = None
        self._closing = False
        self._spawned_at = -math.inf
        if not self._spawn():
            raise RecordingError(f"cannot record to {self.dir}: {self.error}")
        self._feeder = threading.Thread(target=self._feed, name="kfbank-recorder-feed", daemon=True)
        self._feeder.start()

    def write(self, topic: str, data, *, t: float, log_time_ns: int) -> None:
        data = encode_record(data)
        self._q.put(_HEAD.pack(self._index[topic], len(data), time_ns_of(t), log_time_ns) + data)

    @property
    def pending(self) -> int:
        """Messages handed over and not reported flushed yet (queued, sent, or waiting for a process)."""
        with self._lock:
            return self._q.qsize() + len(self._unacked) + len(self._unsent)

    def close(self) -> None:
        """Write what is queued, finish the file, wait for the recorder process."""
        if self._closing:
            return
        self._closing = True
        self._q.put(None)
        self._feeder.join(timeout=CLOSE_TIMEOUT_S)
        if self._proc is not None:
            self._end()
        with self._lock:  # what no process reported flushed (it failed at the end)
            self.lost += len(self._unacked) + len(self._unsent)
            self._unacked.clear()
            self._unsent.clear()

    # ---- the recorder process ------------------------------------------------------
    def _spawn(self) -> bool:
        """Start a recorder process and wait for its first file; whether it runs."""
        self._spawned_at = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "services.recorder"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, bufsize=0)  # its stderr: the node's
        opened = threading.Event()
        with self._lock:  # what the last process had not flushed goes first to this one
            self._proc, self._acked = proc, 0
            self._unsent.extendleft(reversed(self._unacked))
            self._unacked.clear()
            self._reader = threading.Thread(target=self._read_replies, args=(proc, opened), daemon=True,
                                            name="kfbank-recorder-replies")
        self._reader.start()
        cfg = json.dumps({**self._cfg, "first_index": len(self.files)}).encode()  # file names go on counting
        if self._write(proc, [_HEAD.pack(CONFIG, len(cfg), 0, 0) + cfg]):
            opened.wait(START_TIMEOUT_S)
        if opened.is_set() and proc.poll() is None and self._reader.is_alive():
            self.error = None
            return True
        self.error = self.error or "the recorder process did not start"
        self._end()
        return False

    def _end(self) -> None:
        """Close the current process's pipe and wait for it (kill it after CLOSE_TIMEOUT_S);
        its last replies are read before it stops being the current one."""
        proc = self._proc
        try:
            proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        self._reader.join(timeout=10)
        proc.stdout.close()
        with self._lock:
            self._proc = None

    def _write(self, proc, frames) -> bool:
        buf = memoryview(b"".join(frames))
        try:
            while buf:  # (the pipe unbuffered, the GIL released while it writes; a signal can cut a write short)
                buf = buf[proc.stdin.write(buf):]
            return True
        except (BrokenPipeError, OSError) as exc:
            self.error = self.error or f"the recorder process ended ({exc.__class__.__name__})"
            return False

    def _read_replies(self, proc, opened: threading.Event) -> None:
        for line in proc.stdout:
            kind, _, text = line.decode("utf-8", "replace").rstrip("\n").partition(" ")
            if kind == "open":
                self.files.append(Path(text))
                opened.set()
            elif kind == "flushed":  # the first int(text) frames sent to it are in its file
                with self._lock:
                    if proc is self._proc:
                        done = min(int(text) - self._acked, len(self._unacked))
                        for _ in range(done):
                            self._unacked.popleft()
                        self._acked += done
            elif kind == "error":
                self.error = text
        if not opened.is_set():
            self.error = self.error or "the recorder process ended before it opened a file (its error is above)"
            opened.set()
        elif not self._closing:
            self.error = self.error or "the recorder process ended"
            print(f"kfbank node: {self.error}; another is started within {RESPAWN_S:g} s", file=sys.stderr)

    # ---- the feeder --------------------------------------------------------------
    def _feed(self) -> None:
        while True:
            try:
                frames = [self._q.get(timeout=RESPAWN_S / 2)]
            except queue.Empty:  # no message: a dead process is replaced all the same
                proc = self._proc
                if proc is None or proc.poll() is not None:
                    self._deliver([])
                continue
            while True:  # what else is queued goes in the same write
                try:
                    frames.append(self._q.get_nowait())
                except queue.Empty:
                    break
            end = frames[-1] is None
            if end:
                frames.pop()
            self._deliver(frames)
            if end:
                return

    def _deliver(self, frames) -> None:
        """Send the pending frames and ``frames``; a process that has died is replaced first."""
        with self._lock:
            self._unsent.extend(frames)
            while len(self._unsent) > MAX_PENDING:  # no process for too long: the oldest go
                self._unsent.popleft()  # (not those sent to a live process: they are in its pipe or file)
                self.lost += 1
        proc = self._proc
        if proc is None or proc.poll() is not None:
            if not self._respawn():
                return  # tried again with the next message, or after a while without one
            proc = self._proc
        with self._lock:  # kept until reported flushed; a failed write leaves them to the next process
            todo = list(self._unsent)
            self._unsent.clear()
            self._unacked.extend(todo)
        if todo:
            self._write(proc, todo)

    def _respawn(self) -> bool:
        """Replace the dead process (not sooner than RESPAWN_S after the last start; on
        close, after waiting for that)."""
        wait = self._spawned_at + RESPAWN_S - time.monotonic()
        if wait > 0:
            if not self._closing:
                return False
            time.sleep(wait)
        if self._proc is not None:
            self._end()
        if self._spawn():
            self.restarts += 1
            return True
        return False


class Rotator:
    """The recorder process's files: ``write`` adds a message, ``tick`` flushes about once a
    second and rotates by size or age, ``close`` finishes the file. ``on_open(path)`` is
    told of each file opened, ``on_flush(n)`` after each flush: the first n messages
    written are in the files (the operating system has them)."""

    def __init__(self, directory: str | Path, stand: str, metadata: dict, *, rotate_bytes: float,
                 rotate_s: float, on_open, on_flush, first_index: int = 0) -> None:
        self.dir = Path(directory)
        self.first_index = first_index
        self.stand, self.meta = stand, metadata
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        self.on_open, self.on_flush = on_open, on_flush
        self.files: list[Path] = []
        self.written = 0
        self._rec = None
        self._open()

    def _open(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        path = self.dir / f"{self.stand}-{stamp}-{self.first_index + len(self.files):03d}.mcap"
        self._rec = McapRecorder(path)
        self._rec.metadata("kfbank", self.meta)
        self.files.append(path)
        self._opened = self._flushed = time.monotonic()
        self.on_open(path)

    def write(self, topic: str, data: bytes, publish_ns: int, log_ns: int) -> None:
        self._rec.write_raw(topic, data, log_time_ns=log_ns, publish_time_ns=publish_ns)
        self.written += 1

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._flushed >= 1.0:
            self._rec.flush()
            self._flushed = now
            if rotation_due(self.files[-1], self._opened, rotate_bytes=self.rotate_bytes, rotate_s=self.rotate_s):
                self._rec.close()
                self._open()
            self.on_flush(self.written)

    def close(self) -> None:
        if self._rec is not None:
            self._rec.close()
            self._rec = None
            self.on_flush(self.written)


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
                      rotate_s=cfg["rotate_s"], on_open=lambda p: reply("open", str(p)),
                      on_flush=lambda n: reply("flushed", str(n)), first_index=cfg["first_index"])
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
    code = main()
    sys.stdout.flush()
    os._exit(code)  # not sys.exit: the reader thread may be inside a read of stdin (on an error), and the
    # interpreter's shutdown would abort on its lock
