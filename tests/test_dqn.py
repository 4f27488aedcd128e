"""Double DQN and the batched K-learner update against hand-computed values and the loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fedhub.rl import dqn, policy

torch.set_num_threads(1)

# One linear layer (hidden=()): Q(s) = W s + b, small enough to do by hand.
THETA = {"l0.weight": np.array([[1.0, 0.0], [0.0, 1.0]], np.float32), "l0.bias": np.zeros(2, np.float32)}
TARGET = {"l0.weight": np.array([[5.0, 0.0], [0.0, 1.0]], np.float32), "l0.bias": np.zeros(2, np.float32)}


def one_transition(done=False):
    # Q_θ(s) = [1, 2] so Q(s, a=0) = 1; online Q_θ(s') = [1, 3] picks a* = 1;
    # target Q(s') = [5, 3]: double DQN bootstraps 3 (vanilla DQN would take 5).
    return {
        "obs": np.array([[[1.0, 2.0]]], np.float32),
        "action": np.array([[0]]),
        "reward": np.array([[1.0]], np.float32),
        "next_obs": np.array([[[1.0, 3.0]]], np.float32),
        "done": np.array([[done]]),
    }


def random_batch(k, b, obs_dim, n_actions, seed):
    rng = np.random.default_rng(seed)
    data = {
        "obs": rng.normal(size=(k, b, obs_dim)).astype(np.float32),
        "action": rng.integers(0, n_actions, (k, b)),
        "reward": rng.normal(size=(k, b)).astype(np.float32),
        "next_obs": rng.normal(size=(k, b, obs_dim)).astype(np.float32),
        "done": rng.random((k, b)) < 0.3,
    }
    return data, rng.uniform(0.2, 1.0, (k, b)).astype(np.float32)


def test_double_dqn_td_and_huber_loss_and_sgd_step_by_hand():
    # Prepare: y = 1 + 0.5 * 3 = 2.5, δ = 1 - 2.5 = -1.5; Huber(1.5) = 1.5 - 0.5 = 1; IS weight 0.5.
    cfg = dqn.DQNConfig(hidden=(), gamma=0.5, optimizer="sgd", lr=0.1)
    learner = dqn.BatchedLearner(2, 2, cfg)
    # Execute
    res = learner.update(THETA, TARGET, one_transition(), np.array([[0.5]], np.float32))
    # Assert: dL/dQ(s,0) = 0.5 * clip(δ, ±1) = -0.5, so W[0] -= 0.1 * (-0.5) * s and b[0] += 0.05.
    np.testing.assert_allclose(res.td_abs, [[1.5]])
    np.testing.assert_allclose(res.loss, [0.5])
    np.testing.assert_allclose(res.params["l0.weight"][0], [[1.05, 0.1], [0.0, 1.0]], rtol=1e-6)
    np.testing.assert_allclose(res.params["l0.bias"][0], [0.05, 0.0], rtol=1e-6)


def test_td_abs_by_hand_double_vanilla_and_terminal():
    # Execute
    double = dqn.td_abs(THETA, TARGET, one_transition(), gamma=0.5)
    vanilla = dqn.td_abs(THETA, TARGET, one_transition(), gamma=0.5, double_dqn=False)
    terminal = dqn.td_abs(THETA, TARGET, one_transition(done=True), gamma=0.5)
    # Assert: vanilla y = 1 + 0.5 * 5; terminal y = r = 1 (no bootstrap), so δ = 0.
    np.testing.assert_allclose(double, [[1.5]])
    np.testing.assert_allclose(vanilla, [[2.5]])
    np.testing.assert_allclose(terminal, [[0.0]])


@pytest.mark.parametrize("backend", dqn.BACKENDS)
@pytest.mark.parametrize("optimizer,grad_clip,double_dqn", [
    ("adam", None, True), ("adam", 0.05, True), ("sgd", None, True), ("sgd", 0.05, True), ("adam", None, False),
])
def test_batched_update_equals_k_learners_one_by_one(backend, optimizer, grad_clip, double_dqn):
    # Prepare
    k, b, obs_dim, n_actions = 5, 16, 6, 4
    lr = 1e-2 if optimizer == "adam" else 0.2
    cfg = dqn.DQNConfig(hidden=(32, 32), lr=lr, optimizer=optimizer, local_steps=3,
                        grad_clip=grad_clip, double_dqn=double_dqn, backend=backend)
    theta = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=1)
    target = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=2)
    data, weights = random_batch(k, b, obs_dim, n_actions, seed=3)
    # Execute
    batched = dqn.BatchedLearner(obs_dim, n_actions, cfg).update(theta, target, data, weights)
    loop = dqn.loop_update(theta, target, data, weights, cfg)
    # Assert: equal, and the update really moved each learner differently.
    for name in theta:
        assert batched.params[name].shape == (k, *theta[name].shape)
        np.testing.assert_allclose(batched.params[name], loop.params[name], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.td_abs, loop.td_abs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.loss, loop.loss, rtol=1e-5, atol=1e-7)
    moved = np.abs(batched.params["l0.weight"] - theta["l0.weight"]).max(axis=(1, 2))
    assert (moved > 1e-3).all()
    assert not np.allclose(batched.params["l0.weight"][0], batched.params["l0.weight"][1])


def test_grad_clip_bounds_each_learners_sgd_step_to_lr_times_clip():
    # Prepare: every learner's gradient norm here exceeds 0.05, so each is scaled to exactly 0.05.
    k, obs_dim, n_actions = 5, 6, 4
    cfg = dqn.DQNConfig(hidden=(32, 32), lr=0.2, optimizer="sgd", grad_clip=0.05)
    theta = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=1)
    target = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=2)
    data, weights = random_batch(k, 16, obs_dim, n_actions, seed=3)
    # Execute
    res = dqn.BatchedLearner(obs_dim, n_actions, cfg).update(theta, target, data, weights)
    # Assert: ||Δθ_k|| = lr * clip for every learner k
    step = np.sqrt(sum(((res.params[n] - theta[n][None]) ** 2).reshape(k, -1).sum(1) for n in theta))
    np.testing.assert_allclose(step, 0.2 * 0.05, rtol=1e-3)


def test_td_abs_is_measured_under_theta_before_the_local_steps():
    # Prepare
    cfg = dqn.DQNConfig(hidden=(16,), local_steps=4, gamma=0.9)
    theta = dqn.init_params(3, 2, cfg.hidden, seed=4)
    target = dqn.init_params(3, 2, cfg.hidden, seed=5)
    data, weights = random_batch(3, 8, 3, 2, seed=6)
    # Execute
    res = dqn.BatchedLearner(3, 2, cfg).update(theta, target, data, weights)
    # Assert: the numpy diagnostic of θ (not of the updated params) reproduces it.
    np.testing.assert_allclose(res.td_abs, dqn.td_abs(theta, target, data, 0.9), rtol=1e-5, atol=1e-6)
    updated0 = {n: v[0] for n, v in res.params.items()}
    first = {n: v[:1] for n, v in data.items()}
    assert not np.allclose(res.td_abs[:1], dqn.td_abs(updated0, target, first, 0.9), atol=1e-4)


def test_local_sgd_steps_reduce_the_loss_of_the_minibatch():
    # Prepare
    obs_dim, n_actions = 4, 3
    theta = dqn.init_params(obs_dim, n_actions, (32,), seed=7)
    data, weights = random_batch(2, 32, obs_dim, n_actions, seed=8)
    cfg = dqn.DQNConfig(hidden=(32,), optimizer="sgd", lr=0.2, local_steps=30)
    # Execute: the updated learners, evaluated again from their own params
    res = dqn.BatchedLearner(obs_dim, n_actions, cfg).update(theta, theta, data, weights)
    # One step's reported loss is that of the params given (before the step): lr barely matters.
    after = dqn.BatchedLearner(obs_dim, n_actions, dqn.DQNConfig(hidden=(32,), lr=1e-12))
    losses_after = [after.update({n: v[i] for n, v in res.params.items()}, theta,
                                 {c: x[i : i + 1] for c, x in data.items()}, weights[i : i + 1]).loss[0]
                    for i in range(2)]
    # Assert
    assert (np.array(losses_after) < 0.8 * res.loss).all()


def test_init_params_follow_the_params_convention_and_the_seed():
    # Execute
    p = dqn.init_params(5, 3, (8, 4), seed=0)
    again = dqn.init_params(5, 3, (8, 4), seed=0)
    # Assert
    assert {k: v.shape for k, v in p.items()} == {
        "l0.weight": (8, 5), "l0.bias": (8,), "l1.weight": (4, 8), "l1.bias": (4,),
        "l2.weight": (3, 4), "l2.bias": (3,),
    }
    assert all(v.dtype == np.float32 for v in p.values())
    assert np.abs(p["l0.weight"]).max() <= 1 / np.sqrt(5)
    assert all(np.array_equal(p[k], again[k]) for k in p)
    assert dqn.n_params(p) == 8 * 5 + 8 + 4 * 8 + 4 + 3 * 4 + 3


def test_numpy_forward_matches_the_torch_network():
    # Prepare
    p = dqn.init_params(5, 3, (8, 4), seed=1)
    net = dqn.QNet(dqn.layer_sizes(5, 3, (8, 4)))
    net.load_state_dict({k: torch.from_numpy(v) for k, v in p.items()})
    obs = np.random.default_rng(2).normal(size=(10, 5)).astype(np.float32)
    # Execute / Assert
    np.testing.assert_allclose(policy.q_values(p, obs), net(torch.from_numpy(obs)).detach().numpy(),
                               rtol=1e-5, atol=1e-6)


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError, match="'adam' or 'sgd'"):
        dqn.DQNConfig(optimizer="rmsprop")
    with pytest.raises(ValueError, match="'bmm' or 'vmap'"):
        dqn.DQNConfig(backend="jax")
    with pytest.raises(ValueError, match="local_steps"):
        dqn.DQNConfig(local_steps=0)


@pytest.mark.parametrize("backend", dqn.BACKENDS)
def test_a_fresh_minibatch_per_local_step_equals_the_loop_and_uses_each_batch(backend):
    # Prepare: 3 local steps, each learner's 3 minibatches of 8 side by side (minibatches = step)
    k, b, steps, obs_dim, n_actions = 4, 8, 3, 6, 4
    cfg = dqn.DQNConfig(hidden=(32,), lr=1e-2, local_steps=steps, backend=backend)
    theta = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=1)
    target = dqn.init_params(obs_dim, n_actions, cfg.hidden, seed=2)
    data, weights = random_batch(k, steps * b, obs_dim, n_actions, seed=3)
    learner = dqn.BatchedLearner(obs_dim, n_actions, cfg)
    # Execute
    res = learner.update(theta, target, data, weights, batches=steps)
    loop = dqn.loop_update(theta, target, data, weights, cfg, batches=steps)
    # Assert: the batched update is the loop's; |δ| covers every draw; the first minibatch's |δ|
    # is θ's (as `td_abs` scores it), later ones the moved local model's
    for name in theta:
        np.testing.assert_allclose(res.params[name], loop.params[name], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res.td_abs, loop.td_abs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res.loss, loop.loss, rtol=1e-5, atol=1e-7)
    assert res.td_abs.shape == (k, steps * b)
    under_theta = dqn.td_abs(theta, target, data, cfg.gamma, cfg.double_dqn)
    np.testing.assert_allclose(res.td_abs[:, :b], under_theta[:, :b], rtol=1e-5, atol=1e-6)
    assert not np.allclose(res.td_abs[:, b:], under_theta[:, b:], rtol=1e-3)
    # Negative control: training every step on the first minibatch gives another model
    first = {c: v[:, :b] for c, v in data.items()}
    same = learner.update(theta, target, first, weights[:, :b])
    assert not np.allclose(same.params["l0.weight"], res.params["l0.weight"], rtol=1e-4)
    # Minibatches that are neither 1 nor local_steps, or do not split the draws, are refused
    with pytest.raises(ValueError, match="minibatches"):
        learner.update(theta, target, data, weights, batches=2)
    odd = {c: v[:, :-1] for c, v in data.items()}
    with pytest.raises(ValueError, match="do not split"):
        learner.update(theta, target, odd, weights[:, :-1], batches=steps)
