"""The node's recorder (services.recorder) in this process, with real recorder processes:
while none can start, the frames wait, at most MAX_PENDING, the oldest dropped and counted;
a start is tried at most once in RESPAWN_S, also without new messages; once one starts,
what waited is in its file."""
import json
import os
import signal
import time

from nodeutil import children, wait_for, wait_gone
from services import recorder as R
from services.recording import iter_messages


def _write(rr, i):
    rr.write("/samples", json.dumps({"seq": i}).encode(), t=i * 0.01, log_time_ns=time.time_ns())


def _seqs(path):
    return [json.loads(d)["seq"] for _, _, _, d in iter_messages(path, ["/samples"], salvage=True)]


def test_frames_wait_while_no_recorder_can_start_the_oldest_dropped_and_counted(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "MAX_PENDING", 50)
    rec_dir = tmp_path / "rec"
    rr = R.RotatingRecorder(rec_dir, "cell", {}, rotate_mb=64, rotate_s=3600)
    starts = []
    spawn = rr._spawn

    def counted():  # each start tried, and when
        starts.append(time.monotonic())
        return spawn()

    rr._spawn = counted
    try:
        for i in range(10):
            _write(rr, i)
        wait_for(lambda: rr.pending == 0, 10, "the first 10 flushed")
        (first,) = children(os.getpid())
        os.kill(first, signal.SIGKILL)
        assert wait_gone(first, 10)
        rec_dir.rename(tmp_path / "old")
        rec_dir.write_text("in the way")  # no new file can be opened there
        for i in range(10, 110):
            _write(rr, i)
        deadline = time.monotonic() + 2.5 * R.RESPAWN_S
        i = 110
        while time.monotonic() < deadline:  # a message every 50 ms: a start tried at most every RESPAWN_S
            _write(rr, i)
            i += 1
            time.sleep(0.05)
        n = i
        wait_for(lambda: rr.lost == n - 10 - 50, 10, "all but the newest 50 of the unrecorded dropped")
        assert rr.pending == 50 and rr.restarts == 0 and rr.error, (rr.pending, rr.restarts, rr.error)
        assert "Not a directory" in rr.error, rr.error  # the recorder process's own reason
        assert len(starts) >= 2 and all(b - a >= R.RESPAWN_S for a, b in zip(starts, starts[1:])), starts
        rec_dir.unlink()
        rec_dir.mkdir()
        wait_for(lambda: rr.restarts == 1, 30, "a recorder started once the directory is back (no new message)")
        assert rr.error is None
        _write(rr, n)
    finally:
        rr.close()
    assert rr.lost == n - 10 - 50 and rr.pending == 0
    (dead,) = (tmp_path / "old").glob("*.mcap")
    assert _seqs(dead) == list(range(10))
    (new,) = rec_dir.glob("*.mcap")
    assert _seqs(new) == list(range(n - 50, n + 1))
