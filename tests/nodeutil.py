"""Start and stop `kfbank node` processes for tests; every wait has a timeout."""
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    def __init__(self, args, cwd=ROOT):
        self.p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=cwd, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
        self.lines: "queue.Queue[str]" = queue.Queue()
        self.all: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.p.stdout:
            self.all.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            if text in line:
                return line
        raise TimeoutError(f"no line with {text!r} within {timeout} s; output so far: {''.join(self.all)}")

    def children(self) -> list[int]:
        """The pids of the node's own child processes (its recorder)."""
        return children(self.p.pid)

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int:
        kids = self.children() if self.p.poll() is None else []
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(timeout=timeout)
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait(timeout=5)
            for pid in kids:  # the recorder ends by itself at the node's end; not later than timeout
                if not wait_gone(pid, timeout):
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:  # it ended just now
                        continue
                    wait_gone(pid, 5)
            self._reader.join(timeout=5)
            self.p.stdout.close()


def children(pid: int) -> list[int]:
    """The pids of process ``pid``'s child processes, from /proc."""
    pids = []
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            pids += [int(x) for x in f.read_text().split()]
        except OSError:  # the task ended meanwhile
            pass
    return pids


def wait_gone(pid: int, timeout: float) -> bool:
    """Wait (at most ``timeout`` s) until process ``pid`` has exited; whether it has."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(") ")[-1].startswith("Z"):
                return True  # a zombie: it has exited, its parent not having reaped it yet
        except OSError:
            return True
        time.sleep(0.02)
    return False


@contextmanager
def node(tmp_path, *extra, stand="t-1"):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rec = tmp_path / "rec"
    proc = Proc(["node", "--stand", stand, "--listen", ep, "--record", str(rec), *extra])
    try:
        proc.wait_line("kfbank node", timeout=60)
        yield proc, ep, rec
    finally:
        proc.stop()


def query_json(session, key: str, timeout: float = 5.0):
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise TimeoutError(f"no reply on {key}")


def wait_for(pred, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def stand_publisher(session, stand: str, timeout: float = 20.0):
    """A BLOCK publisher on the stand's samples, once the node's liveliness token is seen
    (the node declares it after its subscriber)."""
    import zenoh

    pub = session.declare_publisher(f"kfbank/{stand}/samples", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: list(session.liveliness().get(f"kfbank/{stand}/node/*", timeout=1.0)), timeout, "node token")
    return pub
