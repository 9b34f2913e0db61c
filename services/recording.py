"""MCAP recordings in the DESIGN.md layout (JSON messages, jsonschema schemas, zstd).

| topic         | content                                                     |
|---------------|-------------------------------------------------------------|
| /samples      | each accepted sample as received                            |
| /rejects      | each rejected payload (raw text) and the reason             |
| /bank         | per processed sample: the bank's output                     |
| /detections   | detection events, as published                              |
| /truth        | simulator only: ground-truth events {t, kind, name, detail} |
| metadata `kfbank` | versions, config, hypothesis set, model digest          |

``log_time`` is the receive time (ns), ``publish_time`` the stand time ``t`` (ns).
"""
from __future__ import annotations

import json
import platform
import struct
from dataclasses import dataclass, field
from importlib import metadata as _md
from pathlib import Path
from typing import IO, Iterable, Iterator

import numpy as np
import orjson
import zstandard
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer
from numba import njit

from kfbank import KfbankError

__all__ = ["MessageBlock", "McapRecorder", "encode_record", "Recording", "RecordingError", "iter_message_blocks", "iter_messages",
           "read_metadata", "read_recording", "recover", "versions"]

_NUM_OR_NULL = {"type": ["number", "null"]}
SCHEMAS: dict[str, dict] = {
    "/samples": {
        "title": "kfbank.Sample", "type": "object",
        "required": ["stand", "seq", "t", "u", "y"],
        "properties": {
            "stand": {"type": "string"}, "seq": {"type": "integer"}, "t": {"type": "number"},
            "u": {"type": "object", "additionalProperties": _NUM_OR_NULL},
            "y": {"type": "object", "additionalProperties": _NUM_OR_NULL},
        },
    },
    "/rejects": {
        "title": "kfbank.Reject", "type": "object", "required": ["raw", "reason"],
        "properties": {"raw": {"type": "string", "description": "payload as received (UTF-8; "
                               "invalid bytes backslash-escaped, the exact bytes then in raw_base64)"},
                       "raw_base64": {"type": "string"},
                       "reason": {"type": "string"}, "size": {"type": "integer"}},
    },
    "/bank": {"title": "kfbank.BankStep", "type": "object"},
    "/detections": {
        "title": "kfbank.Detection", "type": "object",
        "required": ["stand", "seq", "t_detect", "t_onset", "from", "to", "llr", "threshold",
                     "false_alarm_rate_per_hour", "delay_s"],
    },
    "/truth": {
        "title": "kfbank.TruthEvent", "type": "object", "required": ["t", "kind", "name", "detail"],
        "properties": {"t": {"type": "number"}, "kind": {"type": "string"},
                       "name": {"type": "string"}, "detail": {"type": "object"}},
    },
}


class RecordingError(KfbankError, OSError):
    """A recording cannot be written or read."""


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("kfbank", "numpy", "scipy", "mcap", "eclipse-zenoh", "rerun-sdk"):
        try:
            out[pkg] = _md.version(pkg)
        except _md.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def encode_record(data: bytes | dict) -> bytes:
    """A message's JSON: bytes as they are, a dict by orjson (numpy values as numbers,
    non-finite numbers as null: strict JSON). orjson: 4 us for a /bank record of 29
    hypotheses, json 40 us (in the node, under its GIL)."""
    if isinstance(data, dict):
        return orjson.dumps(data, option=orjson.OPT_SERIALIZE_NUMPY)
    return data


def time_ns_of(t: float) -> int:
    """A time in seconds as integer nanoseconds (MCAP's publish and log times)."""
    return int(round(t * 1e9))


