"""fedhub.envs: API, determinism, hazard, failure statistics, dynamics limits, bounds, energy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from fedhub import envs
from fedhub.envs import power
from fedhub.envs.core import Outcome, failure_probability, std_normal_cdf
from fedhub.envs.sd_fire import BRAKE

NAMES = envs.ENV_NAMES
HOVER = 10  # PD-Chem action "none"


# ----- construction and API -----------------------------------------------------------------

def test_unknown_env_name_lists_allowed():
    with pytest.raises(ValueError) as exc:
        envs.make("pd_gas")
    assert "pd_chem" in str(exc.value) and "sd_fire" in str(exc.value)


@pytest.mark.parametrize("name", NAMES)
def test_unknown_parameter_lists_allowed(name):
    with pytest.raises(ValueError) as exc:
        envs.make(name, wind_sped=3.0)
    assert "wind_sped" in str(exc.value) and "max_steps" in str(exc.value)


def test_bad_range_rejected():
    with pytest.raises(ValueError, match="wind_speed_mps"):
        envs.make_vec("pd_chem", wind_speed_mps=(6.0, 2.0))


@pytest.mark.parametrize("name", NAMES)
def test_params_are_frozen_dataclasses_with_overrides(name):
    cls = envs.params_class(name)
    p = envs.make_params(name, max_steps=7, wind_dir_deg=[10, 20])
    assert isinstance(p, cls) and p.max_steps == 7 and p.wind_dir_deg == (10.0, 20.0)
    with pytest.raises((AttributeError, ValueError)):  # frozen (pydantic: ValidationError)
        p.max_steps = 3


@pytest.mark.parametrize("name", NAMES)
def test_parallel_api(name):
    env = envs.make(name, n_uavs=3, seed=0)
    parallel_api_test(env, num_cycles=200)
    assert isinstance(env.vec, envs.VecUAVEnv)  # a thin view over the batched world


@pytest.mark.parametrize("name", NAMES)
def test_parallel_seed(name):
    parallel_seed_test(lambda: envs.make(name, n_uavs=3), num_cycles=100)


@pytest.mark.parametrize("name", NAMES)
def test_vec_step_fields_and_dtypes(name):
    vec = envs.make_vec(name, n_envs=3, n_uavs=2, seed=1)
    obs = vec.reset()
    res = vec.step(np.zeros(vec.n_agents, dtype=np.int64))
    assert obs.dtype == np.float32 and obs.shape == (6, vec.obs_dim)
    assert res.next_obs.shape == res.obs.shape == obs.shape
    for col, dt in envs.META_COLUMNS.items():
        assert res.info[col].dtype == dt and res.info[col].shape == (6,), col
    assert res.info["energy_fly"].dtype == np.float32
    assert res.reward.dtype == np.float32 and res.terminated.dtype == bool
    assert np.isfinite(obs).all() and np.abs(obs).max() < 5.0  # roughly unit scale


def test_bad_actions_rejected():
    vec = envs.make_vec("pd_chem", 1, 2, seed=0)
    vec.reset()
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.array([0, vec.n_actions]))
    with pytest.raises(ValueError, match="expected 2"):
        vec.step(np.array([0]))


# ----- determinism and per-episode hazards ------------------------------------------------------

def _rollout(name, seed, steps=120):
    vec = envs.make_vec(name, n_envs=4, n_uavs=3, seed=seed)
    rng = np.random.default_rng(123)
    out = [vec.reset()]
    for _ in range(steps):
        res = vec.step(rng.integers(0, vec.n_actions, vec.n_agents))
        out += [res.obs, res.next_obs, res.reward, res.info["outcome"], res.info["episode_id"]]
    return out


@pytest.mark.parametrize("name", NAMES)
def test_seed_determinism(name):
    a, b, c = _rollout(name, 5), _rollout(name, 5), _rollout(name, 6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    assert a[-1].max() >= 4  # auto-reset happened and numbered new episodes


def test_hazard_drawn_per_episode_within_ranges():
    vec = envs.make_vec("pd_chem", n_envs=50, n_uavs=1, seed=0, wind_speed_mps=(3.0, 4.0))
    vec.reset()
    assert len(np.unique(vec.src[:, 0])) == 50 and len(np.unique(vec.u)) == 50
    assert vec.u.min() >= 3.0 and vec.u.max() <= 4.0
    fire = envs.make_vec("sd_fire", n_envs=50, n_uavs=1, seed=0, head_rate_mps=(1.0, 1.5))
    fire.reset()
    assert len(np.unique(fire.ign[:, 0])) == 50
    assert fire.r_head.min() >= 1.0 and fire.r_head.max() <= 1.5


def test_auto_reset_on_timeout_redraws_hazard():
    vec = envs.make_vec("pd_chem", n_envs=2, n_uavs=2, seed=3, max_steps=3)
    vec.reset()
    src0 = vec.src.copy()
    for _ in range(2):
        res = vec.step(np.full(4, HOVER))
        assert res.active.all() and not res.truncated.any()
    res = vec.step(np.full(4, HOVER))
    assert res.truncated.all() and (res.info["outcome"] == Outcome.TIMEOUT).all()
    assert not np.array_equal(res.obs, res.next_obs)  # obs is the new episode's first
    assert not np.array_equal(vec.src, src0)
    assert list(res.info["episode_id"]) == [0, 0, 1, 1]
    res2 = vec.step(np.full(4, HOVER))
    assert list(res2.info["episode_id"]) == [2, 2, 3, 3] and res2.active.all()


def test_finished_uav_waits_inactive_until_instance_resets():
    vec = envs.make_vec("pd_chem", n_envs=1, n_uavs=2, seed=0)
    vec.reset()
    vec.pos[0, 2] = 5.0  # slot 0 just above ground
    acts = np.array([9, HOVER])  # down, hover
    res = vec.step(acts)
    assert res.terminated[0] and res.info["outcome"][0] == Outcome.OUT_OF_BOUNDS
    assert res.reward[0] < -vec.params.failure_penalty + 1.0
    res = vec.step(acts)
    assert not res.active[0] and res.active[1] and res.reward[0] == 0.0
    assert res.info["energy_fly"][0] == 0.0


# ----- hazard and failure -----------------------------------------------------------------------

def test_hazard_monotonic_in_concentration_and_heat():
    chem = envs.make_vec("pd_chem", seed=0)
    fire = envs.make_vec("sd_fire", seed=0)
    c = np.linspace(0.0, 5 * chem.params.c_ref_g_m3, 200)
    zc = chem.hazard_from_concentration(c)
    heat = np.linspace(0.0, 5 * fire.params.heat_ref_kj_m2, 200)
    zh = fire.hazard_from_heat(heat)
    for z in (zc, zh):
        assert z[0] == 0.0 and np.all(np.diff(z) > 0) and z[-1] <= 1.0
    assert np.all(np.diff(fire.radiant_flux(np.linspace(0, 500, 100))) < 0)
    f = failure_probability(np.linspace(0.0, 1.0, 200), 2.5, 0.5)
    assert f[0] == 0.0 and np.all(np.diff(f) >= 0) and np.all(np.diff(f[f > 1e-12]) > 0)
    assert failure_probability(np.array([0.5]), 2.5, 0.5)[0] == pytest.approx(0.5, abs=1e-6)


def test_normal_cdf_matches_erf():
    x = np.linspace(-6, 6, 121)
    exact = np.array([0.5 * (1 + math.erf(v / math.sqrt(2))) for v in x])
    assert np.abs(std_normal_cdf(x) - exact).max() < 2e-7


def test_plume_concentration_falls_off_the_centreline():
    vec = envs.make_vec("pd_chem", n_envs=1, n_uavs=1, seed=0)
    vec.reset()
    s, w = vec.src[0], vec.wind[0]
    cross = np.array([-w[1], w[0]])
    pts = np.array([[*(s[:2] + 200 * w + k * cross), s[2]] for k in (0, 20, 60, 150)]
                   + [[*(s[:2] - 200 * w), s[2]]])
    c = vec.concentration(pts, np.zeros(len(pts), dtype=int))
    assert np.all(np.diff(c[:4]) < 0) and c[4] < 1e-6 * c[0]


def test_empirical_failure_rate_matches_F():
    # Prepare: 8,000 hovering UAVs spread through plumes so Z spans (0, 1).
    n = 8000
    vec = envs.make_vec("pd_chem", n_envs=n, n_uavs=1, seed=11, collision_radius_m=0.0)
    vec.reset()
    rng = np.random.default_rng(0)
    along, across = rng.uniform(20, 300, n), rng.uniform(-60, 60, n)
    w = vec.wind
    vec.pos[:, 0] = vec.src[:, 0] + along * w[:, 0] - across * w[:, 1]
    vec.pos[:, 1] = vec.src[:, 1] + along * w[:, 1] + across * w[:, 0]
    vec.pos[:, 2] = vec.src[:, 2] + rng.uniform(-10, 10, n)
    vec.pos = np.clip(vec.pos, 1.0, vec.size - 1.0)
    # Execute: one hover step.
    res = vec.step(np.full(n, HOVER))
    # Assert: failures ~ Poisson-binomial(F(Z)) overall and per Z band, within 4 sigma.
    z = res.info["exposure"].astype(np.float64)
    f = failure_probability(z, vec.params.probit_slope, vec.params.probit_z50)
    failed = res.info["outcome"] == Outcome.HAZARD_FAILURE
    assert 0.1 < f.mean() < 0.9
    for band in (np.ones(n, bool), z < 0.4, (z >= 0.4) & (z < 0.7), z >= 0.7):
        mean, sd = f[band].sum(), math.sqrt((f[band] * (1 - f[band])).sum())
        assert abs(failed[band].sum() - mean) < 4 * sd + 1, (failed[band].sum(), mean, sd)


# ----- dynamics ---------------------------------------------------------------------------------

def test_sd_fire_speed_and_acceleration_limits():
    vec = envs.make_vec("sd_fire", n_envs=64, n_uavs=4, seed=2, max_steps=150, auto_reset=False)
    vec.reset()
    p = vec.params
    rng = np.random.default_rng(1)
    top = 0.0
    for _ in range(150):
        # bias towards one heading so many UAVs hit the speed limit
        acts = np.where(rng.random(vec.n_agents) < 0.8, 0, rng.integers(0, vec.n_actions, vec.n_agents))
        v0 = vec.vel.copy()
        res = vec.step(acts)
        act = res.active
        speed = np.linalg.norm(vec.vel[act], axis=1)
        top = max(top, speed.max(initial=0))
        assert speed.max(initial=0) <= p.max_speed_mps + 1e-9
        dv = np.linalg.norm(vec.vel[act] - v0[act], axis=1) / p.dt_s
        assert np.all(dv <= p.accel_mps2 + p.drag_per_s * np.linalg.norm(v0[act], axis=1) + 1e-9)
    assert top == pytest.approx(p.max_speed_mps)  # the limit was reached, so the check had teeth


def test_sd_fire_brake_never_reverses():
    vec = envs.make_vec("sd_fire", n_envs=1, n_uavs=1, seed=0)
    vec.reset()
    vec.vel[:] = [2.0, 0.0, 0.0]
    vec.step(np.array([BRAKE]))
    assert np.allclose(vec.vel, 0.0)


def test_pd_chem_moves_at_commanded_speed():
    vec = envs.make_vec("pd_chem", n_envs=1, n_uavs=1, seed=0)
    vec.reset()
    p0 = vec.pos.copy()
    vec.step(np.array([1]))  # north-east
    step = vec.params.speed_mps * vec.params.dt_s
    assert np.allclose(vec.pos - p0, [[step / math.sqrt(2), step / math.sqrt(2), 0.0]])


@pytest.mark.parametrize("name", NAMES)
def test_leaving_the_workspace_is_out_of_bounds(name):
    vec = envs.make_vec(name, n_envs=1, n_uavs=1, seed=0, max_steps=400, auto_reset=False)
    vec.reset()
    outcome = Outcome.RUNNING
    for _ in range(400):
        res = vec.step(np.array([9]))  # down (velocity or acceleration)
        if not res.active[0] or res.terminated[0]:
            outcome = res.info["outcome"][0]
            break
    assert outcome == Outcome.OUT_OF_BOUNDS and vec.pos[0, 2] < 0.0


def test_collision_ends_both_uavs():
    vec = envs.make_vec("pd_chem", n_envs=1, n_uavs=2, seed=0, collision_radius_m=5.0)
    vec.reset()
    vec.pos[1] = vec.pos[0] + [20.0, 0.0, 0.0]  # slot 0 flies east into slot 1
    res = vec.step(np.array([0, HOVER]))
    assert list(res.info["outcome"]) == [Outcome.COLLISION, Outcome.COLLISION]


# ----- energy -----------------------------------------------------------------------------------

def _zeng_by_hand(v):
    W, rho, R, A, Om, Ut, s, d0, k, delta = 20.0, 1.225, 0.4, 0.503, 300.0, 120.0, 0.05, 0.6, 0.1, 0.012
    P0 = delta / 8 * rho * s * A * Om**3 * R**3
    Pi = (1 + k) * W**1.5 / math.sqrt(2 * rho * A)
    v0 = math.sqrt(W / (2 * rho * A))
    return (P0 * (1 + 3 * v**2 / Ut**2) + Pi * math.sqrt(math.sqrt(1 + v**4 / (4 * v0**4)) - v**2 / (2 * v0**2))
            + 0.5 * d0 * rho * s * A * v**3)


def test_power_model_hover_and_10_mps():
    assert power.hover_power() == pytest.approx(168.48, abs=0.01)  # Zeng et al. quote ~168.5 W
    assert float(power.level_flight_power(0.0)) == pytest.approx(_zeng_by_hand(0.0), rel=1e-12)
    assert float(power.level_flight_power(10.0)) == pytest.approx(_zeng_by_hand(10.0), rel=1e-12)
    assert float(power.level_flight_power(10.0)) == pytest.approx(126.02, abs=0.01)


def test_energy_fly_in_info_pd_chem():
    vec = envs.make_vec("pd_chem", n_envs=1, n_uavs=3, seed=0)
    vec.reset()
    dt = vec.params.dt_s
    res = vec.step(np.array([HOVER, 0, 8]))  # hover, east at 10 m/s, climb at 10 m/s
    # the step starts from rest: mean horizontal speed 5 m/s for "east"; climb adds W * dz
    want = [_zeng_by_hand(0.0) * dt, _zeng_by_hand(5.0) * dt,
            _zeng_by_hand(0.0) * dt + 20.0 * 0.5 * 10.0 * dt]
    assert res.info["energy_fly"] == pytest.approx(want, rel=1e-5)
    res = vec.step(np.array([HOVER, 0, 8]))
    assert res.info["energy_fly"][1] == pytest.approx(_zeng_by_hand(10.0) * dt, rel=1e-5)
    assert res.info["energy_fly"][2] == pytest.approx((_zeng_by_hand(0.0) + 200.0) * dt, rel=1e-5)
    assert vec.energy[0] == pytest.approx(vec.profile.battery_j - 2 * _zeng_by_hand(0.0) * dt)


def test_kinetic_energy_term():
    prof = power.FlightProfile()
    v0, v1 = np.zeros((1, 3)), np.array([[3.0, 0.0, 0.0]])
    e_plain = power.flight_energy(v0, v1, 1.0, prof)[0]
    e_kin = power.flight_energy(v0, v1, 1.0, prof, kinetic=True)[0]
    assert e_kin - e_plain == pytest.approx(0.5 * (20.0 / 9.81) * 9.0)
    assert power.flight_energy(v1, v0, 1.0, prof, kinetic=True)[0] == pytest.approx(e_plain)


def test_flight_profile_yaml(tmp_path):
    assert power.load_profile() == power.FlightProfile()
    bad = tmp_path / "f.yaml"
    bad.write_text("profiles:\n  default:\n    wieght_n: 3\n")
    with pytest.raises(ValueError, match="wieght_n"):
        power.load_profile(str(bad))
    ok = tmp_path / "g.yaml"
    ok.write_text("profiles:\n  default:\n    weight_n: 40\n")
    vec = envs.make_vec("pd_chem", flight_profile=str(ok), seed=0)
    assert vec.profile.weight_n == 40.0 and vec.profile.rotor_radius_m == 0.4
    with pytest.raises(ValueError, match="no_such"):
        envs.make_vec("pd_chem", flight_profile="no_such")


# ----- key indicator, policies, evaluation -------------------------------------------------------

def _columns(**cols):
    n = len(next(iter(cols.values())))
    base = {"progress": np.zeros(n, np.float32), "exposure": np.zeros(n, np.float32),
            "exposure_change": np.zeros(n, np.float32), "closest": np.full(n, 1e4, np.float32),
            "ep_outcome": np.zeros(n, np.int8), "ep_closest": np.full(n, 1e4, np.float32)}
    base.update({k: np.asarray(v) for k, v in cols.items()})
    return base


def test_key_labels_pd_chem_stages():
    # Prepare: PD-Chem's near radius is 100 m.
    S, H, T = Outcome.SUCCESS, Outcome.HAZARD_FAILURE, Outcome.TIMEOUT
    cols = _columns(progress=[5, 5, 5, -5, 5, 5, 5],
                    exposure=[0.1, 0.0, 0.3, 0.3, 0.0, 0.0, 0.1],
                    exposure_change=[-0.2, 0.0, 0.1, -0.1, 0.0, 0.0, -0.2],
                    closest=[500, 50, 500, 500, 60, 300, 500],
                    ep_outcome=[T, S, T, T, H, S, 0],
                    ep_closest=[500, 20, 500, 500, 60, 20, 500])
    # Execute
    disc = envs.key_labels("pd_chem", cols, "discovery")
    ref = envs.key_labels("pd_chem", cols, "refinement")
    # Assert: row 0 corrective (closer, exposure falling from 0.3); row 1 a successful final
    # approach (within 100 m); row 4 the final approach of a loss to the plume near the goal;
    # row 5 a successful episode's step far from the goal (not its final approach); row 6
    # corrective but its episode is still in flight: unresolved, never κ.
    assert list(disc.kappa) == [False, True, False, False, True, False, False]
    assert list(ref.kappa) == [True, False, False, False, True, False, False]
    assert list(disc.resolved) == [True] * 6 + [False]
    assert disc.fraction() == pytest.approx(2 / 6) and ref.fraction() == pytest.approx(2 / 6)
    assert list(envs.key_indicator("pd_chem", cols, "refinement")) == list(ref.kappa)
    with pytest.raises(ValueError, match="stage"):
        envs.key_labels("pd_chem", cols, "late")
    with pytest.raises(ValueError, match="closest"):
        envs.key_labels("pd_chem", {k: v for k, v in cols.items() if k != "closest"}, "discovery")


def test_key_labels_sd_fire_terminal_approach():
    # Prepare: SD-Fire's terminal approach starts within 75 m of the target.
    S, H, T = Outcome.SUCCESS, Outcome.HAZARD_FAILURE, Outcome.TIMEOUT
    cols = _columns(closest=[40, 200, 60, 70, 50, 30],
                    exposure_change=[-0.1, -0.1, 0.2, 0.0, -0.1, -0.1],
                    ep_outcome=[S, S, S, H, T, 0], ep_closest=[10, 10, 10, 50, 50, 20])
    # Execute
    disc = envs.key_labels("sd_fire", cols, "discovery")
    ref = envs.key_labels("sd_fire", cols, "refinement")
    # Assert: discovery marks the terminal approach of every finished episode (success or near
    # miss); refinement only its easing steps in successes and near misses lost to the hazard;
    # the in-flight row 5 is unresolved in both.
    assert list(disc.kappa) == [True, False, True, True, True, False]
    assert list(ref.kappa) == [True, False, False, True, False, False]
    assert not disc.resolved[5] and disc.resolved[:5].all()


def test_kappa_marks_a_minority_under_every_reference_policy():
    # Prepare: the reference policies span a weak, a middling and a strong policy.
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "ops" / "kappa_fractions.py"
    spec = importlib.util.spec_from_file_location("kappa_fractions", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for world in envs.ENV_NAMES:
        for policy in envs.baseline_names(world):
            # Execute
            cols, _ = mod.fly(world, policy, 40, 4, 0)
            # Assert: key experiences stay a minority (the paper's "small fraction").
            for stage in envs.STAGES:
                f = envs.key_labels(world, cols, stage).fraction()
                assert 0.0 <= f < 0.35, (world, policy, stage, f)




@pytest.mark.parametrize("name", NAMES)
def test_heuristic_beats_random(name):
    rnd = envs.evaluate(name, "random", n_episodes=100, seed=0, n_uavs=2)
    heu = envs.evaluate(name, envs.heuristic_policy(envs.make_vec(name)), n_episodes=100, seed=0, n_uavs=2)
    assert rnd["success_rate"] < 0.1 < heu["success_rate"]
    assert heu["hazard_failure_rate"] > 0.05  # the hazard bites a hazard-blind policy
    assert heu["energy_fly_j"] > 0 and set(heu) >= {"success_rate", "hazard_failure_rate",
                                                     "timeout_rate", "mean_return", "energy_fly_j"}


def test_random_policy_uses_given_rng():
    vec = envs.make_vec("sd_fire", n_envs=2, n_uavs=2)
    a = envs.random_policy(vec, np.random.default_rng(4))(np.zeros((4, vec.obs_dim)))
    b = envs.random_policy(vec, np.random.default_rng(4))(np.zeros((4, vec.obs_dim)))
    assert np.array_equal(a, b) and a.max() < vec.n_actions


def test_flight_profile_file_is_parsed_once_per_version_of_the_file(tmp_path, monkeypatch):
    # Prepare: a profile file, and a count of the YAML parses
    import yaml

    from fedhub.envs import power

    parses = []
    real = yaml.safe_load
    monkeypatch.setattr(yaml, "safe_load", lambda f: parses.append(1) or real(f))
    path = tmp_path / "flight.yaml"
    path.write_text("profiles:\n  default:\n    weight_n: 20.0\n")
    # Execute: the same file twice, then an edited file
    first = power.load_profile(str(path))
    again = power.load_profile(str(path))
    path.write_text("profiles:\n  default:\n    weight_n: 35.00\n")
    edited = power.load_profile(str(path))
    # Assert: one parse per version of the file; the edit is seen (negative control)
    assert len(parses) == 2
    assert first.weight_n == again.weight_n == 20.0
    assert edited.weight_n == 35.0


@pytest.mark.parametrize("world", ["pd_chem", "sd_fire"])
def test_evaluating_only_the_running_uavs_changes_nothing(world):
    from fedhub.rl import dqn, policy

    # Prepare: a Q-network's greedy policy (row-wise) and the same function without the mark
    vec = envs.make_vec(world, 1, 1, 0)
    theta = dqn.init_params(vec.obs_dim, vec.n_actions, (32,), seed=3)
    rowwise = policy.greedy_policy(theta)
    calls = []

    def every_row(obs):
        calls.append(len(obs))
        return policy.greedy(theta, obs)
    # Execute
    a = envs.evaluate(world, rowwise, 6, 11, 4)
    b = envs.evaluate(world, every_row, 6, 11, 4)
    # Assert: the same outcomes and returns; the unmarked policy was asked for all 24 UAVs
    assert rowwise.rowwise and not hasattr(every_row, "rowwise")
    assert a == b and set(calls) == {24}


def test_reference_controllers_are_flown_once_per_arguments(monkeypatch):
    # Prepare: count the worlds actually built to fly episodes (seeds no other test uses)
    built = []
    real = envs.make_vec
    monkeypatch.setattr(envs, "make_vec", lambda *a, **kw: built.append(a) or real(*a, **kw))
    # Execute
    first = envs.evaluate("pd_chem", "heuristic", 4, 90_125, 2)
    again = envs.evaluate("pd_chem", "heuristic", 4, 90_125, 2)
    other_seed = envs.evaluate("pd_chem", "heuristic", 4, 90_126, 2)
    other_params = envs.evaluate("pd_chem", "heuristic", 4, 90_125, 2, failure_penalty=50.0)
    again["success_rate"] = -1.0  # a caller's change does not reach the memo
    # Assert: one flight per distinct arguments, the same answer from the memo
    assert len(built) == 3 and envs.evaluate("pd_chem", "heuristic", 4, 90_125, 2) == first
    assert other_seed["n_uav_episodes"] == other_params["n_uav_episodes"] == 8
    # A callable policy is never kept (θ changes between calls)
    envs.evaluate("pd_chem", lambda obs: np.zeros(len(obs), np.int64), 4, 90_125, 2)
    envs.evaluate("pd_chem", lambda obs: np.zeros(len(obs), np.int64), 4, 90_125, 2)
    assert len(built) == 5
