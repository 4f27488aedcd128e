"""Aggregation strategies, the update check and Byzantine corruption, against hand-computed
values; the config section; FedProx's term in the batched update; a server optimiser's state
through the server's commit and restore."""

from __future__ import annotations

import numpy as np
import pytest

from fedhub import config
from fedhub.rl import fedavg, strategies
from fedhub.rl.strategies import Aggregator, UpdateCheck, make


def P(*vals):
    """Params with one parameter `w` of shape [len(vals)]."""
    return {"w": np.asarray(vals, np.float32)}


def listed(*rows):
    return [P(*r) for r in rows]


REF = P(0.0, 0.0)


# ---- strategies --------------------------------------------------------------------------------


def test_fedavg_weights_by_transitions_used():
    # Prepare: two updates, the second used three times the transitions.
    ups = listed((1.0, 2.0), (3.0, 4.0))
    # Execute
    out = make("fedavg").aggregate(0, REF, ups, np.array([1.0, 3.0]))
    # Assert: (1·1 + 3·3)/4 = 2.5, (1·2 + 3·4)/4 = 3.5
    np.testing.assert_allclose(out["w"], [2.5, 3.5])


def test_fedavg_with_equal_budgets_is_bit_identical_to_plain_average():
    rng = np.random.default_rng(0)
    stacked = {"w": rng.normal(size=(16, 7, 3)).astype(np.float32),
               "b": rng.normal(size=(16, 3)).astype(np.float32)}
    models = [{k: v[i] for k, v in stacked.items()} for i in range(3)]
    plain_s, plain_l = fedavg.fedavg(stacked), fedavg.fedavg(models)
    agg = Aggregator(make("fedavg"), UpdateCheck())
    ref = {k: np.zeros_like(v[0]) for k, v in stacked.items()}
    got_s = agg.aggregate(0, ref, stacked, np.full(16, 64.0)).params
    got_l = agg.aggregate(0, ref, models, np.full(3, 512.0)).params
    for k in stacked:
        assert got_s[k].tobytes() == plain_s[k].tobytes()
        assert got_l[k].tobytes() == plain_l[k].tobytes()


def test_fedprox_configures_mu_and_averages_like_fedavg():
    s = make("fedprox", mu=0.5)
    assert s.configure_round(3) == {"prox_mu": 0.5}
    assert make("fedavg").configure_round(3) == {}
    np.testing.assert_allclose(s.aggregate(0, REF, listed((1, 1), (3, 5)), np.ones(2))["w"], [2, 3])


def test_server_optimisers_one_step_by_hand():
    # Δ = FedAvg − θ = 0.1 everywhere; m0 = 0, v0 = τ² = 1e-6; β1 = 0.9, β2 = 0.99, η = 0.01.
    ups, ref = listed((0.1, 0.1)), P(0.0, 0.0)
    m = 0.1 * 0.1  # (1 − β1) Δ
    expect = {
        "fedadam": 0.01 * m / (np.sqrt(0.99e-6 + 0.01 * 0.01) + 1e-3),
        # v0 < Δ²: sign(v − Δ²) = −1, so v = v0 + (1 − β2) Δ²
        "fedyogi": 0.01 * m / (np.sqrt(1e-6 + 0.01 * 0.01) + 1e-3),
        "fedadagrad": 0.01 * m / (np.sqrt(1e-6 + 0.01) + 1e-3),
    }
    for name, want in expect.items():
        s = make(name, eta=0.01, beta1=0.9, beta2=0.99, tau=1e-3)
        out = s.aggregate(0, ref, ups, np.ones(1))
        np.testing.assert_allclose(out["w"], [want, want], rtol=1e-6, err_msg=name)
        assert int(s.state_dict()["steps"]) == 1


def test_fedadam_second_step_uses_its_state_and_the_state_round_trips():
    ref = P(0.0)
    a = make("fedadam", eta=0.1, beta1=0.5, beta2=0.5, tau=0.01)
    a.aggregate(0, ref, listed((1.0,)), np.ones(1))           # m = 0.5, v = 0.5·1e-4 + 0.5
    b = make("fedadam", eta=0.1, beta1=0.5, beta2=0.5, tau=0.01)
    b.load_state_dict({k: v.copy() for k, v in a.state_dict().items()})
    out_a = a.aggregate(1, ref, listed((-1.0,)), np.ones(1))  # m = 0.25 − 0.5, v = 0.5 v + 0.5
    out_b = b.aggregate(1, ref, listed((-1.0,)), np.ones(1))
    v = 0.5 * (0.5 * 1e-4 + 0.5) + 0.5
    np.testing.assert_allclose(out_a["w"], [0.1 * (-0.25) / (np.sqrt(v) + 0.01)], rtol=1e-6)
    assert out_a["w"].tobytes() == out_b["w"].tobytes()


