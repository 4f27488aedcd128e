"""The stronger hand-written baselines (lead pursuit, plume-aware), their registry in
`envs.evaluate`, and SD-Fire's optional interception features (off = the paper's observation)."""

from __future__ import annotations

import numpy as np
import pytest

from fedhub import envs


@pytest.mark.parametrize("name,strong", [("sd_fire", "lead_pursuit"), ("pd_chem", "plume_aware")])
def test_strong_baseline_beats_random_and_the_straight_heuristic_on_the_same_episodes(name, strong):
    # Prepare / Execute: one fixed seed, the same episodes for every policy
    res = {p: envs.evaluate(name, p, n_episodes=100, seed=3, n_uavs=2) for p in envs.baseline_names(name)}
    # Assert
    assert set(res) == {"random", "heuristic", strong}
    assert envs.strongest_baseline(name) == strong
    assert res[strong]["success_rate"] > res["random"]["success_rate"] + 0.5
    assert res[strong]["success_rate"] > res["heuristic"]["success_rate"] + 0.1
    assert res[strong]["hazard_failure_rate"] < res["heuristic"]["hazard_failure_rate"]


def test_lead_pursuit_beats_full_speed_on_sd_fire_by_slowing_near_the_head():
    # Prepare: 100 episodes x 2 UAVs, seed 0
    heu = envs.evaluate("sd_fire", "heuristic", n_episodes=100, seed=0, n_uavs=2)
    lead = envs.evaluate("sd_fire", "lead_pursuit", n_episodes=100, seed=0, n_uavs=2)
    # Execute: the same controller without its approach-speed limit is full-speed lead pursuit
    vec = envs.make_vec("sd_fire", 100, 2, seed=0, auto_reset=False)
    vec.reset(seed=0)  # the evaluator's episodes: the head velocities the controller reads
    fast = envs.evaluate("sd_fire", lambda o: vec.lead_pursuit_actions(o, approach_speed_mps=20.0),
                         n_episodes=100, seed=0, n_uavs=2)
    # Assert: far above the straight heuristic (43-45 % there); the speed limit is what does it.
    assert lead["success_rate"] >= heu["success_rate"] + 0.3
    assert fast["success_rate"] < lead["success_rate"] - 0.2


@pytest.mark.parametrize("head_dir,rate,want", [((0.0, 1.0), 0.0, "E"), ((0.0, 1.0), 10.0, "NE"),
                                                 ((0.0, -1.0), 10.0, "SE")])
def test_lead_pursuit_aims_at_the_meeting_point_ahead_of_the_head(head_dir, rate, want):
    # Prepare: one UAV at rest, the target 400 m due east; the head at rest or moving north/south
    # at 10 m/s (a lead angle of asin(10/20) = 30 degrees at full speed)
    vec = envs.make_vec("sd_fire", 1, 1, seed=0, auto_reset=False)
    vec.reset(seed=0)
    vec.wind[:] = head_dir
    vec.r_head[:] = rate
    obs = np.zeros((1, vec.obs_dim), np.float32)
    obs[0, 6:9] = np.array([400.0, 0.0, 0.0]) / vec.params.goal_scale_m
    # Execute
    a = vec.lead_pursuit_actions(obs)
    # Assert: straight at a still head, turned towards where a moving head will be
    assert envs.ACTION_NAMES[int(a[0])] == want


def test_unknown_or_foreign_policy_names_are_rejected():
    with pytest.raises(ValueError, match="allowed"):
        envs.evaluate("pd_chem", "lead_pursuit", n_episodes=2, seed=0)
    with pytest.raises(ValueError, match="allowed"):
        envs.evaluate("sd_fire", "greedy", n_episodes=2, seed=0)


def test_interception_features_off_is_the_papers_observation_and_on_adds_nine():
    # Prepare
    old = envs.make_vec("sd_fire", 3, 2, seed=1)
    new = envs.make_vec("sd_fire", 3, 2, seed=1, obs_kinematics=True)
    rng = np.random.default_rng(0)
    o_old, o_new = old.reset(seed=1), new.reset(seed=1)
    # Execute / Assert: same episodes, the first 13 columns bit for bit, 9 more when on
    assert old.obs_dim == 13 and new.obs_dim == 22
    for _ in range(30):
        np.testing.assert_array_equal(o_old, o_new[:, :13])
        a = rng.integers(0, old.n_actions, old.n_agents)
        s_old, s_new = old.step(a), new.step(a)
        np.testing.assert_array_equal(s_old.reward, s_new.reward)
        o_old, o_new = s_old.obs, s_new.obs
    # the extra columns: unit vector, log-distance, closing speed, speed, relative target velocity
    p = new.params
    run = new.running
    rel = new.goal - new.pos
    d = np.linalg.norm(rel, axis=1)
    unit = rel / d[:, None]
    tol = {"rtol": 1e-5, "atol": 1e-6}
    np.testing.assert_allclose(o_new[run, 13:16], unit[run], **tol)
    np.testing.assert_allclose(o_new[run, 16], (np.log1p(d / p.goal_radius_m)
                                                / np.log1p(p.goal_scale_m / p.goal_radius_m))[run], **tol)
    np.testing.assert_allclose(o_new[run, 17], ((new.vel * unit).sum(1) / p.max_speed_mps)[run], **tol)
    np.testing.assert_allclose(o_new[run, 18], np.linalg.norm(new.vel, axis=1)[run] / p.max_speed_mps, **tol)
    np.testing.assert_allclose(o_new[run, 19:22], ((new.head_velocity() - new.vel) / p.max_speed_mps)[run],
                               **tol)
