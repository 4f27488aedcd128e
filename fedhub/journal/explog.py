"""The durable experience log of one cluster: append-only, checksummed records of numpy arrays.

A cluster head appends, per round, a `collected` record (the round's new transitions and the
episodes they end) before those transitions enter its replay buffer, and a `learned` record
(the K minibatches' buffer indices and the |δ| the learners returned) before the round's cluster
model leaves it. The log is therefore the source of truth for the buffer: a restarted cluster
head rebuilds buffer and priorities from its newest snapshot plus the records after it.

File layout (`replay/c<c>/experience.log`, format 2)::

    b"FHXLOG2\n"                                   8-byte file magic
    then records, each:
      header  <4s I q Q I I>  b"REC2", kind, round, payload length, crc32(payload),
                              crc32 of the header's first 28 bytes
      payload               an .npz archive (numpy arrays only, stored uncompressed; never pickled)

Both the header and the payload are checksummed, so damage is never mistaken for data: a
flipped round or length field fails the header's own CRC. Kinds of trouble, and what a reader
does with each:

- a **torn tail** (a crash mid-append: the last record is a prefix, a short header or a valid
  header whose payload runs past the end): not an error; readers stop there and
  `ExperienceLog` cuts it before appending;
- **damage** (a bad payload under a valid header, or a bad header anywhere but a torn tail): a
  `Damage` naming the file, the byte offset and (when the header is intact) the round and kind.
  The reader resyncs: after a bad payload the valid header says where the next record starts;
  after a bad header it searches for the next record magic whose header CRC holds. Every intact
  record after the damage is still read. `read_records(..., on_damage="raise")` raises
  `LogDamaged` instead.

Logs of format 1 (no header checksum, written before this version) are refused with
`LogFormatError` naming the file: there is no safe way to append checksummed records to them.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fedhub.journal import generations

__all__ = ["COLLECTED", "COMMITTED", "Damage", "ExperienceLog", "LogDamaged", "LogFormatError",
           "Record", "read_log", "read_records", "scan"]

MAGIC = b"FHXLOG2\n"
MAGIC_V1 = b"FHXLOG1\n"
_REC = b"REC2"
_HEADER = struct.Struct("<4sIqQII")
_HEAD_CRC_SPAN = _HEADER.size - 4
COLLECTED = 1
COMMITTED = 2
KIND_NAMES = {COLLECTED: "collected", COMMITTED: "committed"}
#: A record larger than this is damage (a round's transitions are a few hundred KB).
MAX_RECORD_BYTES = 1 << 31


class LogDamaged(ValueError):
    """The log is damaged before its last record (not a torn tail): names file, offset, round."""


class LogFormatError(LogDamaged):
    """Not an experience log of this format (another file, or format 1 of older versions)."""


@dataclass(frozen=True)
class Record:
    """One record: its kind (`COLLECTED`/`COMMITTED`), round, arrays and byte offset in the file."""

    kind: int
    round: int
    arrays: dict[str, np.ndarray]
    offset: int


@dataclass(frozen=True)
class Damage:
    """A damaged span of a log: `offset`..`end` skipped; `round`/`kind` when its header held."""

    path: str
    offset: int
    end: int
    reason: str
    round: int | None = None
    kind: int | None = None
    note: str = ""  # e.g. how round and kind were known without the header

    def __str__(self) -> str:
        if self.offset == 0:  # records start after the magic: only the magic is at byte 0
            return (f"{self.path}: the file magic is damaged (bytes 0-{self.end - 1}): "
                    f"{self.reason}; the records after it are kept")
        if self.round is not None:
            what = f"round {self.round} ({KIND_NAMES.get(self.kind, self.kind)} record)"
            what += f", {self.note}" if self.note else ""
        else:
            what = self.note or "round unknown (its header is damaged)"
        return (f"{self.path}: damaged record at byte {self.offset}, {what}: {self.reason}; "
                f"{self.end - self.offset} bytes skipped, the records after it are kept")


@dataclass(frozen=True)
class ScanResult:
    """Where the valid records end (before a torn tail), the damage met, and the count."""

    valid_end: int
    size: int
    n_records: int
    damage: list[Damage] = field(default_factory=list)

    @property
    def torn(self) -> bool:
        return self.valid_end < self.size


def _encode(arrays: dict[str, np.ndarray]) -> bytes:
    # Stored, not deflated: deflate costs 4.4-4.9 ms a round's 512 transitions (the float
    # columns hardly compress: 92 KB against 128 KB stored), storing 0.6 ms; the round's
    # durability is the fsync and this (docs/benchmarks.md, "Reliability"). Logs written
    # compressed by earlier versions read the same (np.load reads both).
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _decode(payload: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(payload), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _header(kind: int, round_: int, payload: bytes) -> bytes:
    head = struct.pack("<4sIqQI", _REC, int(kind), int(round_), len(payload), zlib.crc32(payload))
    return head + struct.pack("<I", zlib.crc32(head))


def _parse_header(buf, off: int) -> tuple[int, int, int, int] | None:
    """(kind, round, length, payload crc) of a header at `off` whose own CRC holds, else None."""
    magic, kind, rnd, n, crc, hcrc = _HEADER.unpack_from(buf, off)
    if magic != _REC or zlib.crc32(buf[off:off + _HEAD_CRC_SPAN]) != hcrc:
        return None
    if kind not in KIND_NAMES or n > MAX_RECORD_BYTES:
        return None
    return kind, rnd, n, crc


def _resync(buf, start: int, size: int) -> int:
    """The offset of the next record whose header CRC holds at or after `start` (size: none)."""
    pos = start
    while True:
        pos = buf.find(_REC, pos, size)
        if pos < 0 or pos + _HEADER.size > size:
            return size
        if _parse_header(buf, pos) is not None:
            return pos
        pos += 1


# One item of a log: ("rec", offset, kind, round, payload, end) | ("damage", Damage) | ("torn", offset)
def _items(path: Path) -> Iterator[tuple]:
    size = path.stat().st_size
    if size == 0:
        return
    with open(path, "rb") as f:
        if size < len(MAGIC):
            head = f.read()
            if MAGIC.startswith(head):
                yield ("torn", 0)  # torn while writing the file magic
                return
            raise LogFormatError(f"{path}: not an experience log (bad file magic)")
        buf = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ)
        try:
            head = buf[:len(MAGIC)]
            if head == MAGIC_V1:
                raise LogFormatError(
                    f"{path}: an experience log of format 1 (written by an older fedhub, without "
                    f"header checksums); this version reads format 2: finish that run with the "
                    f"version that started it, or start a new run")
            off = len(MAGIC)
            if head != MAGIC:
                # A damaged magic in front of records that hold is damage, not another file: the
                # log goes on at the first record header whose own CRC holds (at once, or after
                # more damage: a zeroed sector). A file without any is not a log of this format.
                off = _resync(buf, len(MAGIC), size)
                if off >= size:
                    raise LogFormatError(f"{path}: not an experience log (bad file magic, and no "
                                         f"record header that holds after it)")
                more = (f"; bytes {len(MAGIC)}-{off - 1} hold no record that holds either"
                        if off > len(MAGIC) else "")
                yield ("damage", Damage(str(path), 0, off,
                                        f"{bytes(head)!r} where {MAGIC!r} belongs{more}"))
            while off < size:
                if off + _HEADER.size > size:
                    yield ("torn", off)  # a short header: the last append was cut
                    return
                hdr = _parse_header(buf, off)
                if hdr is None:
                    # A crash leaves a prefix of what was written, never a whole header that is
                    # wrong: this is damage. Resync on the next header that holds.
                    nxt = _resync(buf, off + 1, size)
                    yield ("damage", Damage(str(path), off, nxt, "the record header fails its checksum"))
                    off = nxt
                    continue
                kind, rnd, n, crc = hdr
                end = off + _HEADER.size + n
                if end > size:
                    yield ("torn", off)  # a valid header whose payload runs past the end
                    return
                payload = bytes(buf[off + _HEADER.size:end])
                if zlib.crc32(payload) != crc:
                    yield ("damage", Damage(str(path), off, end, "the payload fails its checksum",
                                            int(rnd), int(kind)))
                else:
                    yield ("rec", off, kind, int(rnd), payload, end)
                off = end
        finally:
            buf.close()


def scan(path: str | os.PathLike) -> ScanResult:
    """Check every record's framing and checksums (payloads are not decoded)."""
    path = Path(path)
    size = path.stat().st_size if path.exists() else 0
    if size == 0:
        return ScanResult(0, 0, 0)
    end, n, damage = len(MAGIC), 0, []
    for item in _items(path):
        if item[0] == "torn":
            return ScanResult(item[1], size, n, damage)
        if item[0] == "damage":
            damage.append(item[1])
            end = item[1].end
        else:
            end, n = item[5], n + 1
    return ScanResult(end, size, n, damage)


