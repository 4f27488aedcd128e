"""Only the run talks to the run: a process outside it (same user, able to open the run's ipc
sockets) is refused and counted; the run's secret is in no file, argv or environment; the run
dir and its files are the run's own (0700 / 0600); no actor method on the wire takes a path."""

import inspect
import os
import stat
import subprocess
import sys
import textwrap
import time

import pytest

from fedhub import runtime as rt
from fedhub.runtime import protocol
from fedhub.runtime.testing import Counter

# The outsider: another process of the same user that found the socket path. It speaks the
# protocol correctly but has no token (or a guessed one), and also tries the supervisor channel.
OUTSIDER = textwrap.dedent("""
    import sys, msgpack, zmq
    actor, sup = sys.argv[1], sys.argv[2]
    ctx = zmq.Context()
    out = []
    for prefix in (b"", b"\\x00" * 32):
        s = ctx.socket(zmq.DEALER); s.linger = 0; s.connect(actor)
        env = {"v": 1, "kind": "call", "id": 1, "method": "add", "args": [100], "kwargs": {},
               "reply": True, "inc": 0}
        s.send(prefix + msgpack.packb(env))
        if not s.poll(20000):
            out.append("no reply")
        else:
            out.append(msgpack.unpackb(s.recv_multipart()[0], raw=False).get("type", "ok"))
        s.close(0)
    p = ctx.socket(zmq.PUSH); p.linger = 2000; p.connect(sup)
    p.send(msgpack.packb({"kind": "event", "event": {"kind": "forged_by_outsider"}}))
    p.close(2000)
    ctx.term()
    print(",".join(out))
""")


@pytest.fixture
def system(tmp_path, request):
    s = rt.init(tmp_path / "run", mode="process")
    request.addfinalizer(s.close)
    return s


def test_a_call_from_outside_the_run_is_refused_and_counted(system):
    # Prepare
    h = system.spawn(Counter, name="c0", args=(1,))
    assert rt.get(h.add.remote(1), timeout=10) == 2  # inside the run: served
    events = system.subscribe("rejected_input")
    sup_events = system.subscribe("rejected_input")
    # Execute
    res = subprocess.run([sys.executable, "-c", OUTSIDER, h.address, system.supervisor_address],
                         capture_output=True, text=True, timeout=60)
    # Assert: both calls were answered with a refusal, never run, and counted by the actor
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"{protocol.UNAUTHENTICATED},{protocol.UNAUTHENTICATED}"
    ev = events.wait_for("rejected_input", timeout=10, name="c0", count=2)  # both, exactly
    assert "token" in ev["reason"]
    sup = sup_events.wait_for("rejected_input", timeout=10, name="supervisor")
    assert sup["count"] >= 1
    assert rt.get(h.get.remote(), timeout=10) == 2  # the outsider's add(100) never ran
    events.close()
    sup_events.close()
    text = (system.run_dir / "events.jsonl").read_text()
    assert "forged_by_outsider" not in text  # the forged event never reached the run's stream


def test_the_runs_secret_is_in_no_file_argv_or_environment(system):
    # Prepare
    h = system.spawn(Counter, name="c0")
    pid = rt.get(h.pid.remote(), timeout=10)
    token = system.token
    assert len(token) == protocol.TOKEN_BYTES
    # Execute: everything another process of the user could read without attaching
    with open(f"/proc/{pid}/environ", "rb") as f:
        environ = f.read()
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        cmdline = f.read()
    files = [p for p in system.run_dir.rglob("*") if p.is_file()]
    # Assert
    assert token not in environ and token.hex().encode() not in environ
    assert token not in cmdline and token.hex().encode() not in cmdline
    for p in files:
        data = p.read_bytes()
        assert token not in data and token.hex().encode() not in data, p


def test_run_dir_is_0700_and_its_files_0600(system):
    # Prepare: the run's live files, an actor's captured output
    from fedhub.journal import rundir

    rundir.make_private_dir(system.run_dir)
    h = system.spawn(Counter, name="c0")
    rt.get(h.add.remote(1), timeout=10)
    with rundir.private_umask():  # as the driver holds it while a job runs
        rundir.atomic_write_json(system.run_dir / "x.json", {"a": 1})
        w = rundir.JsonlWriter(system.run_dir / "rows.jsonl")
        w.write({"round": 0})
        w.close()
    system._write_table()
    # Execute
    modes = {p.relative_to(system.run_dir).as_posix(): stat.S_IMODE(p.stat().st_mode)
             for p in system.run_dir.rglob("*") if not p.is_socket()}
    # Assert
    assert stat.S_IMODE(system.run_dir.stat().st_mode) == 0o700
    assert {"events.jsonl", "actors.json", "logs/c0.log", "x.json", "rows.jsonl"} <= set(modes)
    assert {k: oct(m) for k, m in modes.items() if m & 0o077} == {}


