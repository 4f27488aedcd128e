"""`dqn.optimizer_state: federated`: Adam's moments travel with θ, are averaged with it at both
levels and are committed with it (fedhub.rl.optstate)."""

from __future__ import annotations

import numpy as np
import pytest
import support

from fedhub import config
from fedhub.job import driver
from fedhub.journal import rundir
from fedhub.rl import dqn, optstate, strategies
from fedhub.rl.dqn_config import DQNConfig

FEDERATED = ["runtime.mode=local", "dqn.optimizer_state=federated"]


def _data(rng, k: int, n: int) -> dict:
    return {"obs": rng.normal(size=(k, n, 4)).astype(np.float32),
            "action": rng.integers(0, 2, (k, n)),
            "reward": rng.normal(size=(k, n)).astype(np.float32),
            "next_obs": rng.normal(size=(k, n, 4)).astype(np.float32),
            "done": (rng.random((k, n)) < 0.1).astype(np.float32)}


def _some_state(theta: dict, rng, step: int = 7) -> dict:
    st = optstate.fresh(theta)
    for key in optstate.moments(st):
        st[key] = (np.abs(rng.normal(size=st[key].shape)) * 1e-3).astype(np.float32)
    st[optstate.STEP] = np.asarray(step, np.int64)
    return st


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float(np.abs(a[k] - b[k]).max()) for k in a)


@pytest.mark.parametrize("backend", ["bmm", "vmap"])
def test_the_batched_update_from_a_state_equals_torch_adam_continued_from_it(backend):
    # Prepare: 3 learners, 4 local steps of their own minibatches, from a non-trivial state.
    rng = np.random.default_rng(0)
    cfg = DQNConfig(hidden=(8, 8), local_steps=4, backend=backend)
    theta, target = dqn.init_params(4, 2, (8, 8), 1), dqn.init_params(4, 2, (8, 8), 2)
    data, w = _data(rng, 3, 4 * 16), np.ones((3, 64), np.float32)
    state = _some_state(theta, rng)
    # Execute
    ours = dqn.BatchedLearner(4, 2, cfg).update(theta, target, data, w, batches=4, moments=state)
    ref = dqn.loop_update(theta, target, data, w, cfg, batches=4, moments=state)
    fresh = dqn.BatchedLearner(4, 2, cfg).update(theta, target, data, w, batches=4)
    # Assert: the same parameters and moments as torch.optim.Adam given that state; a fresh
    # start is another result (the state is really used) and carries no moments.
    assert _max_diff(ours.params, ref.params) < 1e-6
    assert _max_diff(ours.moments, ref.moments) < 1e-8
    assert set(ours.moments) == set(optstate.moments(state))
    assert _max_diff(ours.params, fresh.params) > 1e-4 and fresh.moments is None


def test_two_rounds_that_carry_the_state_equal_one_long_adam_run():
    # Prepare: K = 1, 2 x 4 local steps against 8 in one call, the same minibatches in order.
    rng = np.random.default_rng(1)
    theta, target = dqn.init_params(4, 2, (8, 8), 1), dqn.init_params(4, 2, (8, 8), 2)
    data, w = _data(rng, 1, 8 * 16), np.ones((1, 128), np.float32)
    half = {c: (v[:, :64], v[:, 64:]) for c, v in data.items()}
    long_ = dqn.BatchedLearner(4, 2, DQNConfig(hidden=(8, 8), local_steps=8))
    short = dqn.BatchedLearner(4, 2, DQNConfig(hidden=(8, 8), local_steps=4))
    # Execute
    whole = long_.update(theta, target, data, w, batches=8, moments=optstate.fresh(theta))
    first = short.update(theta, target, {c: v[0] for c, v in half.items()}, w[:, :64], batches=4,
                         moments=optstate.fresh(theta))
    state = optstate.advanced(optstate.fresh(theta), {k: v[0] for k, v in first.moments.items()}, 4)
    second = short.update({k: v[0] for k, v in first.params.items()}, target,
                          {c: v[1] for c, v in half.items()}, w[:, 64:], batches=4, moments=state)
    # Assert: bit for bit, and the step count is the local steps taken.
    assert _max_diff(whole.params, second.params) == 0.0
    assert optstate.step(state) == 4


