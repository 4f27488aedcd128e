"""The durable experience log: records round-trip, a torn tail is tolerated, damage is named."""

from __future__ import annotations

import numpy as np
import pytest

from fedhub.journal import explog


def _rows(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"obs": rng.normal(size=(n, 4)).astype(np.float32), "action": rng.integers(0, 5, n),
            "episode_id": np.arange(n, dtype=np.int64), "t": np.arange(n, dtype=np.int32)}


def _write(path, rounds=3):
    with explog.ExperienceLog(path, fsync=False) as log:
        for t in range(rounds):
            log.append(explog.COLLECTED, t, _rows(8, t))
            log.append(explog.COMMITTED, t, {"indices": np.arange(6).reshape(2, 3) + t,
                                           "td_abs": np.ones((2, 3), np.float32)})


def test_records_round_trip_in_order(tmp_path):
    p = tmp_path / "experience.log"
    _write(p)
    recs = list(explog.read_records(p))
    assert [(r.kind, r.round) for r in recs] == [(k, t) for t in range(3) for k in (1, 2)]
    np.testing.assert_array_equal(recs[2].arrays["obs"], _rows(8, 1)["obs"])
    assert [r.round for r in explog.read_records(p, kinds=(explog.COMMITTED,))] == [0, 1, 2]


def test_every_torn_tail_is_tolerated_and_truncated_on_reopen(tmp_path):
    # Prepare: a whole log, then every prefix that cuts into the last record
    p = tmp_path / "whole.log"
    _write(p, rounds=2)
    data = p.read_bytes()
    last = list(explog.read_records(p))[-1].offset
    for cut in range(last + 1, len(data), 7):
        q = tmp_path / f"cut-{cut}.log"
        q.write_bytes(data[:cut])
        # Execute / Assert: the reader sees every intact record and stops at the torn one
        assert len(list(explog.read_records(q))) == 3
        assert explog.scan(q).torn
        with pytest.raises(explog.LogDamaged):
            list(explog.read_records(q, strict_tail=True))
        # Reopening for append cuts the torn bytes, and new records follow the intact ones
        with explog.ExperienceLog(q, fsync=False) as log:
            assert log.truncated_bytes == cut - last
            log.append(explog.COMMITTED, 1, {"indices": np.zeros((1, 1), np.int64)})
        assert [(r.kind, r.round) for r in explog.read_records(q)][-2:] == [(1, 1), (2, 1)]
        assert not explog.scan(q).torn


def test_a_flipped_payload_byte_is_named_and_the_records_after_it_are_kept(tmp_path):
    # Prepare: a byte of the second record's payload (round 0's commit) flipped
    p = tmp_path / "x.log"
    _write(p, rounds=3)
    recs = list(explog.read_records(p))
    data = bytearray(p.read_bytes())
    data[recs[1].offset + 40] ^= 0xFF
    p.write_bytes(bytes(data))
    # Execute
    kept, damage, torn = explog.read_log(p)
    # Assert: the damage names file, offset, round and kind; every later record is intact
    assert [(r.kind, r.round) for r in kept] == [(1, 0), (1, 1), (2, 1), (1, 2), (2, 2)]
    assert torn is None and len(damage) == 1
    d = damage[0]
    assert (d.offset, d.round, d.kind) == (recs[1].offset, 0, explog.COMMITTED)
    assert "x.log" in str(d) and f"byte {recs[1].offset}" in str(d) and "round 0" in str(d)
    with pytest.raises(explog.LogDamaged, match=f"byte {recs[1].offset}, round 0"):
        list(explog.read_records(p, on_damage="raise"))
    # Reopening for append keeps the damage and everything after it (no truncation)
    with explog.ExperienceLog(p, fsync=False) as log:
        assert log.truncated_bytes == 0 and len(log.damage) == 1
        log.append(explog.COLLECTED, 3, _rows(2, 3))
    assert [r.round for r in explog.read_records(p)][-1] == 3


@pytest.mark.parametrize("field_offset", [4, 8, 16, 24, 28])
def test_a_flipped_header_byte_is_damage_and_the_reader_resyncs(tmp_path, field_offset):
    # Prepare: a flip in the kind, round, length, payload-crc or header-crc field of round 1's
    # collected record (the old format silently dropped or misplaced such a round)
    p = tmp_path / "h.log"
    _write(p, rounds=3)
    recs = list(explog.read_records(p))
    data = bytearray(p.read_bytes())
    data[recs[2].offset + field_offset] ^= 0x01
    p.write_bytes(bytes(data))
    # Execute
    kept, damage, torn = explog.read_log(p)
    # Assert: that one record is named damaged (offset; its round and kind from the records
    # around it, its header being what broke), and every other record, before and after it, is read
    assert [(r.kind, r.round) for r in kept] == [(1, 0), (2, 0), (2, 1), (1, 2), (2, 2)]
    assert len(damage) == 1 and damage[0].offset == recs[2].offset
    assert (damage[0].kind, damage[0].round) == (explog.COLLECTED, 1)
    assert "round 1 (collected record), its header is damaged" in str(damage[0])
    assert damage[0].end == recs[3].offset and torn is None


@pytest.mark.parametrize("which", range(6))
def test_a_record_whose_header_is_damaged_is_named_by_the_records_around_it(tmp_path, which):
    # Prepare: the header CRC of one record flipped, first and last included (a damaged last
    # commit must still say which round it committed: the run's resume depends on it)
    p = tmp_path / "h.log"
    _write(p, rounds=3)
    recs = list(explog.read_records(p))
    data = bytearray(p.read_bytes())
    data[recs[which].offset + 28] ^= 0x01
    p.write_bytes(bytes(data))
    # Execute
    _kept, damage, _torn = explog.read_log(p)
    # Assert
    assert [(d.kind, d.round) for d in damage] == [(recs[which].kind, recs[which].round)]