def test_no_actor_method_on_the_wire_takes_a_path():
    from fedhub.actors.topology import ROLES

    words = ("path", "dir", "directory", "file", "filename", "folder")
    bad = []
    for cls in ROLES:
        for name, fn in inspect.getmembers(cls, inspect.isfunction):
            if name.startswith("_"):
                continue  # not callable on the wire (the actor refuses "_" names)
            params = inspect.signature(fn).parameters
            bad += [f"{cls.__name__}.{name}({p})" for p in params
                    if any(w == p or p.endswith("_" + w) for w in words)]
    assert bad == []


def test_auth_off_is_only_for_measurement(tmp_path):
    # The negative control of the check above: without a token the outsider's call runs.
    s = rt.init(tmp_path / "run", mode="process", auth=False)
    try:
        h = s.spawn(Counter, name="c0", args=(1,))
        res = subprocess.run([sys.executable, "-c", OUTSIDER, h.address, s.supervisor_address],
                             capture_output=True, text=True, timeout=60, env=dict(os.environ))
        assert res.returncode == 0, res.stderr
        # The unsigned call is served; the one prefixed with zeros is garbage to the decoder.
        assert res.stdout.strip() == "ok,ProtocolError"
        assert rt.get(h.get.remote(), timeout=10) == 101
    finally:
        s.close()


def test_a_malformed_or_forged_supervisor_message_is_refused_and_the_run_goes_on(system):
    # A sender holding the token (a buggy or subverted actor): ill-typed messages and events of
    # kinds only the runtime writes must be refused and counted, never kill the supervisor.
    import msgpack
    import zmq

    h = system.spawn(Counter, name="c0", args=(1,))
    rejected = system.subscribe("rejected_input")
    custom = system.subscribe("custom_ok")
    bad = [{"kind": "event", "event": 5},
           {"kind": "event", "event": {"kind": "actor_died", "name": "c0", "reason": "forged"}},
           {"kind": "event", "event": {"kind": "run_failed", "error": "forged"}},
           {"kind": "event", "event": {"kind": "rejected_input", "name": "nobody", "count": 9}},
           {"kind": "event", "event": {"kind": 7}},
           {"kind": "event", "event": {1: 2, "kind": "x"}},
           {"kind": "hb", "name": "c0", "inc": 0, "rejected": "many"},
           {"kind": "ready", "name": "c0", "inc": 0, "address": 5}]
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.linger = 2000
    push.connect(system.supervisor_address)
    try:
        # Execute
        for msg in bad:
            push.send(system.token + msgpack.packb(msg))
        push.send(system.token + msgpack.packb({"kind": "event", "event": {"kind": "custom_ok"}}))
        # Assert: every bad one counted (the last count reported once the second is over),
        # the good one published, the actor still served, no forged death in the record
        ev = rejected.wait_for("rejected_input", timeout=10, name="supervisor", count=len(bad))
        assert ev["count"] == len(bad)
        custom.wait_for("custom_ok", timeout=10)
        assert rt.get(h.add.remote(1), timeout=10) == 2
    finally:
        push.close(2000)
        ctx.term()
        rejected.close()
        custom.close()
    text = (system.run_dir / "events.jsonl").read_text()
    assert "forged" not in text
    assert system.actors()[0]["state"] == "alive"


