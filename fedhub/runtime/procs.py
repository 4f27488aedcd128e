"""What /proc says about a process of this machine: its state and CPU time (liveness judged
fairly, `supervisor`, `ray_backend`) and its identity (a pid and its start time name one
process, whatever later reuses the pid: how ray mode sees a local actor's death at once)."""

from __future__ import annotations

import os
import signal

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

#: Whether this machine has a Linux-style /proc (without it: no process identities, and
#: liveness is heartbeats and probes only).
HAVE_PROC = os.path.isfile("/proc/self/stat")


def _stat_fields(pid: int | None) -> list[bytes] | None:
    """The fields of /proc/<pid>/stat after the command name (field 3 on), or None."""
    if not pid:
        return None
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError, ValueError):
        return None


def proc_state(pid: int | None) -> tuple[str | None, float | None]:
    """(state letter, user+system CPU seconds) of a process from /proc; (None, None) if unknown
    (no /proc: then liveness is heartbeats only)."""
    fields = _stat_fields(pid)
    if fields is None or len(fields) < 13:
        return None, None
    return fields[0].decode(), (int(fields[11]) + int(fields[12])) / _CLK_TCK


def proc_start(pid: int | None) -> int | None:
    """The start time (clock ticks after boot) of process `pid` while it lives; None once it
    is gone or a zombie (or without /proc). With the pid it identifies the process: a later
    process given the same pid has another start time."""
    fields = _stat_fields(pid)
    if fields is None or len(fields) < 20 or fields[0] in (b"Z", b"X"):
        return None
    return int(fields[19])


def kill_pid(pid: int | None, sig=signal.SIGKILL) -> None:
    """Send `sig` to `pid` if it exists."""
    if pid:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass
