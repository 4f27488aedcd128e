"""The C allocator's settings in fedhub's processes: big arrays reused, not mapped anew each time.

glibc's malloc serves a large request (above a threshold that starts at 128 KiB) with a fresh
`mmap` and returns it with `munmap` when freed, and gives free memory at the top of the heap
back to the kernel once it exceeds a trim threshold. A learner's update allocates tensors of
several MB every step, so the kernel maps, zero-fills and unmaps the same pages over and over:
a paper_kb trial at K = 64, b = 256 took 1.97 million page faults and 21 % of its CPU time in
the kernel. Raising both thresholds keeps such blocks in the heap for reuse (the same trial:
under 100 thousand faults, 0.77-0.83x the time, the same results bit for bit;
docs/benchmarks.md, "The allocator"). The cost is that a process keeps up to `TRIM_THRESHOLD` of freed memory instead
of returning it, which its own peak bounds: ~20 % more resident memory in total across many
processes (1,024 UAVs in 49 processes), hence `runtime.allocator: system` for memory-bound runs.

`tune(runtime.allocator)` is called where fedhub's work starts in a process: an actor process
and a Ray actor's host (the mode travels in the actor's spec), and `job.driver.init_system`
(the driver, with a local-mode run's actors, and every sweep trial). It does nothing with
`runtime.allocator: system`, off glibc, when the process's allocator was already configured
(any of glibc's `MALLOC_*_` variables or `GLIBC_TUNABLES` set), or with `FEDHUB_MALLOC=system`.
"""

from __future__ import annotations

import ctypes
import os
import platform

#: glibc's own ceiling for the mmap threshold on 64-bit systems (4 MiB x sizeof(long)).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Freed memory a process may keep at the top of its heap before returning it.
TRIM_THRESHOLD = 256 * 1024 * 1024
OPT_OUT = "FEDHUB_MALLOC"
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_",
                  "MALLOC_MMAP_MAX_", "GLIBC_TUNABLES")

MODES = ("reuse", "system")  # `runtime.allocator`

_state: str | None = None  # "tuned", or why not


def tune(mode: str = "reuse") -> str:
    """Decide once per process (the first call's mode holds for the process's life): with
    "reuse" set the thresholds, with "system" (`runtime.allocator`) change nothing. Returns
    "tuned" or the reason it did not."""
    global _state
    checked(mode)
    if _state is None:
        _state = "runtime.allocator=system" if mode == "system" else _apply()
    return _state


def checked(mode: str) -> str:
    """`mode` if it is one of `MODES` (a system checks it before any actor starts), else ValueError."""
    if mode not in MODES:
        raise ValueError(f"allocator mode must be one of {MODES}, got {mode!r}")
    return mode


def state() -> str | None:
    """What `tune` decided in this process (None: not called yet)."""
    return _state


def _apply() -> str:
    if os.environ.get(OPT_OUT, "").strip().lower() == "system":
        return f"{OPT_OUT}=system"
    given = [v for v in _USER_SETTINGS if v in os.environ]
    if given:
        return f"left as configured ({given[0]} is set)"
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "not glibc"
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return "no mallopt"
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)):
        return "mallopt refused"
    return "tuned"
