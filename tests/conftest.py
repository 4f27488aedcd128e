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


def pytest_collection_modifyitems(config, items):
    """Tests that share a module-scoped fixture go to one xdist worker (`--dist loadgroup`, set
    in pyproject.toml), so the fixture - often a whole training run - is built once, not once
    per worker that happens to draw one of its tests. One group per fixture param (per world,
    per config), so the params of one fixture still spread over the workers. Easy to overlook:
    with plain `--dist load` a module fixture is silently rebuilt on every worker."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        callspec = getattr(item, "callspec", None)
        shared = []
        for name, defs in sorted(info.name2fixturedefs.items()):
            if defs and defs[-1].scope in ("module", "class", "package"):
                param = callspec.params.get(name) if callspec is not None else None
                shared.append(name if param is None else f"{name}={param}")
        if shared:  # no "]" or "@" in a group name: xdist would not read it as one
            group = f"{item.path.name}:{','.join(shared)}".replace("]", ")").replace("@", "_")
            item.add_marker(pytest.mark.xdist_group(group))
    # Files with `slow` tests (10-25 s each) start first, whole files in their own order (so a
    # module fixture is still built once): otherwise the alphabet leaves test_worlds_system's
    # for last and one worker finishes them while the other idles.
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)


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
