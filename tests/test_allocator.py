"""The allocator settings of fedhub's processes (fedhub.runtime.allocator): big blocks reused."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from fedhub import runtime as rt
from fedhub.runtime.testing import Counter

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="the settings are glibc's")

# 40 times: three 4 MiB arrays at once, then all freed (as a step's temporaries are); count the
# page faults it costs. glibc's default gives the heap's freed top back once it exceeds twice
# the largest block seen, so every step maps its blocks anew.
PROBE = """
import json, resource, numpy as np
from fedhub.runtime import allocator
state = allocator.tune()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(40):
    a = [np.ones(1 << 20, np.float32) for _ in range(3)]
    del a
print(json.dumps({"state": state, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0}))
"""


def probe(**env) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "FEDHUB_MALLOC")}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True,
                         text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_big_blocks_are_reused_once_tuned_and_mapped_anew_without():
    # Act
    tuned, system = probe(), probe(FEDHUB_MALLOC="system")
    # Assert: 1,024 pages a block; untuned, at least one of the three is mapped anew each step
    assert tuned["state"] == "tuned" and tuned["faults"] < 8_000
    assert system["state"] == "FEDHUB_MALLOC=system" and system["faults"] > 25_000


@glibc
def test_an_allocator_the_user_configured_is_left_alone():
    # Act
    mine = probe(MALLOC_TRIM_THRESHOLD_="131072")
    tunables = probe(GLIBC_TUNABLES="glibc.malloc.trim_threshold=131072")
    # Assert
    assert mine["state"] == "left as configured (MALLOC_TRIM_THRESHOLD_ is set)"
    assert tunables["state"] == "left as configured (GLIBC_TUNABLES is set)"
    assert mine["faults"] > 25_000  # glibc's behaviour, as the user set it


@glibc
@pytest.mark.parametrize(("mode", "expected"), [("reuse", "tuned"),
                                                ("system", "runtime.allocator=system")])
def test_an_actor_process_takes_the_runs_allocator_mode(tmp_path, mode, expected):
    # Prepare
    with rt.init(tmp_path / "run", mode="process", heartbeat_interval=0.5,
                 allocator=mode) as system:
        h = system.spawn(Counter, name="c0")
        # Act
        state = rt.get(h.allocator_state.remote(), timeout=60)
    # Assert (the forkserver it came from never tunes: the child did, or left it)
    assert state == expected


@glibc
def test_the_system_mode_leaves_the_defaults_and_a_bad_mode_is_refused():
    # Act
    out = subprocess.run([sys.executable, "-c", PROBE.replace("allocator.tune()",
                                                              "allocator.tune('system')")],
                         capture_output=True, text=True, timeout=120, check=True)
    system = json.loads(out.stdout.strip().splitlines()[-1])
    # Assert
    assert system["state"] == "runtime.allocator=system" and system["faults"] > 25_000
    from fedhub.runtime import allocator
    with pytest.raises(ValueError, match="allocator mode"):
        allocator.tune("fast")


def test_a_system_refuses_an_unknown_mode_before_it_starts(tmp_path):
    # Act / Assert
    with pytest.raises(ValueError, match="allocator mode must be one of"):
        rt.init(tmp_path / "run", mode="process", allocator="fast")
    assert not (tmp_path / "run").exists()  # nothing was set up
