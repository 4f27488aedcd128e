"""The suite's shared ground (paths and helpers are in `support.py`) and its safety net.

Fixtures: `procs` (subprocesses of a test, killed with their groups at its end), `smoke_run`
(one local-mode run of configs/smoke.yaml for the whole session, read-only: tests that change a
run dir make their own). The last fixture is the net: no test may leave a process behind.
Individual tests clean up their own processes; this hook makes a leak visible instead of silent.
"""

from __future__ import annotations

import os
import shutil

import psutil
import pytest
import support

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def procs():
    """`support.Processes` of this test: `procs.fedhub(...)`, `procs.run(...)`; all killed after."""
    p = support.Processes()
    yield p
    p.close()


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """A finished local-mode run of configs/smoke.yaml (6 rounds), shared by the session. Read
    it, never change it: copy it (`smoke_copy`) to damage or resume it."""
    from fedhub import config
    from fedhub.job import driver

    run_dir = tmp_path_factory.mktemp("smoke-run")
    driver.train(config.load(support.SMOKE, ["runtime.mode=local"]), run_dir)
    return run_dir


@pytest.fixture
def smoke_copy(smoke_run, tmp_path):
    """A private copy of `smoke_run`, to damage, resume or verify destructively."""
    dst = tmp_path / "smoke-copy"
    shutil.copytree(smoke_run, dst)
    return dst


@pytest.fixture(scope="session", autouse=True)
def _no_leftover_processes():
    yield
    me = psutil.Process()
    leftovers = [p for p in me.children(recursive=True) if p.is_running()]
    names = []
    for p in leftovers:  # read names before killing: a killed helper has none left to read
        try:
            names.append(f"{p.pid}:{' '.join(p.cmdline())[:80]}")
        except psutil.Error:
            names.append(str(p.pid))
    for p in leftovers:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(leftovers, timeout=5)
    # Forkserver/resource-tracker helpers of multiprocessing are expected to linger until exit.
    real = [n for n in names if "forkserver" not in n and "resource_tracker" not in n]
    if real:
        print(f"\nconftest: killed leftover processes: {real}")
