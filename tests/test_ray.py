"""Ray mode (fedhub/runtime/ray_backend.py): the runtime's API on Ray actors.

Ray is in the dev extra: these tests run in `make test` (no skip). They share one local Ray
instance (~6 s to start and stop here), and each test gets a system of its own on it, with its
own namespace, as runs that join a cluster do; a run that starts and stops its own instance,
the same metrics as local mode and `--mode ray` without Ray are in tests/test_ray_job.py, the
multi-node test in tests/test_ray_multinode.py.
"""

import json
import os
import re
import shutil
import signal
import tempfile
import time

import numpy as np
import psutil
import pytest
import ray

from fedhub import runtime as rt
from fedhub.runtime.testing import BadInit, Counter, Relay


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for this module's tests, started as `RaySystem` starts its own
    (2 CPUs, no dashboard, a short private temp dir, one thread per BLAS) and stopped after."""
    temp = tempfile.mkdtemp(prefix="fhray-")
    env = {k: os.environ.get(k, "1") for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                               "MKL_NUM_THREADS")}
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             _temp_dir=temp, runtime_env={"env_vars": env})
    try:
        yield
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture
def system(ray_instance, tmp_path, request):
    s = rt.init(tmp_path / "run", mode="ray", heartbeat_interval=0.1)
    request.addfinalizer(s.close)
    assert not s.owns_ray  # the module's instance: closing the system leaves it running
    return s


def test_ray_mode_runtime_api(system, tmp_path):
    # Prepare
    c = system.spawn(Counter, name="c0", args=(1,),
                     restart=rt.Restart(intensity=1, period=60, on_restart="on_restart"))
    relay = system.spawn(Relay, name="relay", args=([c],), labels={"role": "relay"})
    big = np.arange(300_000, dtype=np.int64)  # 2.4 MB: goes through Ray's object store
    # Execute / Assert: calls, in order; arrays both ways; errors as values; tell.
    assert rt.get([c.add.remote(2), c.add.remote(3)], timeout=30) == [3, 6]
    assert rt.get(c.sum_array.remote(big), timeout=30) == float(big.sum())
    back = rt.get(c.echo.remote({"x": big, "s": "y"}), timeout=30)
    assert back["s"] == "y" and np.array_equal(back["x"], big) and back["x"].dtype == np.int64
    # small arrays before and after big ones, same-sized ones among them: each arrives as sent
    mixed = [np.full(8, 1.0), np.arange(60_000, dtype=np.int32), np.arange(20_000) * 2.0,
             big, np.full(8, 2.0), -big, np.arange(3, dtype=np.int8)]
    back = rt.get(c.echo.remote(mixed), timeout=30)
    assert len(back) == len(mixed) and all(
        np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(back, mixed, strict=True))
    c.note.tell("told")
    assert rt.get(c.get_log.remote(), timeout=30) == [2, 3, "told"]
    with pytest.raises(rt.RemoteError, match="boom"):
        rt.get(c.fail.remote("boom"), timeout=30)
    with pytest.raises(TypeError, match="remote"):
        c.add(1)
    ready, pending = rt.wait([c.sleep.remote(0.0), c.sleep.remote(2)], timeout=30, num_returns=1)
    assert len(ready) == 1 and len(pending) == 1
    # Handles passed to another actor work there (actor -> actor calls).
    assert rt.get(relay.add_via.remote(c, 1), timeout=30) == 7
    # The table and actors.json: pid, labels, the Ray node.
    rows = {r["name"]: r for r in json.loads((tmp_path / "run" / "actors.json").read_text())}
    assert rows["relay"]["labels"] == {"role": "relay"} and rows["c0"]["state"] == "alive"
    assert psutil.pid_exists(system.pid("c0")) and system.actors()[0]["node"]

    # A kill mid-call: the pending call fails with ActorDiedError, the actor restarts by policy
    # (on_restart called with the restart count), the events say so.
    old = system.pid("c0")
    with system.subscribe(["call_started", "actor_died", "actor_restarted",
                           "actor_gave_up"]) as events:
        fut = c.block.remote(60)
        events.wait_for("call_started", timeout=30, actor="c0")  # rt.emit from inside an actor
        system.kill("c0")
        with pytest.raises(rt.ActorDiedError, match="c0"):
            rt.get(fut, timeout=30)
        died = events.wait_for("actor_died", timeout=30, name="c0")
        back = events.wait_for("actor_restarted", timeout=60, name="c0")
        assert died["pid"] == old and died["reason"] == "killed (system.kill)"
        assert back["pid"] != old and back["restarts"] == 1
        assert rt.retry(lambda: c.add.remote(10), timeout=60) == 11  # fresh state: 1 + 10
        assert rt.get(c.restarted.remote(), timeout=30) == 1
        # One more death inside the 60 s window exceeds intensity 1: given up, calls fail.
        system.kill("c0")
        gave = events.wait_for("actor_gave_up", timeout=30, name="c0")
    assert "intensity exceeded" in gave["reason"]
    with pytest.raises(rt.ActorDiedError):
        rt.retry(lambda: c.add.remote(1), timeout=30, attempts=2)
    assert {r["name"]: r["state"] for r in system.actors()}["c0"] == "gave_up"
    # Negative control: a constructor that raises is a SpawnError, not a hang.
    with pytest.raises(rt.SpawnError, match="BadInit|failed to start"):
        system.spawn(BadInit, name="bad", restart=rt.Restart(intensity=0))


def test_ray_each_kill_is_one_death_and_one_restart_with_fresh_probes(system):
    # Prepare: an actor restarted by policy; the watcher probes a restarting actor afresh every
    # 50 ms (several probes out at once), and none of them may count as a death of its own.
    c = system.spawn(Counter, name="c0", restart=rt.Restart(intensity=100, period=60))
    with system.subscribe(["actor_died", "actor_restarted", "actor_gave_up"]) as events:
        for i in range(3):
            # Execute: SIGKILL from outside, three times
            old = system.pid("c0")
            os.kill(old, signal.SIGKILL)
            back = events.wait_for("actor_restarted", timeout=120, name="c0")
            assert back["pid"] != old and back["restarts"] == i + 1
            assert rt.retry(lambda: c.add.remote(1), timeout=60) == 1  # a fresh incarnation
        # Assert: past the held probes' failures, still three deaths, the actor alive
        time.sleep(3.0)
        seen = []
        while True:
            try:
                seen.append(events.get(timeout=0.1)["kind"])
            except rt.GetTimeout:
                break
    rows = {r["name"]: r for r in system.actors()}
    assert rows["c0"]["state"] == "alive" and rows["c0"]["restarts"] == 3
    assert "actor_died" not in seen and "actor_gave_up" not in seen  # nothing after the third


def test_a_call_in_flight_to_a_killed_actor_fails_once_its_process_is_gone(system):
    # Prepare: the driver and a relay actor have heard from c0, so they know its process.
    c = system.spawn(Counter, name="c0", restart=rt.Restart(intensity=100, period=60))
    r = system.spawn(Relay, name="r0")
    assert rt.get(c.ping.remote(), timeout=60) == b"" and rt.get(r.add_via.remote(c, 1), timeout=60) == 1
    with system.subscribe(["call_started", "actor_restarted"]) as events:
        # Execute: a call from the driver, killed mid-call by SIGKILL from outside
        fut = c.block.remote(60)
        started = events.wait_for("call_started", timeout=60)
        os.kill(started["pid"], signal.SIGKILL)
        # Assert: the call fails as a death seen in /proc (Ray fails it only after the actor
        # is back), and the retry reaches the next incarnation.
        with pytest.raises(rt.ActorDiedError, match="its process .* is gone"):
            rt.get(fut, timeout=60)
        events.wait_for("actor_restarted", timeout=120, name="c0")
        assert rt.retry(lambda: c.add.remote(5), timeout=60) == 5
        # Execute: actor -> actor, the same
        assert rt.get(r.add_via.remote(c, 1), timeout=60) == 6
        report = r.call_and_report.remote(c, 60)
        # (the block's own event: the relay's "relay_sent" may arrive after it)
        os.kill(events.wait_for("call_started", timeout=60)["pid"], signal.SIGKILL)
        assert re.search("its process .* is gone", rt.get(report, timeout=60))
        events.wait_for("actor_restarted", timeout=120, name="c0")
        # Negative control: a caller that has not heard from the process learns of the death
        # from Ray, as before (the error does not come from /proc)
        assert rt.retry(lambda: c.add.remote(1), timeout=60) == 1
        system.client.procs.clear()
        fut = c.block.remote(60)
        os.kill(events.wait_for("call_started", timeout=60)["pid"], signal.SIGKILL)
        with pytest.raises(rt.ActorDiedError) as err:
            rt.get(fut, timeout=60)
        assert "is gone" not in str(err.value)


def test_a_process_identity_ends_with_the_process_and_is_not_a_reused_pid():
    from fedhub.runtime import procs

    me = procs.proc_start(os.getpid())
    assert isinstance(me, int) and procs.proc_start(os.getpid()) == me
    child = os.fork()
    if child == 0:
        os._exit(0)
    try:
        deadline = time.monotonic() + 10
        while procs.proc_state(child)[0] != "Z" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert procs.proc_state(child)[0] == "Z"
        assert procs.proc_start(child) is None  # a zombie is gone, though its pid still exists
    finally:
        os.waitpid(child, 0)
    assert procs.proc_start(child) is None and procs.proc_start(None) is None
    # A caller fails a call only when the process it went to is gone: the same pid with another
    # start time (the pid reused) is another process; the right identity leaves the call be.
    from fedhub.runtime.client import Future
    from fedhub.runtime.ray_actor import RayClient

    c = RayClient("ns")
    calls = {}
    for key, ident in (("reused", (os.getpid(), me + 1)), ("alive", (os.getpid(), me))):
        calls[key] = Future(len(calls) + 1, f"a-{key}", c)
        c.pending[key], c._sent_to[key] = calls[key], ident
    c._fail_calls_to_dead()
    assert isinstance(calls["reused"]._error, rt.ActorDiedError) and "reused" not in c.pending
    assert not calls["alive"].done() and "alive" in c.pending


def test_ray_frozen_actor_is_detected_killed_and_restarted(system):
    # Prepare: a long call is no freeze (the probe answers from its own thread): the control
    c = system.spawn(Counter, name="c0", args=(1,))
    window = system.heartbeat_interval * system.heartbeat_liveness
    with system.subscribe(["actor_died", "actor_restarted"]) as events:
        assert rt.get(c.sleep.remote(3 * window), timeout=60) == 3 * window
        with pytest.raises(rt.GetTimeout):
            events.wait_for("actor_died", timeout=window, name="c0")
        # Execute: freeze the actor's process
        old = system.pid("c0")
        os.kill(old, signal.SIGSTOP)
        # Assert: judged frozen by its unanswered probe, killed, restarted, serving again
        died = events.wait_for("actor_died", timeout=60, name="c0")
        back = events.wait_for("actor_restarted", timeout=120, name="c0")
    assert "frozen" in died["reason"] and died["pid"] == old
    assert back["pid"] != old
    assert rt.retry(lambda: c.add.remote(10), timeout=60) == 11


def test_ray_broadcast_puts_shared_arrays_once(system):
    # Prepare
    hs = system.spawn_all([dict(cls=Counter, name=f"r{i}") for i in range(3)])
    big = np.arange(300_000, dtype=np.int64)  # 2.4 MB, above Ray's inline limit
    before = system.client.puts
    # Execute: one fan-out of the same array to three receivers
    got = rt.gather([lambda h=h: h.sum_array.remote(big) for h in hs], timeout=60)
    # Assert: every receiver got it, from one put
    assert got == [float(big.sum())] * 3
    assert system.client.puts - before == 1
    # Negative control: separate calls do not share (each call's arguments are its own)
    rt.get([h.sum_array.remote(big) for h in hs], timeout=60)
    assert system.client.puts - before == 1


def test_a_calls_buffers_are_packed_under_rays_inline_limit_and_come_back_in_order():
    # Prepare: small, big, exactly-at-the-limit and empty buffers, mixed
    from fedhub.runtime import ray_actor

    limit = ray_actor.INLINE_LIMIT_BYTES
    sizes = [10, 40_000, 70_000, limit, 0, 5, limit - 1, 1, 300_000, 60_000, 60_000]
    bufs = [np.full(n, i, np.uint8) for i, n in enumerate(sizes)]
    # Act
    args = ray_actor.pack(bufs)
    back = ray_actor.unpack(args)
    # Assert: the same buffers in the same order; each list stays under the limit; a buffer at
    # or over it travels alone
    assert len(back) == len(bufs) and all(a is b for a, b in zip(back, bufs, strict=True))
    for a in args:
        if isinstance(a, list):
            assert a and sum(x.nbytes for x in a) < limit
        else:
            assert a.nbytes >= limit
    assert len(args) < len(bufs)  # packed: fewer arguments than buffers
    assert ray_actor.pack([]) == [] and ray_actor.unpack(()) == []