def test_a_handle_naming_an_address_outside_the_run_is_refused(system, tmp_path):
    # A handle is data and can arrive over the wire: one that names a listener outside the run
    # (another folder, or tcp in an ipc run) must not be called, or that listener would get
    # the run's token with every call. Also: its class path is not imported on its behalf.
    import sys as _sys

    from fedhub.runtime.handle import ActorHandle
    from fedhub.runtime.testing import Relay

    c = system.spawn(Counter, name="c0", args=(1,))
    relay = system.spawn(Relay, name="relay")
    outside = [ActorHandle("c0", "tcp://127.0.0.1:9", c.cls),
               ActorHandle("c0", f"ipc://{tmp_path}/elsewhere/c0", c.cls),
               ActorHandle("c0", c.address.rsplit("/", 1)[0] + "/sub/c0", c.cls)]
    # Execute / Assert: refused in this process and inside an actor
    for h in outside:
        with pytest.raises(ValueError, match="not one of this run's"):
            h.add.remote(1)
        with pytest.raises(rt.RemoteError, match="not one of this run's"):
            rt.get(relay.add_via.remote(h, 1), timeout=10)
    assert rt.get(relay.add_via.remote(c, 1), timeout=10) == 2  # the run's own: served
    # A class path naming a module nobody imported is not imported for a signature check
    assert "this" not in _sys.modules
    stray = ActorHandle("c0", c.address, "this:Counter")
    assert rt.get(stray.add.remote(1), timeout=10) == 3
    assert "this" not in _sys.modules


BIG_SENDER = textwrap.dedent("""
    import sys, numpy as np, zmq
    sup, size = sys.argv[1], int(sys.argv[2])
    ctx = zmq.Context()
    p = ctx.socket(zmq.PUSH); p.linger = 5000; p.connect(sup)
    p.send(np.zeros(size, np.uint8), copy=False)  # zero-copy: the sender stays small
    p.close(5000)
    ctx.term()
""")


def _rss_mb(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as f:
        return next(int(x.split()[1]) for x in f if x.startswith(f"{field}:")) / 1024


def _reset_peak_rss() -> None:
    """Start VmHWM (the peak resident size) afresh from now (Linux >= 4.0), else skip."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pytest.skip("cannot reset the peak resident size here (/proc/self/clear_refs)")


def test_an_oversized_supervisor_message_is_dropped_before_it_is_read(system):
    # The supervisor (a thread of this process) must not take in what no actor ever sends: a
    # 256 MiB message from outside is dropped by libzmq (its peer disconnected), unread.
    import msgpack
    import zmq

    h = system.spawn(Counter, name="c0", args=(1,))
    custom = system.subscribe("custom_ok")
    _reset_peak_rss()
    before = _rss_mb()
    size = 256 << 20
    # Execute
    res = subprocess.run([sys.executable, "-c", BIG_SENDER, system.supervisor_address, str(size)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.linger = 2000
    push.connect(system.supervisor_address)
    try:
        push.send(system.token + msgpack.packb({"kind": "event", "event": {"kind": "custom_ok"}}))
        # Assert: a message of the run still arrives, the actor serves, the memory never held it
        custom.wait_for("custom_ok", timeout=20)
    finally:
        push.close(2000)
        ctx.term()
        custom.close()
    assert rt.get(h.add.remote(1), timeout=10) == 2
    assert _rss_mb("VmHWM") - before < 64, (before, _rss_mb("VmHWM"))


FLOODER = textwrap.dedent("""
    import sys, time, zmq
    sup, seconds = sys.argv[1], float(sys.argv[2])
    ctx = zmq.Context()
    p = ctx.socket(zmq.PUSH); p.linger = 0; p.sndhwm = 100000; p.connect(sup)
    print("flooding", flush=True)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(1000):
            p.send(b"12345678")
    print("done", flush=True)
    p.close(0)
    ctx.term()
""")


def test_a_flood_of_supervisor_messages_does_not_hide_a_death(system):
    # Messages from outside are refused one by one; while they pour in, the supervisor still
    # watches its actors' processes: a SIGKILLed actor is seen to have died of it (its exit),
    # not much later by the liveness check, and while the flood is still going.
    import signal

    h = system.spawn(Counter, name="c0", args=(1,))
    died = system.subscribe("actor_died")
    pid = system.actors()[0]["pid"]
    floods = [subprocess.Popen([sys.executable, "-c", FLOODER, system.supervisor_address, "20"],
                               stdout=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        for f in floods:
            assert f.stdout.readline().strip() == "flooding"
        time.sleep(1.0)  # the flood under way
        # Execute
        os.kill(pid, signal.SIGKILL)
        ev = died.wait_for("actor_died", timeout=15, name="c0")
        # Assert
        assert all(f.poll() is None for f in floods), "the flood ended before the death was seen"
        assert "SIGKILL" in ev["reason"] and "heartbeat" not in ev["reason"], ev
    finally:
        for f in floods:
            f.kill()
            f.wait(10)
        died.close()
    assert rt.get(h.add.remote(1), timeout=30) == 2  # restarted, serving
