"""A compiled reader of one msgpack layout: where a message's arrays and integers lie, in one pass.

``wire.decode`` of a shard's insert message spent most of its time in Python walking the unpacked map
(thirteen array maps, each a dict with a dtype string, a shape list and a bytes object). The messages that
``wire.encode`` writes all have the same layout, so this module checks a payload against that layout in a
compiled loop over its bytes and returns where each value lies; ``wire`` then builds the arrays as views of
the payload and runs the same value checks as its general decoder.

The reader knows msgpack's byte formats and nothing of the messages: it runs a *program*, a list of steps
built from a message's field declarations (``wire._layout_of``):

    MAP n                     a map header of exactly n entries
    STR s                     a string equal to string s of the table (a key, the kind, a codec)
    UINT slot                 a non-negative integer <= 2**63 - 1, written to out[slot]
    ARRAY slot s ndim size    a 3-entry map {"dtype": string s, "shape": [ndim integers], "data": bin}:
                              out[slot] = the data's offset, out[slot + 1 ..] = the shape; the data must be
                              prod(shape) * size bytes and prod(shape) <= the element limit

Anything else (another key order, another integer format, a map of a different length, extra bytes at
the end) is not a mismatch to report but a payload for the general decoder: ``read`` returns False and the
caller decodes it the slow way, which names what is wrong. So the layout reader can only ever accept a
subset of what the general decoder accepts; the tests hold the two to the same result on random and
broken messages.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MAP, STR, UINT, ARRAY = 0, 1, 2, 3
STEP_WIDTH = 5  # op, then up to four operands


class Program:
    """A layout as steps (``(K, STEP_WIDTH)`` int64) and a string table, with the output's size."""

    def __init__(self) -> None:
        self._steps: list[tuple[int, int, int, int, int]] = []
        self._strings: list[bytes] = [b"dtype", b"shape", b"data"]  # an array map's keys: strings 0, 1, 2
        self.slots = 0

    def _string(self, text: str) -> int:
        raw = text.encode()
        if raw not in self._strings:
            self._strings.append(raw)
        return self._strings.index(raw)

    def map(self, entries: int) -> None:
        self._steps.append((MAP, entries, 0, 0, 0))

    def str(self, text: str) -> None:
        self._steps.append((STR, self._string(text), 0, 0, 0))

    def uint(self) -> int:
        """Read a non-negative integer; returns its slot in the output."""
        slot = self.slots
        self.slots += 1
        self._steps.append((UINT, slot, 0, 0, 0))
        return slot

    def array(self, dtype: str, ndim: int, itemsize: int) -> int:
        """Read an array map; returns its slot (offset, then the ``ndim`` dimensions)."""
        slot = self.slots
        self.slots += 1 + ndim
        self._steps.append((ARRAY, slot, self._string(dtype), ndim, itemsize))
        return slot

    def compile(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(steps, string bytes, string (start, length) rows): what ``read`` takes."""
        starts = np.cumsum([0] + [len(s) for s in self._strings])[:-1]
        table = np.array([[s, len(raw)] for s, raw in zip(starts, self._strings, strict=True)], dtype=np.int64)
        text = np.frombuffer(b"".join(self._strings), dtype=np.uint8).copy()
        return np.array(self._steps, dtype=np.int64).reshape(-1, STEP_WIDTH), text, table.reshape(-1, 2)


def read(buf: np.ndarray, program: tuple[np.ndarray, np.ndarray, np.ndarray], out: np.ndarray,
         max_elements: int) -> bool:
    """Whether the payload ``buf`` (its bytes as a uint8 array) has the layout of ``program``
    (``Program.compile``) exactly, to its last byte; when it does, ``out`` holds the integers, the arrays'
    data offsets and their shapes."""
    steps, text, table = program
    return bool(_read(buf, steps, text, table, out, max_elements))


# ----------------------------------------------------------------------------------------------------------
# The compiled reader. Each helper returns the position after what it read, or -1 when the bytes there are
# not what it reads (numba has no exceptions worth raising here: a mismatch is an ordinary outcome).
# Like the batch checks (``common.protocol.transition``) it keeps the GIL: a few µs are too short to share.


@njit(cache=True)
def _big_endian(buf, pos, size):  # pragma: no cover - compiled
    value = np.uint64(0)
    for k in range(size):
        value = (value << np.uint64(8)) | np.uint64(buf[pos + k])
    return value


@njit(cache=True)
def _length(buf, pos, fix_base, fix_count, code8, code16, code32):  # pragma: no cover - compiled
    """(length, position after the header) of a msgpack map / str / array / bin header, or (0, -1)."""
    n = buf.shape[0]
    if pos >= n:
        return np.int64(0), np.int64(-1)
    b = buf[pos]
    if fix_count and fix_base <= b < fix_base + fix_count:
        return np.int64(b) - fix_base, pos + 1
    for code, size in ((code8, 1), (code16, 2), (code32, 4)):
        if code >= 0 and b == code:
            if pos + 1 + size > n:
                return np.int64(0), np.int64(-1)
            return np.int64(_big_endian(buf, pos + 1, size)), pos + 1 + size
    return np.int64(0), np.int64(-1)


@njit(cache=True)
def _map(buf, pos):  # pragma: no cover - compiled
    return _length(buf, pos, 0x80, 16, -1, 0xDE, 0xDF)


@njit(cache=True)
def _array_header(buf, pos):  # pragma: no cover - compiled
    return _length(buf, pos, 0x90, 16, -1, 0xDC, 0xDD)


@njit(cache=True)
def _bin(buf, pos):  # pragma: no cover - compiled
    return _length(buf, pos, 0, 0, 0xC4, 0xC5, 0xC6)


@njit(cache=True)
def _str_equal(buf, pos, text, start, length):  # pragma: no cover - compiled
    size, pos = _length(buf, pos, 0xA0, 32, 0xD9, 0xDA, 0xDB)
    if pos < 0 or size != length or pos + size > buf.shape[0]:
        return -1
    for k in range(size):
        if buf[pos + k] != text[start + k]:
            return -1
    return pos + size


@njit(cache=True)
def _uint(buf, pos):  # pragma: no cover - compiled
    """(value, position after) of a non-negative msgpack integer <= 2**63 - 1 in an unsigned format."""
    n = buf.shape[0]
    if pos >= n:
        return np.int64(0), np.int64(-1)
    b = buf[pos]
    if b <= 0x7F:
        return np.int64(b), pos + 1
    if 0xCC <= b <= 0xCF:
        size = np.int64(1) << (np.int64(b) - 0xCC)
        if pos + 1 + size > n:
            return np.int64(0), np.int64(-1)
        value = _big_endian(buf, pos + 1, size)
        if value > np.uint64(2**63 - 1):
            return np.int64(0), np.int64(-1)
        return np.int64(value), pos + 1 + size
    return np.int64(0), np.int64(-1)


@njit(cache=True)
def _read(buf, steps, text, table, out, max_elements):  # pragma: no cover - compiled
    pos = 0
    for k in range(steps.shape[0]):
        op = steps[k, 0]
        if op == MAP:
            size, pos = _map(buf, pos)
            if pos < 0 or size != steps[k, 1]:
                return False
        elif op == STR:
            s = steps[k, 1]
            pos = _str_equal(buf, pos, text, table[s, 0], table[s, 1])
            if pos < 0:
                return False
        elif op == UINT:
            value, pos = _uint(buf, pos)
            if pos < 0:
                return False
            out[steps[k, 1]] = value
        else:  # ARRAY
            slot, s, ndim, itemsize = steps[k, 1], steps[k, 2], steps[k, 3], steps[k, 4]
            size, pos = _map(buf, pos)
            if pos < 0 or size != 3:
                return False
            pos = _str_equal(buf, pos, text, table[0, 0], table[0, 1])  # "dtype": string 0 of every table
            if pos < 0:
                return False
            pos = _str_equal(buf, pos, text, table[s, 0], table[s, 1])
            if pos < 0:
                return False
            pos = _str_equal(buf, pos, text, table[1, 0], table[1, 1])  # "shape"
            if pos < 0:
                return False
            size, pos = _array_header(buf, pos)
            if pos < 0 or size != ndim:
                return False
            count = np.int64(1)
            for d in range(ndim):
                value, pos = _uint(buf, pos)
                if pos < 0 or value > max_elements:
                    return False
                out[slot + 1 + d] = value
                count *= value  # each factor <= max_elements and the product checked at each step: no overflow
                if count > max_elements:
                    return False
            pos = _str_equal(buf, pos, text, table[2, 0], table[2, 1])  # "data"
            if pos < 0:
                return False
            size, pos = _bin(buf, pos)
            if pos < 0 or size != count * itemsize or pos + size > buf.shape[0]:
                return False
            out[slot] = pos
            pos += size
    return pos == buf.shape[0]