def read_log(path: str | os.PathLike, kinds: tuple[int, ...] | None = None
             ) -> tuple[list[Record], list[Damage], int | None]:
    """(every intact record in order, the damage met, the offset of a torn tail or None)."""
    path = Path(path)
    recs: list[Record] = []
    damage: list[Damage] = []
    torn = None
    if not path.exists():
        return recs, damage, torn
    marks: list[tuple[int, int, int]] = []  # (offset, kind, round) of every intact record
    for item in _items(path):
        if item[0] == "torn":
            torn = item[1]
        elif item[0] == "damage":
            damage.append(item[1])
        else:
            _t, off, kind, rnd, payload, _end = item
            marks.append((off, kind, rnd))
            if kinds is not None and kind not in kinds:
                continue
            try:
                arrays = _decode(payload)
            except Exception as exc:  # the CRC held but the archive does not load: damage too
                damage.append(Damage(str(path), off, _end, f"the payload does not load ({exc})",
                                     rnd, kind))
                continue
            recs.append(Record(kind, rnd, arrays, off))
    return recs, [_attribute(d, marks) for d in damage], torn


def _attribute(d: Damage, marks: list[tuple[int, int, int]]) -> Damage:
    """A record whose header is damaged, named by the records around it where they leave one
    answer: a log is written in the order collected(t), committed(t), collected(t + 1), ... so
    the record after collected(t) is committed(t) and the one before committed(t) collected(t).
    (A damaged last commit is then known as the commit it is, and the round counts as done.)"""
    if d.round is not None or d.offset < len(MAGIC):
        return d
    prev = next((m for m in reversed(marks) if m[0] < d.offset), None)
    nxt = next((m for m in marks if m[0] >= d.end), None)
    after_prev = None if prev is None else (
        (COMMITTED, prev[2]) if prev[1] == COLLECTED else (COLLECTED, prev[2] + 1))
    before_nxt = None if nxt is None else (
        (COLLECTED, nxt[2]) if nxt[1] == COMMITTED else (COMMITTED, nxt[2] - 1))
    guess = {g for g in (after_prev, before_nxt) if g is not None}
    if len(guess) != 1:
        return d
    kind, rnd = guess.pop()
    if rnd < 0:
        return d
    return Damage(d.path, d.offset, d.end, d.reason, rnd, kind,
                  note="its header is damaged; round and kind from the records around it")


