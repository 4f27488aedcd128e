"""The actor classes used directly and in local mode: exact budgets, carry-over, UCR, energy,
checkpoints, graceful stop and resume. (Process mode: tests/test_system.py.)"""

from __future__ import annotations

import json

import numpy as np
import pytest
import support
from support import SMOKE

from fedhub import config
from fedhub.actors.explorer import Explorer
from fedhub.actors.learner import Learner
from fedhub.actors.messages import UpdateRequest
from fedhub.job import driver
from fedhub.journal import experience
from fedhub.protocol import metrics
from fedhub.rl import dqn


def _cfg(*overrides: str) -> config.Config:
    return config.load(SMOKE, ["runtime.mode=local", *overrides])


def test_explorer_delivers_exactly_n_and_carries_the_surplus_over():
    # Prepare: 2 instances of 3 UAVs: a step yields up to 6 rows, n = 7 forces carry-over.
    ex = Explorer("pd_chem", {}, 2, 3, seed=3, uid=1)
    spec = ex.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (16,), 0)
    keys, sizes = set(), []
    # Execute
    for r in range(12):
        out = ex.collect(r, theta, 0.5, 7)
        tr = out["transitions"]
        sizes.append(len(tr["action"]))
        keys |= set(zip(tr["episode_id"].tolist(), tr["t"].tolist(), tr["slot"].tolist(), strict=True))
    stats = ex.stats()
    # Assert: exactly n per call; every delivered transition is distinct; nothing is lost:
    # delivered + still pending == every active row the env produced.
    assert sizes == [7] * 12
    assert len(keys) == 7 * 12
    assert stats["delivered"] == 84 and 0 <= stats["pending"] < 6
    assert stats["produced"] == stats["delivered"] + stats["pending"]
    assert any(ex.collect(r, theta, 0.5, 7)["carried_in"] > 0 for r in (12, 13, 14))


def test_explorer_collect_is_idempotent_per_round():
    # A cluster head that died before logging round r's reply asks again after its restart:
    # it gets the same transitions, and the explorer does not fly (or lose) a second batch.
    ex = Explorer("pd_chem", {}, 1, 3, seed=2, uid=0)
    spec = ex.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (16,), 0)
    first = ex.collect(0, theta, 0.5, 9)
    steps = ex.stats()["env_steps"]
    again = ex.collect(0, theta, 0.5, 9)
    assert again is first and ex.stats()["env_steps"] == steps and ex.stats()["delivered"] == 9
    nxt = ex.collect(1, theta, 0.5, 9)["transitions"]  # the next round is new experience

    def ids(tr):
        return set(zip(tr["episode_id"].tolist(), tr["t"].tolist(), tr["slot"].tolist(), strict=True))
    assert not ids(nxt) & ids(first["transitions"])


def test_explorer_reports_episode_ends_with_their_final_transition():
    ex = Explorer("pd_chem", {"max_steps": 5}, 1, 2, seed=0, uid=0)
    spec = ex.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (16,), 0)
    out = ex.collect(0, theta, 1.0, 25)
    tr, ends = out["transitions"], out["episodes"]
    final = tr["outcome"] != 0
    assert final.sum() == len(ends["episode_id"]) > 0
    assert set(ends["episode_id"].tolist()) <= set(tr["episode_id"].tolist())
    np.testing.assert_array_equal(ends["ep_outcome"], tr["outcome"][final])