class McapRecorder:
    """Writes one MCAP file. A context manager; ``close()`` is idempotent."""

    def __init__(self, out: str | Path | IO[bytes], *, topics: Iterable[str] = tuple(SCHEMAS),
                 chunk_size: int = 1 << 20) -> None:
        if isinstance(out, (str, Path)):
            path = Path(out)
            if path.parent and not path.parent.exists():
                raise RecordingError(f"cannot write {path}: directory {path.parent} does not exist")
            try:
                self._fh = open(path, "wb")
            except OSError as exc:
                raise RecordingError(f"cannot write {path}: {exc.strerror}") from None
            self._own = True
        else:
            self._fh, self._own = out, False
        self.path = out
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="kfbank")
        self._chan: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        for topic in topics:
            sid = self._w.register_schema(SCHEMAS[topic]["title"], "jsonschema",
                                          json.dumps(SCHEMAS[topic], sort_keys=True).encode())
            self._chan[topic] = self._w.register_channel(topic, "json", sid)
            self._seq[topic] = 0
        self.counts = {t: 0 for t in self._chan}
        self._closed = False

    def write(self, topic: str, data: bytes | dict, *, t: float, log_time_ns: int | None = None) -> None:
        """Add one message; ``t`` is the stand time (s) -> publish_time."""
        data = encode_record(data)
        pub = time_ns_of(t)
        self._w.add_message(self._chan[topic], log_time=pub if log_time_ns is None else log_time_ns,
                            data=data, publish_time=pub, sequence=self._seq[topic])
        self._seq[topic] += 1
        self.counts[topic] += 1

    def write_raw(self, topic: str, data: bytes, *, log_time_ns: int, publish_time_ns: int) -> None:
        """Add one message with both times given (recovery, copies)."""
        self._w.add_message(self._chan[topic], log_time=log_time_ns, data=data,
                            publish_time=publish_time_ns, sequence=self._seq[topic])
        self._seq[topic] += 1
        self.counts[topic] += 1

    def metadata(self, name: str, data: dict[str, object]) -> None:
        self._w.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                    for k, v in data.items()})

    def flush(self) -> None:
        self._w.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        if self._own:
            self._fh.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Recording:
    """Everything read from a recording, decoded. ``messages[topic]`` is a list of
    ``(log_time_ns, publish_time_ns, decoded JSON)``; payloads that are not valid JSON
    are kept as ``{"_raw": text}``."""

    messages: dict[str, list[tuple[int, int, object]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def topic(self, name: str) -> list[object]:
        return [m[2] for m in self.messages.get(name, [])]

    @property
    def samples(self) -> list[dict]:
        return self.topic("/samples")

    @property
    def truth(self) -> list[dict]:
        return self.topic("/truth")


def _decode(data: bytes) -> object:
    try:
        return json.loads(data)
    except ValueError:
        return {"_raw": data.decode("utf-8", "backslashreplace")}


def iter_messages(path: str | Path, topics: list[str] | None = None, *, salvage: bool = False) -> Iterator[tuple[str, int, int, bytes]]:
    """Yield ``(topic, log_time, publish_time, data)`` in file order. With ``salvage``
    (a file without footer, e.g. after kill -9), read every complete chunk."""
    p = Path(path)
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc.strerror}") from None
    with fh:
        try:
            reader = NonSeekingReader(fh) if salvage else make_reader(fh)
            it = reader.iter_messages(topics=topics, log_time_order=False)
            for _schema, channel, msg in it:
                yield channel.topic, msg.log_time, msg.publish_time, msg.data
        except Exception as exc:  # mcap raises several types for corrupt files
            if salvage and type(exc).__name__ in ("EndOfFile", "InvalidMagic", "RecordLengthLimitExceeded"):
                return
            raise RecordingError(f"{p} is not a readable MCAP file ({type(exc).__name__}: {exc})") from None


@dataclass
class MessageBlock:
    """The messages of one topic from one chunk: payload k is ``buf[start[k]:start[k] + size[k]]``."""

    topic: str
    buf: np.ndarray  # uint8
    start: np.ndarray  # int64
    size: np.ndarray  # int64
    log_time: np.ndarray  # int64 ns

    def payload(self, k: int) -> bytes:
        return self.buf[self.start[k]:self.start[k] + self.size[k]].tobytes()


_MAGIC = b"\x89MCAP0\r\n"
_FOOTER, _CHANNEL, _MESSAGE, _CHUNK = 0x02, 0x04, 0x05, 0x06


@njit(cache=True, nogil=True)
def _scan_records(buf, pos, end, out_op, out_pos, out_len):
    """The records in buf[pos:end]: opcode, content offset and length of each (record =
    opcode u8, length u64 LE, content), up to and including a footer. Returns
    (count, status): status 0 complete, -1 a record runs past the end, -2 out of room."""
    k = 0
    while pos < end:
        if pos + 9 > end:
            return k, -1
        op = buf[pos]
        length = np.int64(0)
        for b in range(8):
            length |= np.int64(buf[pos + 1 + b]) << (8 * b)
        start = pos + 9
        if length < 0 or length > end - start:
            return k, -1
        if k == out_op.shape[0]:
            return k, -2
        out_op[k] = op
        out_pos[k] = start
        out_len[k] = length
        k += 1
        pos = start + length
        if op == 2:  # footer: the magic follows
            break
    return k, 0


@njit(cache=True, nogil=True)
def _messages(buf, op, pos, length, count, chan_ok, out_start, out_size, out_lt, out_chan):
    """Message records of wanted channels (chan_ok[channel id]): payload offset, size,
    log time, channel. Returns the count."""
    k = 0
    for r in range(count):
        if op[r] != 5 or length[r] < 22:
            continue
        p = pos[r]
        cid = np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8)
        if not chan_ok[cid]:
            continue
        lt = np.int64(0)
        for b in range(8):
            lt |= np.int64(buf[p + 6 + b]) << (8 * b)
        out_start[k] = p + 22
        out_size[k] = length[r] - 22
        out_lt[k] = lt
        out_chan[k] = cid
        k += 1
    return k


