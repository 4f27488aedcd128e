"""What the tests share: the checkout's paths, reading a run dir, and one way to run a
subprocess that is always cleaned up (its own process group, killed with everything it started
when the test ends, fails or times out). `tests/conftest.py` turns these into fixtures."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from fedhub.journal import rundir

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SMOKE = CONFIGS / "smoke.yaml"
#: every shipped training config (not the sweep specs under configs/experiments, configs/sweeps)
SHIPPED_CONFIGS = sorted(CONFIGS.glob("*.yaml"))
FEDHUB = [sys.executable, "-m", "fedhub"]


def events(run_dir: rundir.PathLike, kind: str | None = None) -> list[dict]:
    """The run's events (of one kind, if given), through the run-dir reader."""
    return rundir.RunDir(run_dir).events(kind)


def rows(run_dir: rundir.PathLike, kind: str | None = None) -> list[dict]:
    """The run's metrics rows (of one kind, "cluster" or "global", if given)."""
    return rundir.RunDir(run_dir).rows(kind)


def kill_group(p: subprocess.Popen, timeout: float = 30) -> None:
    """SIGKILL `p`'s process group (it was started in its own session) and reap `p`."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout=timeout)


class Processes:
    """Subprocesses of one test, each in its own session; `close()` kills every group."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], **kw) -> subprocess.Popen:
        kw.setdefault("cwd", ROOT)
        p = subprocess.Popen(argv, start_new_session=True, **kw)
        self.procs.append(p)
        return p

    def fedhub(self, *args: str, **kw) -> subprocess.Popen:
        """Start `fedhub ARGS...` (the checkout's) in the background."""
        return self.start([*FEDHUB, *args], **kw)

    def run(self, argv: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
        """Run `argv` to completion (output captured as text); killed with its group if it
        outlives `timeout` (then `subprocess.TimeoutExpired` is raised)."""
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.PIPE)
        kw.setdefault("text", True)
        p = self.start(argv, **kw)
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill_group(p)
            raise
        return subprocess.CompletedProcess(argv, p.returncode, out, err)

    def close(self) -> None:
        for p in self.procs:
            kill_group(p)
        self.procs.clear()


def run_fedhub(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """`fedhub ARGS...` to completion, in its own process group, cleaned up on any outcome."""
    procs = Processes()
    try:
        return procs.run([*FEDHUB, *args], timeout=timeout, **kw)
    finally:
        procs.close()


def free_port() -> int:
    """A loopback TCP port nothing listens on (now)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_node_groups(procs: list[subprocess.Popen]) -> None:
    """Kill what a test started with `start_new_session` (e.g. `ray start --block`): each
    process group and all its descendants, by pid (a few Ray helpers leave the group)."""
    import psutil

    for p in reversed(procs):
        try:
            kids = psutil.Process(p.pid).children(recursive=True)
        except psutil.Error:
            kids = []
        try:
            os.killpg(p.pid, signal.SIGKILL)  # start_new_session: its pgid is its pid
        except ProcessLookupError:
            pass
        for k in kids:
            try:
                k.kill()
            except psutil.Error:
                pass
        p.wait(timeout=30)
        psutil.wait_procs(kids, timeout=10)


#: A sweep trial as short as a trial can be (the study tests' base `set`).
TINY_SET = {"run.rounds": 3, "protocol.eval_every": 3, "protocol.diag_every": 3,
            "replay.log_experience": False}


def write_spec(path: Path, **over) -> Path:
    """A sweep spec over the smoke config (two trials of TINY_SET), `over` replacing its keys."""
    import yaml

    data = {"name": "t", "base": str(SMOKE), "set": dict(TINY_SET),
            "grid": {"protocol.b": [8, 16]}, "seeds": [0]} | over
    path.write_text(yaml.safe_dump(data))
    return path