def test_median_and_trimmed_mean_by_hand():
    ups = listed((1.0, 2.0), (5.0, 3.0), (3.0, 10.0), (2.0, 100.0))
    np.testing.assert_allclose(make("median").aggregate(0, REF, ups, np.ones(4))["w"], [2.5, 6.5])
    # trim 0.25 of 4: drop the lowest and highest of each coordinate
    np.testing.assert_allclose(make("trimmed_mean", trim=0.25).aggregate(0, REF, ups, np.ones(4))["w"],
                               [2.5, 6.5])
    # trim 0.1 of 4 drops nothing: the plain mean
    np.testing.assert_allclose(make("trimmed_mean", trim=0.1).aggregate(0, REF, ups, np.ones(4))["w"],
                               [2.75, 28.75])
    # stacked input gives the same
    st = {"w": np.stack([u["w"] for u in ups])}
    np.testing.assert_allclose(make("median").aggregate(0, REF, st, np.ones(4))["w"], [2.5, 6.5])


def test_krum_and_multi_krum_by_hand():
    # 1-D updates 0, 1, 2, 3, 100; f = 1 → each score sums the n − f − 2 = 2 nearest squared
    # distances: 0 → 1+4 = 5, 1 → 1+1 = 2, 2 → 1+1 = 2, 3 → 1+4 = 5, 100 → 97²+98².
    ref = P(0.0)
    ups = listed((0.0,), (1.0,), (2.0,), (3.0,), (100.0,))
    k = make("krum", f=1, m=1)
    assert k.select(ref, ups).tolist() == [1]  # ties keep the first
    np.testing.assert_allclose(k.aggregate(0, ref, ups, np.ones(5))["w"], [1.0])
    mk = make("krum", f=1, m=3)
    assert mk.select(ref, ups).tolist() == [1, 2, 0]
    np.testing.assert_allclose(mk.aggregate(0, ref, ups, np.array([1, 1, 2, 1, 1.0]))["w"], [1.25])


def test_user_strategy_by_import_path():
    s = make(f"{__name__}:Largest", pick=1)
    out = s.aggregate(0, REF, listed((1, 1), (9, 9), (3, 3)), np.ones(3))
    np.testing.assert_allclose(out["w"], [9, 9])
    with pytest.raises(strategies.StrategyError, match="not a subclass"):
        make(f"{__name__}:P")
    with pytest.raises(strategies.StrategyError, match="cannot import"):
        make("no_such_module_xyz:Thing")


class _LargestParams(strategies.BaseModel):
    pick: int = 1


class Largest(strategies.Strategy):
    """A user's strategy: the update with the largest delta norm (for the test only)."""

    Params = _LargestParams

    def aggregate(self, round_, reference, updates, weights):
        x = strategies.flat_deltas(reference, updates)
        return dict(updates[int(np.argmax(np.linalg.norm(x, axis=1)))])


def test_strategy_parameters_are_checked():
    with pytest.raises(strategies.StrategyError) as e:
        make("trimmed_mean", trim=0.7)
    assert e.value.key == "trim"
    with pytest.raises(strategies.StrategyError) as e:
        make("fedavg", mu=1)
    assert e.value.key == "mu"
    with pytest.raises(strategies.StrategyError, match="allowed fedavg"):
        make("fedfoo")


# ---- the update check --------------------------------------------------------------------------


def test_check_rejects_non_finite_and_outlying_norms():
    # delta norms 1, 1.2, 0.9, 50 → median 1.1, threshold 11: the 50 goes, and so does the NaN.
    ups = listed((1.0, 0.0), (0.0, 1.2), (0.9, 0.0), (50.0, 0.0), (np.nan, 0.0))
    acc, rej = UpdateCheck(norm_factor=10.0).check(REF, ups, list("abcde"))
    assert acc == [0, 1, 2]
    assert [(r["name"], r["reason"]) for r in rej] == [("d", "norm"), ("e", "non_finite")]
    assert rej[0]["threshold"] == pytest.approx(11.0)


