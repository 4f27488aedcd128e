"""One commit protocol for everything durable in a run dir: generations, never files in place.

A durable thing (the global server's per-round state, a checkpoint, a cluster head's buffer
snapshot, a metadata file such as `summary.json`) is never changed in place, file by file. A
new *generation* is written aside under a temporary name, its files and its folder are fsynced,
and it becomes current by **one atomic step**: the rename of the folder (or of the single file)
to its final name, followed by an fsync of the parent folder. Until that rename every reader
sees the previous generation, after it the new one; older generations are removed only once the
new one is current. Readers take the newest *complete* generation: a folder generation is
complete when its files match its `manifest.json` (sizes and sha256), so a generation damaged
later (a flipped byte) is skipped, never half-used.

Writers call `commit_dir` (a folder under a final name, e.g. `checkpoints/round-000009/`),
`Series.commit` (numbered generations of one thing, e.g. `state/g-00000042/`) or `commit_file`
(one file, e.g. `summary.json`). Nothing else in fedhub renames durable files.

**Crash points.** Every step of every commit calls `crash_point("<thing>/<step>")`, e.g.
`state/write global.npz`, `state/fsync files`, `state/rename`, `checkpoint/prune`. A test (or
`ops/crash_points.py`) makes the writer die at one of them: in process with `set_hook`, or in
any process of a run through the environment:

    FEDHUB_CRASH_AT="state/rename#3:exit"   the 3rd time this process reaches the point, _exit
    FEDHUB_CRASH_AT="state/rename:stop"     write the marker, then SIGSTOP itself (the test
                                            SIGKILLs it from outside)
    FEDHUB_CRASH_ONCE=/path/marker          fire once per run: the first process to fire creates
                                            the marker (O_EXCL, holding its pid); later ones skip
    FEDHUB_CRASH_TRACE=/path/trace          append every point reached ("<point>\t<pid>" lines):
                                            the enumeration of a run's durable write steps

Actions: `exit` (`os._exit(CRASH_EXIT)`), `stop` (SIGSTOP self), `raise` (`CrashInjected`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

from fedhub.runtime import runlog

__all__ = ["CRASH_AT", "CRASH_EXIT", "CRASH_ONCE", "CRASH_TRACE", "MANIFEST", "CrashInjected",
           "Series", "check_manifest", "commit_dir", "commit_file", "crash_point", "fsync_dir",
           "remove", "set_hook", "sweep"]

CRASH_AT = "FEDHUB_CRASH_AT"
CRASH_ONCE = "FEDHUB_CRASH_ONCE"
CRASH_TRACE = "FEDHUB_CRASH_TRACE"
#: The exit code of a process killed by an `exit` crash point (as a SIGKILLed one: no cleanup).
CRASH_EXIT = 86
MANIFEST = "manifest.json"

#: A file's content: bytes, or a function that writes it to an open binary file (streaming).
Content = bytes | Callable[[BinaryIO], None]


class CrashInjected(BaseException):
    """Raised by a `raise` crash point (a BaseException: no `except Exception` swallows it)."""


# ---- crash points ------------------------------------------------------------------------------

_hook: Callable[[str], None] | None = None
_counts: dict[str, int] = {}


def set_hook(fn: Callable[[str], None] | None) -> Callable[[str], None] | None:
    """Install an in-process callback called with every crash point's name (None: remove);
    returns the previous one."""
    global _hook
    prev, _hook = _hook, fn
    return prev


def crash_point(point: str) -> None:
    """A step of a durable write: the place a crash test may kill the writer."""
    if _hook is not None:
        _hook(point)
    trace = os.environ.get(CRASH_TRACE)
    if trace:
        with open(trace, "a") as f:
            f.write(f"{point}\t{os.getpid()}\n")
    spec = os.environ.get(CRASH_AT)
    if spec:
        _fire_from_env(spec, point)


def _fire_from_env(spec: str, point: str) -> None:
    where, _, action = spec.rpartition(":") if ":" in spec else (spec, "", "exit")
    name, _, nth = where.partition("#")
    if name != point:
        return
    _counts[point] = _counts.get(point, 0) + 1
    if _counts[point] != (int(nth) if nth else 1):
        return
    once = os.environ.get(CRASH_ONCE)
    if once:
        try:
            fd = os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
        except FileExistsError:
            return  # another process (an earlier incarnation) fired it already
        os.write(fd, f"{os.getpid()} {point}\n".encode())
        os.fsync(fd)
        os.close(fd)
    if action == "stop":
        os.kill(os.getpid(), signal.SIGSTOP)  # the test SIGKILLs us from outside
        return
    if action == "raise":
        raise CrashInjected(point)
    os._exit(CRASH_EXIT)


# ---- primitives --------------------------------------------------------------------------------


def fsync_dir(d: str | os.PathLike) -> None:
    """Make a folder's entries (a rename, a new file) durable."""
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: Path, content: Content) -> None:
    with open(path, "wb") as f:
        if callable(content):
            content(f)
        else:
            f.write(content)
        f.flush()
        os.fsync(f.fileno())