def test_each_uav_episode_has_its_own_id_so_kappa_labels_only_its_transitions():
    # Prepare: 2 instances of 3 UAVs; UAVs of one instance end at different steps.
    from fedhub import envs
    from fedhub.rl import replay

    ex = Explorer("pd_chem", {"max_steps": 12}, 2, 3, seed=1, uid=0)
    spec = ex.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (16,), 0)
    meta = {k: np.dtype(v) for k, v in spec["meta"].items()}
    episode = {k: np.dtype(v) for k, v in spec["episode"].items()}
    buf = replay.make_replay("uniform", 4096, replay.transition_schema(spec["obs_dim"], meta, episode))
    # Execute: three rounds into a buffer that writes each ended episode's outcome back.
    slots = []
    for t in range(3):
        out = ex.collect(t, theta, 1.0, 40)
        tr = dict(out["transitions"])
        slots.append(tr.pop("slot"))
        tr.pop("energy_fly")
        buf.add(tr)
        ends = out["episodes"]
        buf.update_episodes(ends["episode_id"], ep_outcome=ends["ep_outcome"],
                            ep_closest=ends["ep_closest"])
    cols = {**buf.gather(np.arange(len(buf))), "slot": np.concatenate(slots)}
    # Assert: an episode id belongs to one UAV slot, and every resolved transition carries the
    # outcome of its own UAV's final transition (with per-instance ids, the last UAV of the
    # instance to end would overwrite its mates' outcomes).
    for eid in np.unique(cols["episode_id"]):
        rows = cols["episode_id"] == eid
        assert np.unique(cols["slot"][rows]).size == 1
        final = rows & (cols["outcome"] != 0)
        if final.any():
            assert (cols["ep_outcome"][rows] == cols["outcome"][final][0]).all()
        else:  # still in flight: unresolved, never κ
            labels = envs.key_labels("pd_chem", {k: v[rows] for k, v in cols.items()}, "discovery")
            assert not labels.resolved.any() and not labels.kappa.any()


def test_restarted_explorer_does_not_replay_its_predecessors_trajectories():
    # A restarted explorer reruns its constructor with the same seed; seeding at the first
    # served round keeps its experience (and episode ids) new.
    a, b = Explorer("pd_chem", {}, 1, 2, 5, 0), Explorer("pd_chem", {}, 1, 2, 5, 0)
    spec = a.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (16,), 0)
    first = a.collect(0, theta, 1.0, 10)["transitions"]
    after_restart = b.collect(3, theta, 1.0, 10)["transitions"]
    assert not np.array_equal(first["obs"], after_restart["obs"])
    assert not set(first["episode_id"].tolist()) & set(after_restart["episode_id"].tolist())


def test_learner_serves_several_logical_learners_like_the_loop_reference():
    cfg = config.to_dict(_cfg())
    learner = Learner(12, 11, cfg["dqn"], 1, 1)
    rng = np.random.default_rng(0)
    theta = dqn.init_params(12, 11, tuple(cfg["dqn"]["hidden"]), 1)
    data = {"obs": rng.normal(size=(3, 8, 12)).astype(np.float32),
            "action": rng.integers(0, 11, (3, 8)), "reward": rng.normal(size=(3, 8)).astype(np.float32),
            "next_obs": rng.normal(size=(3, 8, 12)).astype(np.float32), "done": rng.random((3, 8)) < 0.2}
    w = np.ones((3, 8), np.float32)
    res = learner.update(UpdateRequest(theta, theta, data, w).to_wire())
    ref = dqn.loop_update(theta, theta, data, w, learner.cfg)
    assert res["params"]["l0.weight"].shape == (3, *theta["l0.weight"].shape)
    for k in theta:
        np.testing.assert_allclose(res["params"][k], ref.params[k], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res["td_abs"], ref.td_abs, rtol=1e-5, atol=1e-6)
    assert res["compute_s"] > 0  # the measured execution time E_train is charged for


@pytest.mark.parametrize("variant", [[], ["protocol.energy_aware_leach=true", "replay.kind=uniform",
                                            "topology.learner_procs=3", "protocol.K=5",
                                            "energy.train_model=time"],
                                     ["protocol.minibatches=step", "protocol.local_steps=3"]],
                         ids=["default", "energy_aware_uniform_3procs", "minibatch_per_step"])