def read_records(path: str | os.PathLike, kinds: tuple[int, ...] | None = None,
                 strict_tail: bool = False, on_damage: str = "skip") -> Iterator[Record]:
    """Every intact record in order. A torn last record is skipped (`strict_tail`: raise);
    damage is skipped (the records after it are kept) or, `on_damage="raise"`, raises
    `LogDamaged` naming file, offset and round."""
    recs, damage, torn = read_log(path, kinds)
    if damage and on_damage == "raise":
        raise LogDamaged(str(damage[0]))
    if torn is not None and strict_tail:
        raise LogDamaged(f"{path}: torn record at byte {torn}")
    yield from recs


class ExperienceLog:
    """Appender of one cluster's log. Opening truncates a torn tail left by a crash.

    `fsync=True` (the default policy, `replay.log_fsync`) makes every append durable before it
    returns; `False` only flushes to the OS (survives a killed process, not a power cut).
    """

    def __init__(self, path: str | os.PathLike, fsync: bool = True):
        self.path = Path(path)
        self.fsync = bool(fsync)
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        res = scan(self.path)
        self.truncated_bytes = res.size - res.valid_end
        self.damage = res.damage  # kept in place: the records after it are intact
        # 0600: the log is the run's own (a new file; an older one keeps its mode).
        self._f = open(self.path, "r+b" if self.path.exists() else "w+b",  # noqa: SIM115
                       opener=lambda p, fl: os.open(p, fl, 0o600))
        if res.valid_end == 0:
            self._f.truncate(0)
            self._f.write(MAGIC)
        elif res.torn:
            self._f.truncate(res.valid_end)
        self._f.seek(0, os.SEEK_END)
        self._sync()

    def append(self, kind: int, round_: int, arrays: dict[str, np.ndarray]) -> int:
        """Append one record; returns its offset. Durable (per the fsync policy) on return."""
        payload = _encode(arrays)
        off = self._f.tell()
        try:
            self._f.write(_header(kind, round_, payload))
            generations.crash_point(f"explog/write header {KIND_NAMES[kind]}")
            self._f.write(payload)
            self._f.flush()
            generations.crash_point(f"explog/write payload {KIND_NAMES[kind]}")
            self._sync()
            generations.crash_point(f"explog/fsync {KIND_NAMES[kind]}")
        except OSError as exc:  # e.g. disk full: say which file (a write names none)
            raise OSError(exc.errno, exc.strerror, str(self.path)) from exc
        return off

    def _sync(self) -> None:
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> ExperienceLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
