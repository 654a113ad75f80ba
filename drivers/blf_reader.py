"""Vector BLF with bounded expansion and resynchronisation (python-can's ``BLFReader`` underneath).

python-can decompresses every LOG_CONTAINER whole: a 1 MB file of crafted containers expands to
gigabytes, and one flipped bit in an object signature raises and ends the file. This reader keeps
python-can's object parsing (pinned python-can 4.6.1: ``_parse_container``/``_tail``/``_pos``) and
changes the container loop around it:

- the decompressed bytes of the whole file are capped (:func:`expansion_budget`: ``MAX_RATIO``
  times the file size, at least ``MIN_BUDGET_BYTES``, at most ``MAX_BUDGET_BYTES``); reading
  stops there with :attr:`BoundedBLFReader.capped` set;
- a damaged container header or object is skipped to the next ``LOBJ`` signature (counted in
  :attr:`BoundedBLFReader.skipped`), so damage costs the objects it hits, not the rest of the file;
- an object whose size would not advance the parser ends its container (it would repeat forever).
"""

from __future__ import annotations

import zlib
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import can
from can.io import blf

MAX_RATIO = 20                       # CAN objects deflate ~5-10x; more than 20x is a bomb
MIN_BUDGET_BYTES = 16 << 20
MAX_BUDGET_BYTES = 256 << 20
SIGNATURE = b"LOBJ"
_HEAD = blf.OBJ_HEADER_BASE_STRUCT
_CONTAINER = blf.LOG_CONTAINER_STRUCT
_RESYNC_CHUNK = 1 << 16
_INFLATE_CHUNK = 1 << 10


def expansion_budget(file_size: int) -> int:
    """Decompressed bytes one BLF file of ``file_size`` bytes may expand to."""
    return max(MIN_BUDGET_BYTES, min(MAX_BUDGET_BYTES, MAX_RATIO * file_size))


class BoundedBLFReader(blf.BLFReader):
    """:class:`can.io.blf.BLFReader` whose expansion is bounded and which skips damage."""

    def __init__(self, path: str | Path, budget_bytes: int | None = None) -> None:
        super().__init__(str(path))
        self.budget_bytes = budget_bytes if budget_bytes is not None else expansion_budget(
            Path(path).stat().st_size)
        self.expanded_bytes = 0
        self.skipped = 0             # damaged objects / containers skipped
        self.capped = False          # stopped at budget_bytes

    def _resync(self, start: int) -> bool:
        """Seek to the next object signature at or after ``start``; False at the end of the file."""
        self.file.seek(start)
        carry = b""
        while True:
            chunk = self.file.read(_RESYNC_CHUNK)
            if not chunk:
                return False
            buf = carry + chunk
            at = buf.find(SIGNATURE)
            if at >= 0:
                self.file.seek(self.file.tell() - len(buf) + at)
                return True
            carry = buf[-(len(SIGNATURE) - 1):]

    def __iter__(self) -> Generator[can.Message, None, None]:
        while True:
            at = self.file.tell()
            head = self.file.read(_HEAD.size)
            if len(head) < _HEAD.size:
                break
            signature, _, _, obj_size, obj_type = _HEAD.unpack(head)
            if signature != SIGNATURE or obj_size < _HEAD.size + _CONTAINER.size:
                self.skipped += 1
                if not self._resync(at + 1):
                    break
                continue
            body = self.file.read(obj_size - _HEAD.size)
            self.file.read(obj_size % 4)
            if obj_type != blf.LOG_CONTAINER:
                continue
            data = self._expand(body)
            if data is None:
                if self.capped:
                    break
                continue
            yield from self._objects(data)
        self.stop()

    def _expand(self, body: bytes) -> bytes | None:
        method, _ = _CONTAINER.unpack_from(body)
        raw = body[_CONTAINER.size:]
        room = self.budget_bytes - self.expanded_bytes
        if method == blf.NO_COMPRESSION:
            data = raw
        elif method == blf.ZLIB_DEFLATE:
            data = self._inflate(raw, room + 1)
        else:
            self.skipped += 1
            return None
        if len(data) > room:
            self.capped = True
            return None
        self.expanded_bytes += len(data)
        return data

    def _inflate(self, raw: bytes, limit: int) -> bytes:
        """At most ``limit`` bytes of ``raw`` inflated; a damaged stream keeps what came out before
        the damage (fed in small pieces so that part is not lost with the rest)."""
        z = zlib.decompressobj()
        out: list[bytes] = []
        n = 0
        for i in range(0, len(raw), _INFLATE_CHUNK):
            try:
                piece = z.decompress(raw[i:i + _INFLATE_CHUNK], limit - n)
            except zlib.error:
                self.skipped += 1
                break
            out.append(piece)
            n += len(piece)
            if n >= limit or z.unconsumed_tail:
                break
        return b"".join(out)

    def _objects(self, data: bytes) -> Iterator[Any]:
        """python-can's parser over one container; on a damaged object, on from the next signature."""
        while True:
            last = -1
            try:
                for msg in self._parse_container(data):
                    if self._pos == last:            # an object of size 0 would repeat forever
                        raise blf.BLFParseError("object does not advance")
                    last = self._pos
                    yield msg
                return
            except blf.BLFParseError:
                self.skipped += 1
                data = b"".join((self._tail, data)) if self._tail else data
                nxt = data.find(SIGNATURE, self._pos + 1)
                self._tail = b""
                if nxt < 0:
                    return
                data = data[nxt:]