def test_check_tells_an_overflowing_norm_from_a_non_finite_value():
    # |δ|² of 1e30 overflows float32: a finite update with an infinite norm is an outlier
    # ("norm"), not a non-finite one; the NaN and the inf are "non_finite".
    ups = listed((1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (1e30, 0.0), (np.inf, 0.0), (0.0, np.nan))
    acc, rej = UpdateCheck().check(REF, ups, list("abcdef"))
    assert acc == [0, 1, 2]
    assert [(r["name"], r["reason"]) for r in rej] == [("d", "norm"), ("e", "non_finite"),
                                                        ("f", "non_finite")]
    assert rej[0]["norm"] == np.inf


def test_check_floor_and_minimum_count():
    # Everyone nearly still: median 0, but norms under the floor are never rejected.
    acc, rej = UpdateCheck(norm_floor=1e-3).check(REF, listed((0, 0), (0, 0), (0, 5e-4)), list("abc"))
    assert acc == [0, 1, 2] and rej == []
    # Two updates: a median of two says nothing, only non-finite values are rejected.
    acc, rej = UpdateCheck().check(REF, listed((1, 0), (500, 0)), list("ab"))
    assert acc == [0, 1] and rej == []
    # Disabled: everything passes, even NaN (negative control for the byzantine tests).
    acc, rej = UpdateCheck(enabled=False).check(REF, listed((np.nan, 0), (1, 0)), list("ab"))
    assert acc == [0, 1] and rej == []


def test_aggregator_goes_on_with_the_rest_and_returns_none_when_nothing_counts():
    agg = Aggregator(make("fedavg"), UpdateCheck())
    out = agg.aggregate(0, REF, listed((1, 1), (3, 3), (2, 2), (np.inf, 0)), [1, 1, 2, 1])
    np.testing.assert_allclose(out.params["w"], [2, 2])  # (1 + 3 + 2·2)/4
    assert out.accepted == [0, 1, 2] and out.rejected[0]["index"] == 3
    none = agg.aggregate(0, REF, listed((np.nan, 0), (np.nan, 1)), None)
    assert none.params is None and len(none.rejected) == 2


def test_corrupt_by_hand():
    ref, up = P(1.0, 1.0), P(2.0, 0.0)   # Δ = (1, −1)
    np.testing.assert_allclose(strategies.corrupt(up, ref, "scale", 50)["w"], [51, -49])
    np.testing.assert_allclose(strategies.corrupt(up, ref, "signflip", 1)["w"], [0, 2])
    assert np.isnan(strategies.corrupt(up, ref, "nan")["w"]).all()


# ---- config ------------------------------------------------------------------------------------


def test_config_section_round_trips_and_names_bad_keys():
    cfg = config.load(config.resolve("smoke"), ["aggregation.global.name=fedyogi",
                                                 "aggregation.global.eta=0.05",
                                                 "aggregation.cluster.name=krum",
                                                 "aggregation.cluster.f=2"])
    assert cfg.aggregation.global_.params() == {"eta": 0.05}
    assert "global: {name: fedyogi, eta: 0.05}" in config.dump(cfg)
    assert config.loads(config.dump(cfg)) == cfg
    bad = {"aggregation.cluster.name=fedadam": "aggregation.cluster.name",
           "aggregation.global.trim=0.9": "aggregation.global.trim",
           "aggregation.global.name=fedfoo": "aggregation.global.name",
           "aggregation.check.norm_factor=1": "aggregation.check.norm_factor",
           "aggregation.clusters.name=median": "aggregation.clusters"}
    for override, path in bad.items():
        with pytest.raises(config.ConfigError) as e:
            config.load(config.resolve("smoke"), [override])
        assert e.value.path == path, (override, str(e.value))


# ---- FedProx in the learners' loss -------------------------------------------------------------


def _update_inputs(k=3, b=16, obs_dim=5, n_actions=3, seed=0):
    from fedhub.rl import dqn

    rng = np.random.default_rng(seed)
    theta = dqn.init_params(obs_dim, n_actions, (8,), seed)
    target = dqn.init_params(obs_dim, n_actions, (8,), seed + 1)
    data = {"obs": rng.normal(size=(k, b, obs_dim)).astype(np.float32),
            "action": rng.integers(0, n_actions, (k, b)),
            "reward": rng.normal(size=(k, b)).astype(np.float32),
            "next_obs": rng.normal(size=(k, b, obs_dim)).astype(np.float32),
            "done": (rng.random((k, b)) < 0.1).astype(np.float32)}
    return theta, target, data, np.ones((k, b), np.float32)


@pytest.mark.parametrize("backend", ["bmm", "vmap"])
def test_fedprox_term_matches_the_reference_and_pulls_towards_theta(backend):
    from fedhub.rl import dqn

    cfg = dqn.DQNConfig(hidden=(8,), local_steps=8, lr=0.05, backend=backend, optimizer="sgd")
    theta, target, data, w = _update_inputs()
    learner = dqn.BatchedLearner(5, 3, cfg)
    free = learner.update(theta, target, data, w)
    zero = learner.update(theta, target, data, w, prox_mu=0.0)
    prox = learner.update(theta, target, data, w, prox_mu=2.0)
    ref = dqn.loop_update(theta, target, data, w, cfg, prox_mu=2.0)
    for k in theta:
        assert free.params[k].tobytes() == zero.params[k].tobytes()  # μ = 0 is the plain update
        np.testing.assert_allclose(prox.params[k], ref.params[k], rtol=1e-4, atol=1e-5)

    def dist(res):
        return sum(float(((res.params[k] - theta[k][None]) ** 2).sum()) for k in theta)

    assert dist(prox) < dist(free)


# ---- a server optimiser's state survives the server -------------------------------------------


def test_server_strategy_state_is_committed_and_restored(tmp_path):
    from fedhub.actors.explorer import Explorer
    from fedhub.actors.global_server import GlobalServer

    cfg = config.to_dict(config.load(config.resolve("smoke"), ["aggregation.global.name=fedadam"]))
    spec = Explorer("pd_chem", {}, 1, 1, 0, 0).spec()
    a = GlobalServer(cfg, spec)
    models = [{k: v + 0.01 * (i + 1) for k, v in a.theta.items()} for i in range(2)]
    a.theta = a.aggregator.aggregate(0, a.theta, models, [1, 1]).params
    a._save(str(tmp_path / "state"))
    b = GlobalServer(cfg, spec)
    assert b.aggregator.strategy.state_dict()["steps"] == 0
    b._restore(str(tmp_path / "state"))
    sa, sb = a.aggregator.strategy.state_dict(), b.aggregator.strategy.state_dict()
    assert sorted(sa) == sorted(sb) and int(sb["steps"]) == 1
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k])