def test_the_state_is_checked_against_the_parameters():
    theta = dqn.init_params(4, 2, (8,), 0)
    good = optstate.fresh(theta)
    optstate.check(good, theta)
    with pytest.raises(ValueError, match="missing"):
        optstate.check({k: v for k, v in good.items() if k != "v/l0.bias"}, theta)
    with pytest.raises(ValueError, match="shape"):
        optstate.check({**good, "m/l0.weight": np.zeros((3, 3), np.float32)}, theta)
    with pytest.raises(ValueError, match="non-negative"):
        optstate.check({**good, "v/l1.bias": -np.ones(2, np.float32)}, theta)
    with pytest.raises(ValueError, match="not finite"):
        optstate.check({**good, "m/l1.bias": np.full(2, np.nan, np.float32)}, theta)
    with pytest.raises(ValueError, match="step"):
        optstate.check({**good, "step": np.asarray(-1)}, theta)
    with pytest.raises(ValueError, match="moments given"):
        dqn.BatchedLearner(4, 2, DQNConfig(hidden=(8,), optimizer="sgd")).update(
            theta, theta, _data(np.random.default_rng(0), 1, 8), np.ones((1, 8), np.float32),
            moments=good)


def test_moments_are_averaged_over_the_accepted_updates_with_their_weights():
    # Prepare: three updates, the last one non-finite (rejected by the check).
    ref = {"w": np.zeros(3, np.float32)}
    updates = [{"w": np.full(3, 1.0, np.float32)}, {"w": np.full(3, 2.0, np.float32)},
               {"w": np.full(3, np.nan, np.float32)}]
    moments = [{"m/w": np.full(3, 1.0, np.float32)}, {"m/w": np.full(3, 4.0, np.float32)},
               {"m/w": np.full(3, 1e9, np.float32)}]
    agg = strategies.Aggregator(strategies.FedAvg(), strategies.UpdateCheck(min_updates=9))
    # Execute
    out = agg.aggregate(0, ref, updates, weights=[1, 3, 1], moments=moments)
    # Assert: (1·1 + 3·4) / 4; the rejected update's moments are not in it.
    np.testing.assert_allclose(out.moments["m/w"], 13 / 4)
    assert [r["index"] for r in out.rejected] == [2]
    assert agg.aggregate(0, ref, updates[:2]).moments is None
    with pytest.raises(ValueError, match="moment sets"):
        agg.aggregate(0, ref, updates, moments=moments[:2])


def test_the_config_refuses_federated_moments_without_adam_or_an_averaging_strategy():
    config.load(support.SMOKE, ["dqn.optimizer_state=federated", "aggregation.global.name=fedadam"])
    with pytest.raises(config.ConfigError, match="optimizer: adam"):
        config.load(support.SMOKE, ["dqn.optimizer_state=federated", "dqn.optimizer=sgd"])
    for level in ("cluster", "global"):
        with pytest.raises(config.ConfigError, match=f"aggregation.{level}.name"):
            config.load(support.SMOKE, ["dqn.optimizer_state=federated",
                                        f"aggregation.{level}.name=median"])


def _moments_and_theta(run_dir) -> tuple[dict, dict]:
    d = rundir.newest_global(run_dir)
    return rundir.read_moments(d), rundir.read_global(d)[0]


def _federated_process_cfg():
    from fedhub.tools import crashpoints

    return crashpoints.job_config(support.SMOKE, "process", ["dqn.optimizer_state=federated"])