def test_two_damaged_headers_in_a_row_stay_unnamed(tmp_path):
    # Negative control: one span over two records leaves two answers, so none is guessed
    p = tmp_path / "h.log"
    _write(p, rounds=3)
    recs = list(explog.read_records(p))
    data = bytearray(p.read_bytes())
    for r in recs[2:4]:
        data[r.offset + 28] ^= 0x01
    p.write_bytes(bytes(data))
    _kept, damage, _torn = explog.read_log(p)
    assert len(damage) == 1 and damage[0].round is None and damage[0].end == recs[4].offset


def test_a_damaged_file_magic_is_named_and_every_record_kept(tmp_path):
    # Prepare: one byte of the magic flipped
    p = tmp_path / "m.log"
    _write(p, rounds=2)
    data = bytearray(p.read_bytes())
    data[3] ^= 0x01
    p.write_bytes(bytes(data))
    # Execute
    kept, damage, _torn = explog.read_log(p)
    with explog.ExperienceLog(p, fsync=False) as log:
        log.append(explog.COLLECTED, 2, _rows(2, 2))
    # Assert: named, not a foreign file; nothing lost; the log still takes appends
    assert len(kept) == 4 and len(damage) == 1 and damage[0].offset == 0
    assert "the file magic is damaged" in str(damage[0]) and "m.log" in str(damage[0])
    assert [r.round for r in explog.read_records(p)] == [0, 0, 1, 1, 2]


@pytest.mark.parametrize("zeroed", [24, 40, 4096])  # the first header; a dead sector
def test_a_bad_magic_and_more_damage_after_it_resync_on_the_next_record(tmp_path, zeroed):
    p = tmp_path / "m.log"
    with explog.ExperienceLog(p, fsync=False) as log:
        for t in range(4):
            log.append(explog.COLLECTED, t, _rows(t, 40))
            log.append(explog.COMMITTED, t, {"indices": np.arange(4)})
    offsets = [r.offset for r in explog.read_records(p)]
    data = bytearray(p.read_bytes())
    data[:zeroed] = bytes(zeroed)
    p.write_bytes(bytes(data))
    # Execute
    kept, damage, _torn = explog.read_log(p)
    # Assert: one damage from byte 0 to the first record that holds; every record after it kept
    first = min(o for o in offsets if o >= zeroed)
    assert [r.offset for r in kept] == [o for o in offsets if o >= first]
    assert len(damage) == 1 and (damage[0].offset, damage[0].end) == (0, first)
    assert "file magic is damaged" in str(damage[0])


def test_a_bad_magic_without_a_record_after_it_is_not_a_log(tmp_path):
    p = tmp_path / "bad.log"
    p.write_bytes(b"NOTALOG!" + bytes(64))
    with pytest.raises(explog.LogFormatError, match="bad file magic"):
        list(explog.read_records(p))


def test_a_log_of_the_old_format_is_a_clear_error(tmp_path):
    p = tmp_path / "old.log"
    p.write_bytes(b"FHXLOG1\n" + b"REC1" + bytes(24))
    with pytest.raises(explog.LogFormatError, match="format 1"):
        list(explog.read_records(p))
    with pytest.raises(explog.LogFormatError, match="old.log"):
        explog.ExperienceLog(p, fsync=False)


def test_not_a_log_is_damage(tmp_path):
    p = tmp_path / "bad.log"
    p.write_bytes(b"PK\x03\x04 something else entirely")
    with pytest.raises(explog.LogDamaged, match="bad.log"):
        list(explog.read_records(p))


def test_fsync_policy_syncs_each_append(tmp_path, monkeypatch):
    # Prepare: count fsync calls
    calls = []
    monkeypatch.setattr(explog.os, "fsync", lambda fd: calls.append(fd))
    with explog.ExperienceLog(tmp_path / "a.log", fsync=True) as log:
        n0 = len(calls)
        log.append(explog.COLLECTED, 0, _rows(2, 0))
        assert len(calls) == n0 + 1
    with explog.ExperienceLog(tmp_path / "b.log", fsync=False) as log:
        log.append(explog.COLLECTED, 0, _rows(2, 0))
    assert len(calls) == n0 + 1  # the flush-only policy never syncs


def test_records_are_stored_uncompressed_and_deflated_ones_still_read(tmp_path, monkeypatch):
    import io
    import zipfile

    # Prepare: one record as earlier versions wrote it (deflated npz), then one as now
    path = tmp_path / "experience.log"

    def deflated(arrays):
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()

    with monkeypatch.context() as m:
        m.setattr(explog, "_encode", deflated)
        with explog.ExperienceLog(path) as log:
            log.append(explog.COLLECTED, 0, _rows(64, 0))
    with explog.ExperienceLog(path) as log:
        log.append(explog.COLLECTED, 1, _rows(64, 1))
    # Execute
    recs = explog.read_log(path)
    recs = recs[0] if isinstance(recs, tuple) else recs
    # Assert: both read back exactly; the new one's members are stored, not deflated
    assert [r.round for r in recs] == [0, 1]
    for r, seed in zip(recs, (0, 1), strict=True):
        want = _rows(64, seed)
        assert all(np.array_equal(r.arrays[k], want[k]) for k in want)
    raw = path.read_bytes()
    for r, kind in zip(recs, (zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED), strict=True):
        end = recs[1].offset if r is recs[0] else len(raw)
        start = raw.index(b"PK", r.offset)
        with zipfile.ZipFile(io.BytesIO(raw[start:end])) as z:
            assert {i.compress_type for i in z.infolist()} == {kind}