def test_a_failed_round_leaves_the_server_strategy_state_as_before():
    from fedhub.actors.explorer import Explorer
    from fedhub.actors.global_server import GlobalServer

    cfg = config.to_dict(config.load(config.resolve("smoke"), ["aggregation.global.name=fedyogi"]))
    gs = GlobalServer(cfg, Explorer("pd_chem", {}, 1, 1, 0, 0).spec())
    models = [{k: v + 0.01 for k, v in gs.theta.items()}]
    gs.theta = gs.aggregator.aggregate(0, gs.theta, models, [1]).params
    gs.completed = 0
    before = {k: v.copy() for k, v in gs.aggregator.strategy.state_dict().items()}

    def failing_round(t):  # aggregates (the strategy moves on), then a cluster head is lost
        gs.aggregator.aggregate(t, gs.theta, models, [1])
        raise RuntimeError("cluster head lost")

    gs._round = failing_round
    with pytest.raises(RuntimeError, match="lost"):
        gs.run_round(1)
    after = gs.aggregator.strategy.state_dict()
    assert int(after["steps"]) == 1
    for k, v in before.items():
        np.testing.assert_array_equal(after[k], v)


def test_server_optimiser_state_continues_across_a_resume(tmp_path):
    from fedhub.job import driver, prepare
    from fedhub.journal import rundir

    # Prepare: 2 rounds with FedAdam at the server, the run stops there
    over = ["runtime.mode=local", "aggregation.global.name=fedadam"]
    cfg = config.load(config.resolve("smoke"), [*over, "run.rounds=2"])
    d = prepare.new_run_dir(cfg, tmp_path / "r")
    driver.train(cfg, d)
    steps = int(rundir.read_strategy_state(rundir.newest_global(d))["steps"])
    # Execute: resume for one more round (a new server process restores from the run dir)
    driver.train(config.load(config.resolve("smoke"), [*over, "run.rounds=3"]), d, resume=True)
    # Assert: the moments were restored and advanced once more, not restarted from zero
    state = rundir.read_strategy_state(rundir.newest_global(d))
    assert steps == 2 and int(state["steps"]) == 3
    assert all(np.isfinite(v).all() for v in state.values())