@pytest.fixture(scope="module")
def straight_federated(tmp_path_factory):
    """The smoke run federated in process mode, once straight through (read only)."""
    run_dir = tmp_path_factory.mktemp("straight-federated")
    driver.train(_federated_process_cfg(), run_dir)
    return run_dir


@pytest.mark.fault
@pytest.mark.parametrize(("point", "nth", "action"), [
    ("state/write global.npz", 2, "sigkill"),          # the global server, inside its commit
    ("explog/write payload collected", 2, "exit"),     # a cluster head, while logging a round
], ids=["server-commit", "cluster-head-log"])
def test_a_killed_writer_continues_the_state_bit_for_bit(straight_federated, tmp_path, point,
                                                          nth, action):
    # Prepare
    from fedhub.tools import crashpoints

    cfg = _federated_process_cfg()
    # Execute: the same run, the writer killed at the point (restarted in place; the server
    # restores θ and the moments from the last complete generation, a cluster head rebuilds its
    # round from the log and asks its learners again with the same state).
    out = crashpoints.run_point(cfg, tmp_path / "killed", point, nth, action)
    # Assert: the kill happened, the run is whole, and θ and the moments are the straight run's
    # bit for bit; the step count is local_steps per learning round.
    assert out.fired and out.ok, out
    killed = next((tmp_path / "killed").glob("*/run"))
    (m1, th1), (m2, th2) = _moments_and_theta(straight_federated), _moments_and_theta(killed)
    assert _max_diff(th1, th2) == 0.0 and _max_diff(m1, m2) == 0.0
    learned = {r["round"] for r in support.rows(straight_federated, "cluster")
               if r["td_loss"] is not None}
    assert optstate.step(m1) == len(learned) * cfg.protocol.local_steps > 0


@pytest.mark.fault
def test_without_federated_state_the_same_run_ends_elsewhere_and_stores_no_moments(
        straight_federated, tmp_path):
    # Negative control of the test above: a fresh state each round, otherwise the same run.
    from fedhub.tools import crashpoints

    driver.train(crashpoints.job_config(support.SMOKE, "process"), tmp_path)
    th1, (m3, th3) = _moments_and_theta(straight_federated)[1], _moments_and_theta(tmp_path)
    assert m3 == {} and _max_diff(th1, th3) > 1e-4


def test_a_run_dir_cannot_be_continued_under_the_other_optimizer_state(smoke_copy):
    # Refused before any actor starts (a resume may not change dqn.*; the global server's own
    # check stays for a state folder written before folders carried the config's digest)
    cfg = config.load(support.SMOKE, [*FEDERATED, "run.rounds=8"])
    with pytest.raises(driver.RunError, match="changed dqn.optimizer_state: 'fresh' -> 'federated'"):
        driver.train(cfg, smoke_copy, resume=True)



def test_an_update_whose_moments_cannot_be_averaged_is_rejected_not_averaged():
    # Prepare: three finite updates; one sends NaN moments, one a negative second moment.
    ref = {"w": np.zeros(2, np.float32)}
    updates = {"w": np.ones((3, 2), np.float32)}
    moments = {"m/w": np.array([[1, 1], [np.nan, 1], [3, 3]], np.float32),
               "v/w": np.array([[1, 1], [1, 1], [-1, 1]], np.float32)}
    agg = strategies.Aggregator(strategies.FedAvg(), strategies.UpdateCheck(enabled=False))
    # Execute
    out = agg.aggregate(0, ref, updates, moments=moments)
    # Assert: both are rejected as `bad_moments`; the model and the moments are the first's.
    assert [(r["index"], r["reason"]) for r in out.rejected] == [(1, "bad_moments"), (2, "bad_moments")]
    assert out.accepted == [0]
    np.testing.assert_array_equal(out.moments["m/w"], [1, 1])
    # Every update bad: nothing accepted, θ and the moments stay (the callers keep theirs).
    moments["m/w"][0, 0] = np.inf
    assert agg.aggregate(0, ref, updates, moments=moments).params is None
