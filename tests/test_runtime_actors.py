"""The runtime API, one suite over both modes: spawn, call, order, wait, tell, errors,
actor -> actor calls, arrays, the run dir's files."""

import json
import os

import numpy as np
import pytest

from fedhub import runtime as rt
from fedhub.runtime.testing import BadInit, Counter, Relay

MODES = ["local", "process"]


@pytest.fixture(params=MODES)
def system(request, tmp_path):
    # torch preloaded in the forkserver: children that touch tensors start in milliseconds.
    s = rt.init(tmp_path / "run", mode=request.param, heartbeat_interval=0.5, preload=("torch",))
    request.addfinalizer(s.close)
    return s


def test_spawn_and_call(system):
    h = system.spawn(Counter, name="c0", args=(1,))
    fut = h.add.remote(2)
    assert isinstance(fut, rt.Future)
    assert rt.get(fut, timeout=5) == 3
    assert rt.get(h.add.remote(n=4), timeout=5) == 7
    assert (h.name, h.address) == ("c0", system.handle("c0").address)


def test_calls_run_in_order(system):
    h = system.spawn(Counter, name="c0")
    futs = []
    for i in range(50):
        if i % 3 == 0:
            h.note.tell(f"t{i}")
        else:
            futs.append(h.add.remote(i))
    rt.get(futs, timeout=10)
    log = rt.get(h.get_log.remote(), timeout=5)
    assert log == [f"t{i}" if i % 3 == 0 else i for i in range(50)]


def test_get_list_and_wait(system):
    hs = [system.spawn(Counter, name=f"c{i}", args=(10 * i,)) for i in range(3)]
    futs = [h.add.remote(1) for h in hs]  # outstanding on three actors at once
    ready, not_ready = rt.wait(futs, timeout=10)
    assert (len(ready), not_ready) == (3, [])
    assert rt.get(futs, timeout=5) == [1, 11, 21]
    ready, _ = rt.wait([h.add.remote(1) for h in hs], timeout=10, num_returns=1)
    assert len(ready) >= 1


def test_remote_exception_comes_back_with_traceback(system):
    h = system.spawn(Counter, name="c0")
    with pytest.raises(rt.RemoteError) as info:
        rt.get(h.fail.remote("boom"), timeout=5)
    err = info.value
    assert (err.type_name, err.message, err.actor) == ("ValueError", "boom", "c0")
    assert "def fail" in err.traceback or "raise ValueError" in err.traceback
    assert rt.get(h.add.remote(1), timeout=5) == 1  # the actor kept serving


def test_misuse_fails_in_the_caller_with_a_fix(system):
    h = system.spawn(Counter, name="c0")
    with pytest.raises(TypeError, match=r"\.remote\("):
        h.add(1)
    with pytest.raises(TypeError, match="c0.add.remote"):
        h.add.remote(1, 2, 3)
    with pytest.raises(AttributeError, match="no public method 'nope'"):
        h.nope.remote()
    with pytest.raises(rt.CodecError, match="cannot encode"):
        h.echo.remote({1, 2})
    with pytest.raises(rt.RemoteError, match="CodecError"):
        rt.get(h.unencodable.remote(), timeout=5)


def test_spawn_errors(system):
    class Local:
        pass

    with pytest.raises(rt.SpawnError, match="not importable"):
        system.spawn(Local, name="x")
    with pytest.raises(rt.SpawnError, match="constructor exploded"):
        system.spawn(BadInit, name="bad")
    with pytest.raises(TypeError, match="spawn"):
        system.spawn(Counter, name="c0", args=(1, 2, 3))
    with pytest.raises(ValueError, match="bad actor name"):
        system.spawn(Counter, name="_hidden")
    system.spawn(Counter, name="c0")
    with pytest.raises(ValueError, match="already exists"):
        system.spawn(Counter, name="c0")


def test_actor_to_actor_calls(system):
    c0 = system.spawn(Counter, name="c0", args=(100,))
    c1 = system.spawn(Counter, name="c1", args=(200,))
    relay = system.spawn(Relay, name="relay", args=([c0, c1],))
    top = system.spawn(Relay, name="top")
    assert rt.get(relay.add_via.remote(c0, 1), timeout=10) == 101   # handle as an argument
    assert rt.get(relay.fan_out.remote(2), timeout=10) == [103, 202]  # fan-out inside an actor
    assert rt.get(top.chain.remote(relay, 3), timeout=10) == 106      # two nested hops


def test_arrays_and_tensors_through_an_actor(system):
    h = system.spawn(Counter, name="c0")
    arrays = {"f32": np.random.default_rng(0).random((256, 256), np.float32),
              "i64": np.arange(10), "b": np.array([True, False]), "0d": np.array(1.5),
              "nc": np.arange(20.0).reshape(4, 5)[:, ::2]}
    out = rt.get(h.echo.remote(arrays), timeout=10)
    for k, a in arrays.items():
        assert out[k].dtype == a.dtype
        np.testing.assert_array_equal(out[k], a)
    big = np.ones(2**21, np.float32)  # 8 MiB
    assert rt.get(h.sum_array.remote(big), timeout=10) == float(2**21)
    torch = pytest.importorskip("torch")
    t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    assert torch.equal(rt.get(h.echo.remote(t), timeout=30), t)