def _tmp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def remove(p: Path) -> None:
    """Remove an old generation: renamed aside first (one atomic step, so no reader ever meets
    it half deleted), then deleted; a crash in between leaves a leftover that `sweep` removes."""
    if not p.exists():
        return
    aside = p.with_name(f".{p.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        os.rename(p, aside)
    except OSError:
        return
    shutil.rmtree(aside, ignore_errors=True) if aside.is_dir() else aside.unlink(missing_ok=True)


def _writer_gone(name: str) -> bool:
    """Whether the process that made the leftover `name` (`...tmp-<pid>-<nonce>`) is gone."""
    for mark in (".tmp-", ".old-"):
        if mark in name:
            try:
                pid = int(name.rsplit(mark, 1)[1].split("-")[0])
            except (IndexError, ValueError):
                return True
            if pid == os.getpid():
                return True  # this process writes one commit at a time: an earlier one of ours
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            except PermissionError:
                return False
            return False
    return False


def sweep(parent: Path, name: str | None = None) -> None:
    """Remove leftovers of commits in `parent` that a crash interrupted: temporaries, and old
    generations set aside by a replacing commit or a prune; those of `name` whoever made them
    (one writer per thing), the others only when the process that made them is gone."""
    if not parent.is_dir():
        return
    for p in parent.glob(".*"):
        if ".tmp-" not in p.name and ".old-" not in p.name:
            continue
        if (name is not None and p.name.startswith(f".{name}.")) or _writer_gone(p.name):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    p.unlink()


def commit_file(path: str | os.PathLike, content: Content, thing: str = "meta") -> None:
    """One file as a generation: written under a temporary name, fsynced, renamed over `path`,
    the folder fsynced. A reader sees the old file or the new one, never half."""
    path = Path(path)
    sweep(path.parent, path.name)  # a commit of this file a crash interrupted (one writer each)
    tmp = _tmp_name(path)
    try:
        with runlog.naming_errors(path):  # a full disk says which file it stopped
            crash_point(f"{thing}/begin")
            _write(tmp, content)
            crash_point(f"{thing}/write")
            os.replace(tmp, path)
            crash_point(f"{thing}/rename")
            fsync_dir(path.parent)
            crash_point(f"{thing}/fsync dir")
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


# ---- manifests: what "complete" means for a folder -----------------------------------------------


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_of(d: Path, names: Iterable[str], extra: dict | None = None) -> bytes:
    files = {n: {"bytes": (d / n).stat().st_size, "sha256": _sha256(d / n)} for n in names}
    return json.dumps({"files": files, **(extra or {})}, indent=1).encode()


def check_manifest(d: str | os.PathLike) -> list[str]:
    """What is wrong with folder `d` against its manifest (empty: complete)."""
    d = Path(d)
    try:
        man = json.loads((d / MANIFEST).read_text())
    except (OSError, ValueError):
        man = None
    if not isinstance(man, dict) or not isinstance(man.get("files"), dict):
        return [f"{MANIFEST} missing or unreadable (the folder was not completed)"]
    problems = []
    for name, rec in man["files"].items():
        p = d / name
        if not p.is_file():
            problems.append(f"{name}: missing")
        elif p.stat().st_size != rec.get("bytes"):
            problems.append(f"{name}: {p.stat().st_size} bytes, the manifest says {rec.get('bytes')}")
        elif _sha256(p) != rec.get("sha256"):
            problems.append(f"{name}: checksum differs from the manifest (damaged)")
    return problems


# ---- folder generations --------------------------------------------------------------------------


def _write_aside(final: Path, files: dict[str, Content], thing: str, extra: dict | None) -> Path:
    """Steps 1-4 of a folder commit: the new generation, complete and durable, under a
    temporary name beside `final`."""
    final.parent.mkdir(parents=True, exist_ok=True)
    sweep(final.parent, final.name)
    crash_point(f"{thing}/begin")
    tmp = _tmp_name(final)
    tmp.mkdir()
    for name, content in files.items():
        with runlog.naming_errors(final / name):  # an I/O error names the file of the new generation
            _write(tmp / name, content)  # each file fsynced as it is closed
        crash_point(f"{thing}/write {name}")
    with runlog.naming_errors(final / MANIFEST):
        (tmp / MANIFEST).write_bytes(manifest_of(tmp, files, extra))
        crash_point(f"{thing}/write {MANIFEST}")
        with open(tmp / MANIFEST, "rb") as f:
            os.fsync(f.fileno())
        crash_point(f"{thing}/fsync {MANIFEST}")
        fsync_dir(tmp)
    crash_point(f"{thing}/fsync folder")
    return tmp


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> None:
    """Swap the names of `a` and `b` atomically (Linux renameat2 RENAME_EXCHANGE)."""
    import ctypes
    import ctypes.util

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        raise OSError("renameat2 is not available: cannot replace a generation atomically")
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE): {os.strerror(err)}")


