"""A compiled decoder of sample payloads in bulk (numba), for replay: the samples of a
recording as arrays without one Python object per message.

It accepts only the plain form of the wire format (DESIGN.md) and declines the rest: a
payload is decoded here if it is one JSON object whose keys are exactly ``stand``,
``seq``, ``t``, ``u``, ``y`` (any order, no duplicates), ``stand`` a string without
escapes, ``seq`` a non-negative integer, ``t`` a number, ``u``/``y`` objects of known
channels mapping to numbers or null, every number exactly convertible on the fast path
(at most 18 significant digits with a mantissa <= 2^53 and a decimal exponent within
+-22: the correctly rounded result of one IEEE multiplication or division by an exact
power of ten, Clinger 1990, which is what Python's correctly rounded ``float()`` gives).
Everything it declines goes to ``_samples.decode_sample``, which accepts it or rejects
it with a reason, so the bulk decoder changes no answer; a property test holds them equal.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_P10 = np.array([10.0 ** k for k in range(23)])
_TWO53 = 1 << 53
MAX_DIGITS = 18
MAX_CHANNELS = 62  # per object (a bit set); a model with more is decoded the general way


@njit(inline="always")
def _ws(buf, i, end):
    while i < end and (buf[i] == 32 or buf[i] == 9 or buf[i] == 10 or buf[i] == 13):
        i += 1
    return i


@njit(inline="always")
def _string(buf, i, end):
    """(start, stop, next) of a plain ASCII string at i, or start = -1 if there is none."""
    if i >= end or buf[i] != 34:
        return -1, -1, -1
    i += 1
    s = i
    while i < end:
        c = buf[i]
        if c == 34:
            return s, i, i + 1
        if c == 92 or c < 32 or c >= 128:
            return -1, -1, -1
        i += 1
    return -1, -1, -1


@njit(inline="always")
def _number(buf, i, end, p10):
    """(ok, value, is_int, int value, next) of a JSON number token at i."""
    neg = False
    if i < end and buf[i] == 45:
        neg = True
        i += 1
    if i >= end:
        return False, 0.0, False, 0, i
    mant = np.int64(0)
    nd = 0
    c = buf[i]
    if c == 48:
        i += 1
        if i < end and 48 <= buf[i] <= 57:
            return False, 0.0, False, 0, i  # a leading zero: not JSON
    elif 49 <= c <= 57:
        while i < end and 48 <= buf[i] <= 57:
            nd += 1
            if nd > MAX_DIGITS:
                return False, 0.0, False, 0, i
            mant = mant * 10 + (buf[i] - 48)
            i += 1
    else:
        return False, 0.0, False, 0, i
    is_int = True
    e10 = 0
    if i < end and buf[i] == 46:
        is_int = False
        i += 1
        if not (i < end and 48 <= buf[i] <= 57):
            return False, 0.0, False, 0, i
        while i < end and 48 <= buf[i] <= 57:
            if mant != 0 or buf[i] != 48:
                nd += 1
            if nd > MAX_DIGITS:
                return False, 0.0, False, 0, i
            mant = mant * 10 + (buf[i] - 48)
            e10 -= 1
            i += 1
    if i < end and (buf[i] == 101 or buf[i] == 69):
        is_int = False
        i += 1
        es = 1
        if i < end and (buf[i] == 43 or buf[i] == 45):
            es = -1 if buf[i] == 45 else 1
            i += 1
        if not (i < end and 48 <= buf[i] <= 57):
            return False, 0.0, False, 0, i
        ex = 0
        while i < end and 48 <= buf[i] <= 57:
            ex = ex * 10 + (buf[i] - 48)
            if ex > 999:
                return False, 0.0, False, 0, i
            i += 1
        e10 += es * ex
    if mant > _TWO53:
        return False, 0.0, False, 0, i
    if is_int:
        v = float(mant)
        if neg and mant != 0:
            v = -v
        return True, v, True, -mant if neg else mant, i
    if e10 >= 0:
        if e10 > 22:
            return False, 0.0, False, 0, i
        v = float(mant) * p10[e10]
    else:
        if -e10 > 22:
            return False, 0.0, False, 0, i
        v = float(mant) / p10[-e10]
    return True, -v if neg else v, False, 0, i


@njit(inline="always")
def _key_is(buf, s, e, word):
    if e - s != word.shape[0]:
        return False
    for q in range(word.shape[0]):
        if buf[s + q] != word[q]:
            return False
    return True


@njit(inline="always")
def _channel(buf, s, e, names, offs):
    for c in range(offs.shape[0] - 1):
        a, b = offs[c], offs[c + 1]
        if b - a == e - s:
            same = True
            for q in range(b - a):
                if buf[s + q] != names[a + q]:
                    same = False
                    break
            if same:
                return c
    return -1


@njit(inline="always")
def _channels(buf, i, end, names, offs, row, p10):
    """An object of channel -> number | null at i into row; (ok, next)."""
    if i >= end or buf[i] != 123:
        return False, i
    i = _ws(buf, i + 1, end)
    seen = 0  # bit set of the channels met (at most MAX_CHANNELS)
    if i < end and buf[i] == 125:
        return True, i + 1
    while True:
        s, e, i = _string(buf, i, end)
        if s < 0:
            return False, i
        c = _channel(buf, s, e, names, offs)
        if c < 0 or (seen >> c) & 1:
            return False, i
        seen |= 1 << c
        i = _ws(buf, i, end)
        if i >= end or buf[i] != 58:
            return False, i
        i = _ws(buf, i + 1, end)
        if i + 4 <= end and buf[i] == 110 and buf[i + 1] == 117 and buf[i + 2] == 108 and buf[i + 3] == 108:
            row[c] = np.nan
            i += 4
        else:
            ok, v, _isint, _iv, i = _number(buf, i, end, p10)
            if not ok:
                return False, i
            row[c] = v
        i = _ws(buf, i, end)
        if i < end and buf[i] == 44:
            i = _ws(buf, i + 1, end)
            continue
        if i < end and buf[i] == 125:
            return True, i + 1
        return False, i


@njit(cache=True, nogil=True)  # replay decodes ahead in a thread beside the compiled loop
def decode_block(buf, start, size, max_size, u_names, u_offs, y_names, y_offs, keys, key_offs, p10,
                 seq, t, U, Y, stand, ok):
    """Decode payloads buf[start[k]:start[k] + size[k]] into seq, t, U, Y (NaN: missing
    or null), stand (start, stop) spans; ok[k] False where declined (the caller decodes
    those the general way)."""
    for k in range(start.shape[0]):
        i = start[k]
        end = i + size[k]
        ok[k] = False
        for c in range(U.shape[1]):
            U[k, c] = np.nan
        for c in range(Y.shape[1]):
            Y[k, c] = np.nan
        if size[k] > max_size:
            continue
        i = _ws(buf, i, end)
        if i >= end or buf[i] != 123:
            continue
        i = _ws(buf, i + 1, end)
        got = 0  # bit set of stand, seq, t, u, y
        good = True
        while good:
            s, e, i = _string(buf, i, end)
            if s < 0:
                good = False
                break
            kk = -1
            for q in range(5):
                if _key_is(buf, s, e, keys[key_offs[q]:key_offs[q + 1]]):
                    kk = q
            if kk < 0 or (got >> kk) & 1:
                good = False
                break
            got |= 1 << kk
            i = _ws(buf, i, end)
            if i >= end or buf[i] != 58:
                good = False
                break
            i = _ws(buf, i + 1, end)
            if kk == 0:  # stand
                s, e, i = _string(buf, i, end)
                if s < 0:
                    good = False
                    break
                stand[k, 0] = s
                stand[k, 1] = e
            elif kk == 1:  # seq
                okn, _v, isint, iv, i = _number(buf, i, end, p10)
                if not okn or not isint or iv < 0:
                    good = False
                    break
                seq[k] = iv
            elif kk == 2:  # t
                okn, v, _isint, _iv, i = _number(buf, i, end, p10)
                if not okn:
                    good = False
                    break
                t[k] = v
            elif kk == 3:
                okc, i = _channels(buf, i, end, u_names, u_offs, U[k], p10)
                if not okc:
                    good = False
                    break
            else:
                okc, i = _channels(buf, i, end, y_names, y_offs, Y[k], p10)
                if not okc:
                    good = False
                    break
            i = _ws(buf, i, end)
            if i < end and buf[i] == 44:
                i = _ws(buf, i + 1, end)
                continue
            if i < end and buf[i] == 125:
                i = _ws(buf, i + 1, end)
                good = i == end and got == 31
                break
            good = False
        ok[k] = good


def encode_names(names) -> tuple[np.ndarray, np.ndarray]:
    """Names as one uint8 array and offsets (names[k] = b[offs[k]:offs[k + 1]])."""
    raw = [n.encode() for n in names]
    offs = np.zeros(len(raw) + 1, np.int64)
    offs[1:] = np.cumsum([len(r) for r in raw])
    return np.frombuffer(b"".join(raw) or b"\0", np.uint8)[: max(offs[-1], 1)].copy(), offs


KEYS = encode_names(("stand", "seq", "t", "u", "y"))
P10 = _P10