def test_local_run_budget_ucr_learners_energy(tmp_path, variant):
    # Prepare
    cfg = _cfg(*variant)
    # Execute
    summary = driver.train(cfg, tmp_path)
    # Assert
    B, K, b = cfg.protocol.budget, cfg.protocol.K, cfg.protocol.b
    # Each learner's draws: b, or b for every local step (protocol.minibatches = step)
    draws = b * (cfg.protocol.local_steps if cfg.protocol.minibatches == "step" else 1)
    clusters = support.rows(tmp_path, "cluster")
    assert summary["rounds"] == cfg.run.rounds
    assert len(clusters) == cfg.run.rounds * cfg.topology.clusters
    for row in clusters:
        c, t = row["cluster"], row["round"]
        log = experience.load_round(tmp_path / "replay" / f"c{c}", t)
        assert row["budget_used"] == B == len(log["slots"]) == len(log["tr/action"])
        assert row["buffer_size"] == min((t + 1) * B, cfg.replay.capacity)
        assert len(set(row["active_learners"])) == K == len(log["active_learners"])
        assert log["indices"].shape == log["td_abs"].shape == (K, draws)
        assert 0 < row["ucr"] <= 1 and row["ucr"] == pytest.approx(metrics.ucr(log["indices"]))
        e = row["energy"]
        assert e["total"] == pytest.approx(e["fly"] + e["train"] + e["comm"] + e["agg"])
        assert e["fly"] == pytest.approx(float(log["tr/energy_fly"].sum()))
        assert min(e.values()) > 0
        assert e["agg"] == pytest.approx(e["agg_ch"] + e["agg_server"])  # the two links
    last = support.rows(tmp_path, "global")[-1]["energy_total"]
    per_term = {k: sum(r["energy"][k] for r in clusters)
                for k in ("fly", "train", "comm", "agg", "total", "agg_ch", "agg_server")}
    assert last == pytest.approx(per_term)
    assert summary["energy_total"] == pytest.approx(per_term)


def test_graceful_stop_writes_a_checkpoint_and_resume_completes(tmp_path):
    # Prepare: stop after round 1 (of 6).
    cfg = _cfg()
    stop = driver.StopSignal()

    def on_round(rep):
        if rep.round == 1:
            stop.request()

    # Execute
    first = driver.train(cfg, tmp_path, stop=stop, on_round=on_round)
    resumed = driver.train(cfg, tmp_path, resume=True)
    # Assert: stopped at round 1 with a checkpoint there; the resumed run did rounds 2..5 once,
    # on the restored buffer.
    assert first["stopped"] and first["rounds"] == 2 and first["last_checkpoint"] == 1
    assert not resumed["stopped"] and resumed["rounds"] == cfg.run.rounds
    kinds = [e["kind"] for e in support.events(tmp_path)]
    assert kinds.count("run_stopped") == 1 and kinds.count("run_finished") == 1
    rows = support.rows(tmp_path, "global")
    assert [r["round"] for r in rows] == list(range(cfg.run.rounds))
    sizes = [r["buffer_size"] for r in support.rows(tmp_path, "cluster") if r["cluster"] == 0]
    assert sizes == [(t + 1) * cfg.protocol.budget for t in range(cfg.run.rounds)]


def test_checkpoint_round_trips_the_global_model(tmp_path):
    from fedhub.actors.global_server import GlobalServer

    cfgd = config.to_dict(_cfg())
    spec = Explorer("pd_chem", {}, 1, 1, 0, 0).spec()
    a = GlobalServer(cfgd, spec)
    a.theta = {k: v + 1 for k, v in a.theta.items()}
    a.testing.evals, a.completed = [(2, 0.5)], 2
    a._save(str(tmp_path))
    b = GlobalServer(cfgd, spec)
    assert b._restore(str(tmp_path)) == 2
    for k in a.theta:
        np.testing.assert_array_equal(a.theta[k], b.theta[k])
    assert b.testing.evals == [(2, 0.5)]


def test_messages_are_versioned_and_checked():
    from fedhub.actors.messages import LocalUpdates, MessageError

    wire = LocalUpdates({"l0.bias": np.zeros((2, 3))}, np.zeros((2, 4)), np.zeros(2)).to_wire()
    assert LocalUpdates.from_wire(wire).loss.shape == (2,)
    with pytest.raises(MessageError, match="version"):
        LocalUpdates.from_wire({**wire, "v": 99})
    with pytest.raises(MessageError, match="lacks"):
        LocalUpdates.from_wire({k: v for k, v in wire.items() if k != "td_abs"})
    with pytest.raises(MessageError, match="expected a LocalUpdates"):
        LocalUpdates.from_wire({**wire, "msg": "Collected"})