def test_pid_and_modes(system):
    h = system.spawn(Counter, name="c0")
    pid = rt.get(h.pid.remote(), timeout=5)
    assert system.pid("c0") == pid
    assert (pid == os.getpid()) == (system.mode == "local")


def test_kill_restarts_with_fresh_state_and_hook(system):
    h = system.spawn(Counter, name="c0", args=(5,), restart=rt.Restart(intensity=1, on_restart="on_restart"))
    rt.get(h.add.remote(10), timeout=5)
    with system.subscribe(["actor_restarted"]) as events:
        system.kill("c0")
        ev = events.wait_for("actor_restarted", timeout=20, name="c0")
    assert ev["restarts"] == 1
    assert rt.retry(lambda: h.add.remote(1), timeout=20) == 6   # constructor rerun: 5 + 1
    assert rt.get(h.restarted.remote(), timeout=5) == 1


def test_run_dir_files_and_emit(system):
    system.spawn(Counter, name="c0", labels={"role": "learner", "cluster": 0})
    with system.subscribe("custom") as events:
        system.emit("custom", x=1)
        assert events.get(timeout=5)["x"] == 1
    rows = system.actors()
    assert [(r["name"], r["labels"], r["state"]) for r in rows] == \
        [("c0", {"role": "learner", "cluster": "0"}, "alive")]
    assert set(rows[0]) >= {"name", "labels", "pid", "state", "restarts", "last_heartbeat"}
    assert not {"role", "cluster"} & set(rows[0])  # the runtime knows no domain keys
    system.close()
    table = json.loads((system.run_dir / "actors.json").read_text())
    assert [(r["name"], r["state"]) for r in table] == [("c0", "stopped")]
    events = [json.loads(line) for line in (system.run_dir / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events] == ["actor_started", "custom"]
    assert all(isinstance(e["t"], float) for e in events)


def test_init_rejects_unknown_mode(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        rt.init(tmp_path, mode="threads")


def test_spawn_start_method_fallback(tmp_path):
    with rt.init(tmp_path / "run", mode="process", start_method="spawn") as s:
        h = s.spawn(Counter, name="c0", args=(2,))
        assert rt.get(h.add.remote(3), timeout=30) == 5
        assert s.pid("c0") != os.getpid()


def test_spawn_all_starts_a_group_and_names_a_failure(system):
    # Prepare / Execute: three actors started as one group (in parallel in process mode)
    hs = system.spawn_all([dict(cls=Counter, name=f"g{i}", args=(10 * i,)) for i in range(3)])
    # Assert: in order, each serving its own state
    assert [h.name for h in hs] == ["g0", "g1", "g2"]
    assert rt.get([h.add.remote(1) for h in hs], timeout=30) == [1, 11, 21]
    # Negative control: a constructor that raises in a group is a SpawnError naming the actor
    with pytest.raises(rt.SpawnError, match="bad"):
        system.spawn_all([dict(cls=Counter, name="ok"),
                          dict(cls=BadInit, name="bad", restart=rt.Restart(intensity=0))])


def test_handles_made_ahead_start_peers_in_one_group(system):
    # Prepare: handles of two counters that do not exist yet, given to a relay's constructor
    ahead = [system.handle_ahead(Counter, f"p{i}") for i in range(2)]
    assert all(h is not None for h in ahead)
    # Execute: the relay and its peers started as one group
    hs = system.spawn_all([dict(cls=Relay, name="r", args=(ahead,)),
                           *[dict(cls=Counter, name=f"p{i}", args=(100 * i,)) for i in range(2)]])
    # Assert: the made-ahead handles are the spawned ones, and they reach the live actors
    assert [(h.name, h.address, h.cls) for h in ahead] == \
        [(h.name, h.address, h.cls) for h in hs[1:]]
    assert rt.get(hs[0].fan_out.remote(1), timeout=10) == [1, 101]


def test_handle_ahead_is_none_where_the_address_is_only_known_later(tmp_path):
    # tcp on ephemeral ports: an actor's address exists once it has bound (negative control)
    with rt.init(tmp_path / "run", mode="process", transport="tcp") as s:
        assert s.handle_ahead(Counter, "c0") is None
        h = s.spawn(Counter, name="c0", args=(1,))
        assert h.address.startswith("tcp://") and rt.get(h.add.remote(1), timeout=10) == 2


def test_actor_table_is_json_with_one_actor_per_line(tmp_path):
    # Prepare
    from fedhub.runtime.runlog import RunLog

    log = RunLog(tmp_path)
    rows = [{"name": "a", "labels": {"role": "x"}, "last_heartbeat": 1.5}, {"name": "b", "pid": None}]
    # Execute
    log.write_table(rows)
    log.write_table(rows[:1])
    text = (tmp_path / "actors.json").read_text()
    log.close()
    # Assert: the last table, whole, one row per line between the brackets
    assert json.loads(text) == rows[:1]
    assert text.splitlines() == ["[", json.dumps(rows[0]), "]"]
