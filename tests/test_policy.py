"""The numpy policy: hand-computed Q values, ε-greedy frequencies, the ε schedule, no torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from support import ROOT

from fedhub.rl import policy

# h = relu(s0 - s1); Q = [2h, -h + 1]
PARAMS = {
    "l0.weight": np.array([[1.0, -1.0]], np.float32),
    "l0.bias": np.zeros(1, np.float32),
    "l1.weight": np.array([[2.0], [-1.0]], np.float32),
    "l1.bias": np.array([0.0, 1.0], np.float32),
}


def test_q_values_by_hand_including_the_relu():
    # Execute
    q = policy.q_values(PARAMS, np.array([[3.0, 1.0], [1.0, 3.0]], np.float32))
    # Assert: h = 2 -> [4, -1]; h = relu(-2) = 0 -> [0, 1]
    np.testing.assert_allclose(q, [[4.0, -1.0], [0.0, 1.0]])
    assert q.dtype == np.float32
    np.testing.assert_array_equal(policy.greedy(PARAMS, np.array([[3.0, 1.0], [1.0, 3.0]])), [0, 1])


def test_epsilon_greedy_extremes_and_frequency():
    # Prepare: obs whose greedy action is 0
    obs = np.tile(np.array([[3.0, 1.0]], np.float32), (20_000, 1))
    rng = np.random.default_rng(0)
    # Execute
    greedy = policy.epsilon_greedy(PARAMS, obs, 0.0, rng)
    half = policy.epsilon_greedy(PARAMS, obs, 0.5, rng)
    per_row = policy.epsilon_greedy(PARAMS, obs[:4], np.array([0.0, 0.0, 0.0, 0.0]), rng)
    # Assert: P(greedy) = 1 - ε + ε / n_actions = 0.75 at ε = 0.5 (σ ≈ 0.003)
    assert (greedy == 0).all() and greedy.dtype == np.int64
    assert abs((half == 0).mean() - 0.75) < 0.015
    assert set(np.unique(half)) == {0, 1}
    assert (per_row == 0).all()


def test_linear_epsilon_schedule():
    assert policy.linear_epsilon(0, 1.0, 0.1, 10) == pytest.approx(1.0)
    assert policy.linear_epsilon(5, 1.0, 0.1, 10) == pytest.approx(0.55)
    assert policy.linear_epsilon(10, 1.0, 0.1, 10) == pytest.approx(0.1)
    assert policy.linear_epsilon(99, 1.0, 0.1, 10) == pytest.approx(0.1)


def test_bad_param_names_are_rejected():
    with pytest.raises(KeyError, match="l0"):
        policy.q_values({"w": np.zeros((2, 2))}, np.zeros((1, 2)))


def test_policy_import_does_not_import_torch():
    # Execute
    out = subprocess.run(
        [sys.executable, "-c", "import sys, fedhub.rl.policy; print('torch' in sys.modules)"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    # Assert
    assert out.stdout.strip() == "False"


def test_the_global_server_is_built_without_torch():
    # Prepare: a fresh interpreter, as a Ray worker (which preloads nothing) builds the server
    code = ("import sys\n"
            "from fedhub import config\n"
            "from fedhub.actors.global_server import GlobalServer\n"
            "GlobalServer(config.load('configs/smoke.yaml'), {'obs_dim': 12, 'n_actions': 11})\n"
            "print('torch' in sys.modules)")
    # Execute
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         check=True, cwd=ROOT)
    # Assert: θ's initialisation is numpy's; only the Learners import torch
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("lead", [(7,), (5, 8), (2, 3, 4)])
def test_td_abs_does_not_depend_on_the_leading_shape(lead):
    # Prepare: the same transitions as [R, b] (a diagnostic's draws) and as one flat batch
    rng = np.random.default_rng(len(lead))
    theta, target = (_numpy_params(rng) for _ in range(2))
    n = int(np.prod(lead))
    flat = {"obs": rng.normal(size=(n, 6)).astype(np.float32),
            "next_obs": rng.normal(size=(n, 6)).astype(np.float32),
            "action": rng.integers(0, 3, n), "reward": rng.normal(size=n).astype(np.float32),
            "done": rng.random(n) < 0.2, "discount": rng.random(n).astype(np.float32)}
    shaped = {c: v.reshape(*lead, *v.shape[1:]) for c, v in flat.items()}
    # Execute
    td = policy.td_abs(theta, target, shaped, 0.99)
    # Assert: bit for bit the flat batch's values, in the caller's shape
    assert td.shape == lead and td.dtype == np.float32
    np.testing.assert_array_equal(td.reshape(-1), policy.td_abs(theta, target, flat, 0.99))
    y = flat["reward"] + flat["discount"] * (1 - flat["done"]) * np.take_along_axis(
        policy.q_values(target, flat["next_obs"]),
        policy.q_values(theta, flat["next_obs"]).argmax(-1)[:, None], -1)[:, 0]
    q_sa = np.take_along_axis(policy.q_values(theta, flat["obs"]), flat["action"][:, None], -1)[:, 0]
    np.testing.assert_allclose(td.reshape(-1), np.abs(q_sa - y), rtol=1e-5, atol=1e-6)


def _numpy_params(rng):
    return policy.init_params(6, 3, (16,), seed=int(rng.integers(1 << 30)))