def test_update_request_round_trips_and_names_missing_columns():
    from fedhub.actors.messages import MessageError

    # Prepare
    theta = {"l0.bias": np.zeros(3, np.float32)}
    data = {c: np.zeros((2, 4)) for c in UpdateRequest.COLUMNS}
    wire = UpdateRequest(theta, theta, data, np.ones((2, 4), np.float32)).to_wire()
    # Execute
    back = UpdateRequest.from_wire(wire)
    # Assert
    assert back.weights.shape == (2, 4) and set(back.data) == set(UpdateRequest.COLUMNS)
    with pytest.raises(MessageError, match=r"lacks columns \['done'\]"):
        UpdateRequest.from_wire({**wire, "data": {c: data[c] for c in UpdateRequest.COLUMNS[:-1]}})
    with pytest.raises(MessageError, match="expected a UpdateRequest"):
        Learner.update(None, {**wire, "msg": "RoundPlan"})
    # Minibatches per learner must split its draws (4 draws: 1, 2 or 4 minibatches)
    assert UpdateRequest.from_wire({**wire, "batches": 2}).batches == 2
    with pytest.raises(MessageError, match="do not split into 3 minibatches"):
        UpdateRequest.from_wire({**wire, "batches": 3})


class ShortExplorer(Explorer):
    """An explorer that delivers one transition too few (a broken or starved explorer)."""

    def collect(self, round_, params, eps, n):
        out = super().collect(round_, params, eps, n)
        out["transitions"] = {k: v[:-1] for k, v in out["transitions"].items()}
        return out


def test_cluster_head_verifies_the_budget_and_reports_a_shortfall(tmp_path):
    # Prepare: one cluster head wired to a short explorer and a learner (local mode).
    from fedhub import runtime as rt
    from fedhub.actors.cluster_head import ClusterHead
    from fedhub.actors.messages import ClusterRound, RoundPlan
    from fedhub.protocol.scheduler import Scheduler

    cfgd = config.to_dict(_cfg("topology.clusters=1", "topology.learner_procs=1"))
    B = cfgd["protocol"]["budget"]
    with rt.init(str(tmp_path), mode="local") as system:
        ex = system.spawn(ShortExplorer, name="ex", args=("pd_chem", {}, 2, 2, 0, 0))
        spec = rt.get(ex.spec.remote(), timeout=10)
        le = system.spawn(Learner, name="le", args=(spec["obs_dim"], spec["n_actions"],
                                                    cfgd["dqn"], 1, 1))
        ch = system.spawn(ClusterHead, name="ch", args=(0, cfgd, spec, str(tmp_path)))
        rt.get(ch.connect.remote([ex], [le]), timeout=10)
        plan = RoundPlan.of(Scheduler(1, 8, 4, B, cfgd["protocol"]["K"], 0).plan(0)[0]).to_wire()
        theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], tuple(cfgd["dqn"]["hidden"]), 0)
        # Execute
        res = ClusterRound.from_wire(rt.get(ch.run_round.remote(plan, theta, theta, 1.0, 0.4),
                                            timeout=30))
    # Assert: the shortfall was counted, reported, and nothing was made up.
    assert res.budget_used == res.buffer_size == B - 1
    assert res.events == [{"kind": "budget_shortfall", "cluster": 0, "round": 0, "explorer": 0,
                           "asked": B, "got": B - 1}]


def test_a_shared_learner_pool_gives_the_same_metrics(tmp_path):
    # A Learner keeps no state between calls: one pool for all clusters must learn exactly what
    # per-cluster Learner processes learn (only the processes differ).
    a, b = tmp_path / "per_cluster", tmp_path / "pool"
    a.mkdir()
    b.mkdir()
    driver.train(_cfg("run.rounds=3"), a)
    driver.train(_cfg("run.rounds=3", "topology.learner_pool=3"), b)
    strip = {"t", "round_time_s"}

    def rows(d):
        return [{k: v for k, v in r.items() if k not in strip} for r in support.rows(d, "cluster") + support.rows(d, "global")]
    assert rows(a) == rows(b)
    names = {r["name"] for r in json.loads((b / "actors.json").read_text())}
    assert {"learner-pool-0", "learner-pool-1", "learner-pool-2"} <= names
    assert not any(n.startswith("learner-c") for n in names)