def _records(buf: np.ndarray, pos: int, end: int, what: str):
    cap = max(64, (end - pos) // 64)
    while True:
        op, at, ln = np.empty(cap, np.uint8), np.empty(cap, np.int64), np.empty(cap, np.int64)
        count, status = _scan_records(buf, pos, end, op, at, ln)
        if status != -2:
            break
        cap *= 4
    if status == -1:
        raise RecordingError(f"{what}: a record runs past the end (truncated or corrupt)")
    return op[:count], at[:count], ln[:count]


def _string(b: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", b, off)
    return b[off + 4:off + 4 + n].decode(), off + 4 + n


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "":
        return data
    if compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise RecordingError("an lz4-compressed recording needs the lz4 package (pip install lz4)") from None
        return lz4.frame.decompress(data)
    raise RecordingError(f"unsupported chunk compression {compression!r}")


def iter_message_blocks(path: str | Path, topics: list[str]) -> Iterator[MessageBlock]:
    """The messages of ``topics`` in file order, a block per chunk (and one for the
    messages outside chunks): the bulk reader of replay. The file's records and each
    decompressed chunk's are located by a compiled scan instead of one Python object per
    message (the mcap reader's cost); the same messages as :func:`iter_messages`."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc.strerror}") from None
    if raw[:8] != _MAGIC:
        raise RecordingError(f"{p} is not a readable MCAP file (no MCAP magic)")
    want = set(topics)
    chan_topic: dict[int, str] = {}
    chan_ok = np.zeros(1 << 16, np.bool_)
    buf = np.frombuffer(raw, np.uint8)
    op, at, ln = _records(buf, 8, buf.size, str(p))
    if not (op == _FOOTER).any():
        raise RecordingError(f"{p} is not a readable MCAP file (no footer: try kfbank recover)")
    for r in range(op.size):  # a Python loop over the file's records: chunks, not messages
        o = int(op[r])
        if o == _CHANNEL:
            _channel(raw[at[r]:at[r] + ln[r]], chan_topic, chan_ok, want)
        elif o == _MESSAGE:
            yield from _blocks(buf, op[r:r + 1], at[r:r + 1], ln[r:r + 1], chan_ok, chan_topic)
        elif o == _CHUNK:
            c = raw[at[r]:at[r] + ln[r]]
            size = struct.unpack_from("<Q", c, 16)[0]
            comp, off = _string(c, 28)
            (nrec,) = struct.unpack_from("<Q", c, off)
            data = _decompress(comp, c[off + 8:off + 8 + nrec], size)
            cb = np.frombuffer(data, np.uint8)
            cop, cat, cln = _records(cb, 0, cb.size, f"{p} chunk at byte {at[r] - 9}")
            for q in np.flatnonzero(cop == _CHANNEL):  # channels are registered inside chunks too
                _channel(data[cat[q]:cat[q] + cln[q]], chan_topic, chan_ok, want)
            yield from _blocks(cb, cop, cat, cln, chan_ok, chan_topic)


def _channel(content: bytes, chan_topic: dict, chan_ok: np.ndarray, want: set) -> None:
    cid, _schema = struct.unpack_from("<HH", content, 0)
    topic, _ = _string(content, 4)
    chan_topic[cid] = topic
    chan_ok[cid] = topic in want


def _blocks(buf, op, at, ln, chan_ok, chan_topic) -> Iterator[MessageBlock]:
    n = op.size
    start, size, lt, ch = (np.empty(n, np.int64) for _ in range(4))
    k = _messages(buf, op, at, ln, n, chan_ok, start, size, lt, ch)
    if k == 0:
        return
    start, size, lt, ch = start[:k], size[:k], lt[:k], ch[:k]
    for cid in np.unique(ch):
        sel = ch == cid
        yield MessageBlock(chan_topic[int(cid)], buf, start[sel], size[sel], lt[sel])


def read_recording(path: str | Path, topics: list[str] | None = None) -> Recording:
    """Read a recording (every topic, or ``topics``) and its metadata."""
    rec = Recording()
    for topic, lt, pt, data in iter_messages(path, topics):
        rec.messages.setdefault(topic, []).append((lt, pt, _decode(data)))
    rec.metadata = read_metadata(path)
    return rec


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a recording ({} when it has none or no summary)."""
    out: dict[str, dict[str, str]] = {}
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror}") from None
    with fh:
        try:
            for m in make_reader(fh).iter_metadata():
                out[m.name] = dict(m.metadata)
        except Exception:  # mcap raises several error types on files without a summary  # noqa: BLE001
            return {}
    return out


def recorded_noise(path: str | Path):
    """The sensor noise of the model a kfbank node or ``kfbank simulate`` wrote the
    recording with (its metadata's model description): a profile name, or for a stand's
    own noise the table of its channels' sigmas; None for other recordings."""
    meta = read_metadata(path).get("kfbank", {})
    if meta.get("source") not in ("kfbank node", "kfbank simulate"):
        return None
    try:
        desc = json.loads(meta.get("model", "{}"))
        noise = desc.get("noise")
        if noise == "custom":
            return {**desc["sensor_sigma"], **desc["input_sigma"]}
    except (ValueError, AttributeError, KeyError, TypeError):
        return None
    return noise if isinstance(noise, str) else None


def recover(path: str | Path, out: str | Path) -> int:
    """Copy every complete chunk of a (possibly footerless) recording into a valid file,
    with its schemas, channels and metadata. Returns the number of messages."""
    from mcap.records import Metadata

    p = Path(path)
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc.strerror}") from None
    n = 0
    topics: dict[str, list] = {}
    meta: list[tuple[str, dict]] = []
    with fh:
        from mcap.stream_reader import StreamReader
        from mcap.records import Channel, Message, Schema

        schemas, channels = {}, {}
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    topics.setdefault(channels[rec.channel_id].topic, []).append(rec)
                elif isinstance(rec, Metadata):
                    meta.append((rec.name, dict(rec.metadata)))
        except Exception as exc:  # the torn end of the file
            if not topics:
                raise RecordingError(f"{p}: no complete chunk to recover ({type(exc).__name__})") from None
    with McapRecorder(out, topics=[t for t in SCHEMAS if t in topics] or ["/samples"]) as rec:
        for name, data in meta:
            rec.metadata(name, data)
        for topic, msgs in topics.items():
            if topic not in SCHEMAS:
                continue
            for m in msgs:
                rec.write_raw(topic, m.data, log_time_ns=m.log_time, publish_time_ns=m.publish_time)
                n += 1
    return n