def commit_dir(final: str | os.PathLike, files: dict[str, Content], thing: str = "folder",
               extra: dict | None = None) -> Path:
    """A folder of `files` (plus their `manifest.json`) as one generation under the name
    `final`. If `final` exists (the same generation written again), the new folder and the old
    one swap names in one atomic step, and the old one is removed only after that."""
    final = Path(final)
    tmp = _write_aside(final, files, thing, extra)
    try:
        if final.exists():
            # One atomic step here too: the two folders swap names (renameat2 RENAME_EXCHANGE);
            # the old generation then sits under the temporary name and is removed below.
            _exchange(tmp, final)
            crash_point(f"{thing}/exchange")
            fsync_dir(final.parent)
            crash_point(f"{thing}/fsync parent")
            shutil.rmtree(tmp, ignore_errors=True)
            sweep(final.parent, final.name)
            return final
        os.rename(tmp, final)  # the one atomic step
        crash_point(f"{thing}/rename")
        fsync_dir(final.parent)
        crash_point(f"{thing}/fsync parent")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    sweep(final.parent, final.name)
    return final


class Series:
    """Numbered generations of one durable thing: `root/<prefix><seq>/`, the newest complete one
    current, the newest `keep` kept (the previous stays until the next is complete)."""

    def __init__(self, root: str | os.PathLike, thing: str, keep: int = 2, prefix: str = "g-"):
        self.root, self.thing, self.keep, self.prefix = Path(root), thing, max(1, int(keep)), prefix

    def generations(self) -> list[tuple[int, Path]]:
        """Every generation folder (complete or not), oldest first."""
        out = []
        if self.root.is_dir():
            for p in self.root.glob(f"{self.prefix}*"):
                try:
                    out.append((int(p.name[len(self.prefix):]), p))
                except ValueError:
                    continue
        return sorted(out)

    def newest(self) -> Path | None:
        """The newest complete generation (None: nothing was ever committed, or all damaged)."""
        for _seq, p in reversed(self.generations()):
            if p.is_dir() and not check_manifest(p):
                return p
        return None

    def damaged(self) -> list[str]:
        """Problems of every generation that is not complete."""
        return [f"{p}: {msg}" for _s, p in self.generations() for msg in check_manifest(p)]

    def commit(self, files: dict[str, Content], extra: dict | None = None) -> Path:
        """Write a new generation (seq = newest + 1), make it current, then prune."""
        gens = self.generations()
        seq = gens[-1][0] + 1 if gens else 0
        final = self.root / f"{self.prefix}{seq:08d}"
        self.root.mkdir(parents=True, exist_ok=True)
        sweep(self.root)  # leftovers of a commit a crash interrupted
        tmp = _write_aside(final, files, self.thing, {"generation": seq, **(extra or {})})
        try:
            os.rename(tmp, final)  # the one atomic step
            crash_point(f"{self.thing}/rename")
            fsync_dir(self.root)
            crash_point(f"{self.thing}/fsync parent")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for _s, old in self.generations()[:-self.keep]:
            remove(old)
        crash_point(f"{self.thing}/prune")
        return final