def test_server_energy_totals_and_test_evaluation_round_trip_their_state():
    from fedhub.actors.evaluation import TestEvaluation
    from fedhub.protocol.energy import EnergyTotals

    # Prepare: two clusters' rounds; an evaluation history
    e = EnergyTotals(2, 3)
    e.add(0, {"fly": 5.0, "train": 1.0, "total": 6.0}, [1.0, 2.0, 3.0])
    e.add(1, {"fly": 1.0, "total": 1.0, "agg_ch": 0.5}, [4.0])
    ev = TestEvaluation(_cfg())
    ev.evals, ev.random_baseline = [(9, 0.25)], 0.0
    # Execute
    e2, ev2 = EnergyTotals(2, 3), TestEvaluation(_cfg())
    e2.load_state_dict(json.loads(json.dumps(e.state_dict())))
    ev2.load_state_dict(json.loads(json.dumps(ev.state_dict())))
    # Assert: totals per term, per UAV, the battery left relative to the least-used member
    assert e2.terms["fly"] == 6.0 and e2.terms["total"] == 7.0 and e2.terms["agg_ch"] == 0.5
    np.testing.assert_array_equal(e2.per_uav, [[1.0, 2.0, 3.0], [4.0, 0.0, 0.0]])
    np.testing.assert_array_equal(e2.residual(3.0), [[3.0, 2.0, 1.0], [0.0, 3.0, 3.0]])
    assert ev2.evals == [(9, 0.25)] and ev2.random_baseline == 0.0 and ev2.references is None
    assert ev2.stage(10) == ev.stage(10)


@pytest.mark.parametrize("world", [
    [],                                                           # pd_chem (smoke)
    ["env.name=sd_fire"],
    ["env.name=gymnasium:make", "env.params={id: CartPole-v1}", "env.success=return>=475",
     "topology.explorer_uavs=4", "topology.envs_per_explorer=2"],
    ["env.name=mpe2.simple_spread_v4:parallel_env",
     "env.params={N: 3, max_cycles: 25, continuous_actions: false}",
     "topology.explorer_uavs=6", "topology.envs_per_explorer=2", "topology.uavs_per_cluster=6",
     "protocol.K=4", "protocol.eval_uavs=3"],
])
def test_the_builder_knows_the_spec_each_explorer_reports(tmp_path, world):
    # Prepare / Execute: the topology built from the config alone (no probe explorer first)
    from fedhub import runtime as rt
    from fedhub.actors import topology

    cfg = _cfg(*world)
    with rt.init(str(tmp_path), mode="local") as system:
        topo = topology.build(system, cfg, None)
        reported = [rt.get(e.spec.remote(), timeout=10) for es in topo.explorers for e in es]
    # Assert: the spec the cluster heads and learners were built with is every explorer's
    assert reported and all(r == topo.spec for r in reported)


def test_request_digest_hashes_every_byte_of_every_model_as_before():
    """The idempotency key reads the arrays' memory without copying it; it is still the sha256
    of their bytes (a digest stored before the change matches), and any one changed value, a
    reshaped array or a changed ε gives another key."""
    import hashlib

    from fedhub.actors.cluster_head import request_digest

    rng = np.random.default_rng(0)
    theta = {"l0.weight": rng.standard_normal((4, 3)).astype(np.float32),
             "l0.bias": np.arange(4, dtype=np.float32)[::2],  # not contiguous
             "steps": np.asarray(7, np.int64)}  # 0-d
    target = {k: np.array(v) for k, v in theta.items()}
    plan = {"round": 3, "learners": [0, 2]}

    h = hashlib.sha256(json.dumps(plan, sort_keys=True, default=str).encode())
    for params in (theta, target):
        for k in sorted(params):
            a = np.ascontiguousarray(params[k])
            h.update(k.encode())
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.tobytes())
    h.update(np.asarray([0.1, 0.4], np.float64).tobytes())
    key = request_digest(plan, theta, target, 0.1, 0.4)
    assert key == h.digest()

    flipped = {k: np.array(v) for k, v in theta.items()}
    flipped["l0.weight"][3, 2] = np.nextafter(flipped["l0.weight"][3, 2], np.float32(9))
    reshaped = dict(theta, **{"l0.weight": theta["l0.weight"].reshape(3, 4)})
    others = [request_digest(plan, flipped, target, 0.1, 0.4),
              request_digest(plan, reshaped, target, 0.1, 0.4),
              request_digest(plan, theta, target, 0.1 + 1e-12, 0.4),
              request_digest(dict(plan, round=4), theta, target, 0.1, 0.4)]
    assert key not in others and len(set(others)) == len(others)
