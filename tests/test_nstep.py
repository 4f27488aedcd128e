"""n-step targets: a hand-made episode (termination, truncation, a new episode in the same slot),
n = 1 equals one-step TD, and the explorer's n-step delivery against a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest

from fedhub.actors.explorer import Explorer
from fedhub.envs import Outcome
from fedhub.rl import dqn, nstep

RUN, OK, TIMEOUT = int(Outcome.RUNNING), int(Outcome.SUCCESS), int(Outcome.TIMEOUT)


def step(t, rows):
    """An env-step table from (slot, reward, terminated, outcome) rows; next_obs = [t, slot]."""
    return {"slot": np.array([r[0] for r in rows], np.int64),
            "reward": np.array([r[1] for r in rows], np.float32),
            "next_obs": np.array([[t, r[0]] for r in rows], np.float32),
            "done": np.array([r[2] for r in rows], bool),
            "outcome": np.array([r[3] for r in rows], np.int8)}


# Slot 0 flies 4 steps (rewards 1, 2, 4, 8) and succeeds; slot 1 flies 2 steps (10, 20) and times
# out (truncated, not terminated), then idles; both start new episodes in step 4 (reward 100).
EPISODE = [
    step(0, [(0, 1, False, RUN), (1, 10, False, RUN)]),
    step(1, [(0, 2, False, RUN), (1, 20, False, TIMEOUT)]),
    step(2, [(0, 4, False, RUN)]),
    step(3, [(0, 8, True, OK)]),
    step(4, [(0, 100, False, RUN), (1, 100, False, RUN)]),
    step(5, [(0, 100, False, RUN), (1, 100, False, RUN)]),
    step(6, [(0, 100, False, RUN), (1, 100, False, RUN)]),
]


def test_hand_made_episode_with_termination_truncation_and_a_new_episode():
    # Prepare
    acc = nstep.NStepAccumulator(3, 0.5, n_slots=2)
    # Execute
    out = [acc.push(tab) for tab in EPISODE]
    # Assert: nothing for the first n - 1 steps, then one step table per push, in order.
    assert out[0] is None and out[1] is None
    s0, s1, s2, s3, s4 = out[2:]
    # step 0: slot 0 sums 3 steps (1 + 2/2 + 4/4), bootstraps from step 2's next_obs with γ³;
    # slot 1 stops at its time-out: 10 + 20/2, bootstraps (not done) from step 1 with γ².
    np.testing.assert_allclose(s0["ret_n"], [3.0, 20.0])
    np.testing.assert_array_equal(s0["next_obs_n"], [[2, 0], [1, 1]])
    np.testing.assert_array_equal(s0["done_n"], [False, False])
    np.testing.assert_allclose(s0["discount_n"], [0.125, 0.25])
    # step 1: slot 0 reaches the success (terminal: the bootstrap is cut); slot 1's own time-out.
    np.testing.assert_allclose(s1["ret_n"], [2 + 2 + 2, 20.0])
    np.testing.assert_array_equal(s1["done_n"], [True, False])
    np.testing.assert_allclose(s1["discount_n"], [0.125, 0.5])
    np.testing.assert_array_equal(s1["next_obs_n"], [[3, 0], [1, 1]])
    # steps 2 and 3: never summed into the next episode's 100s.
    np.testing.assert_allclose(s2["ret_n"], [4 + 4])
    np.testing.assert_array_equal(s2["done_n"], [True])
    np.testing.assert_allclose(s2["discount_n"], [0.25])
    np.testing.assert_allclose(s3["ret_n"], [8.0])
    np.testing.assert_allclose(s3["discount_n"], [0.5])
    # step 4: the new episodes, three running steps each.
    np.testing.assert_allclose(s4["ret_n"], [175.0, 175.0])
    np.testing.assert_array_equal(s4["next_obs_n"], [[6, 0], [6, 1]])
    # the 1-step columns are untouched
    np.testing.assert_array_equal(s0["reward"], EPISODE[0]["reward"])
    assert len(acc) == 2


def test_n_equal_one_is_one_step_td():
    # Prepare
    acc = nstep.NStepAccumulator(1, 0.9, n_slots=2)
    # Execute
    out = [acc.push(tab) for tab in EPISODE[:2]]
    # Assert
    for tab, o in zip(EPISODE[:2], out, strict=True):
        np.testing.assert_array_equal(o["ret_n"], tab["reward"])
        np.testing.assert_array_equal(o["next_obs_n"], tab["next_obs"])
        np.testing.assert_array_equal(o["done_n"], tab["done"])
        np.testing.assert_allclose(o["discount_n"], 0.9)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="n must be"):
        nstep.NStepAccumulator(0, 0.9, 2)
    with pytest.raises(ValueError, match="gamma"):
        nstep.NStepAccumulator(3, 1.5, 2)
    with pytest.raises(KeyError, match="outcome"):
        nstep.NStepAccumulator(3, 0.9, 2).push({k: v for k, v in EPISODE[0].items() if k != "outcome"})


def reference_nstep(rows: dict, n: int, gamma: float, count: int) -> dict:
    """Brute force over a flat, in-order one-step stream: follow each of the first `count` rows'
    slot forward (the stream must run on far enough)."""
    m = len(rows["action"])
    ret, disc, done = np.zeros(count), np.zeros(count), np.zeros(count, bool)
    nxt = np.zeros_like(rows["next_obs"][:count])
    for i in range(count):
        r, k, j = 0.0, 0, i
        while True:
            r += gamma**k * rows["reward"][j]
            k += 1
            if rows["outcome"][j] != 0 or k == n:
                break
            later = [q for q in range(j + 1, m) if rows["slot"][q] == rows["slot"][j]
                     and rows["episode_id"][q] == rows["episode_id"][j]]
            j = later[0]
        ret[i], disc[i], done[i], nxt[i] = r, gamma**k, rows["done"][j], rows["next_obs"][j]
    return {"ret_n": ret, "discount_n": disc, "done_n": done, "next_obs_n": nxt}


@pytest.mark.parametrize("env_name", ["sd_fire", "pd_chem"])
def test_explorer_delivers_exact_in_order_n_step_rows_across_rounds(env_name):
    # Prepare: the same explorer with n = 1 (reference stream) and n = 4, random actions (ε = 1)
    one = Explorer(env_name, {"max_steps": 12}, 2, 2, seed=5, uid=0)
    four = Explorer(env_name, {"max_steps": 12}, 2, 2, seed=5, uid=0, n_step=4, gamma=0.9)
    spec = one.spec()
    theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], (8,), seed=0)
    from fedhub.actors.messages import Collected

    # Execute: three rounds of 37 transitions (episodes span rounds), plus a long reference.
    got = [Collected.from_wire(four.collect(t, theta, 1.0, 37)).transitions for t in range(3)]
    ref = Collected.from_wire(one.collect(0, theta, 1.0, 400)).transitions
    # Assert: exact counts; the 1-step columns are the reference stream's; n-step = brute force.
    assert [len(g["action"]) for g in got] == [37, 37, 37]
    cat = {k: np.concatenate([g[k] for g in got]) for k in got[0]}
    for k in ("obs", "action", "reward", "next_obs", "done", "slot", "episode_id"):
        np.testing.assert_array_equal(cat[k], ref[k][:111])
    want = reference_nstep(ref, 4, 0.9, 111)
    np.testing.assert_allclose(cat["ret_n"], want["ret_n"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cat["discount_n"], want["discount_n"], rtol=1e-6)
    np.testing.assert_array_equal(cat["done_n"], want["done_n"])
    np.testing.assert_array_equal(cat["next_obs_n"], want["next_obs_n"])
    # the stream held both kinds of early stop: terminations and time-outs inside the window
    assert cat["done_n"].any() and ((cat["discount_n"] > 0.9**4 + 1e-6) & ~cat["done_n"]).any()


def test_the_options_run_through_the_whole_system_in_local_mode(tmp_path):
    # Prepare: the smoke config on SD-Fire with every new option on
    from pathlib import Path

    from fedhub import config
    from fedhub.job import driver

    root = Path(__file__).resolve().parents[1]
    cfg = config.load(root / "configs" / "smoke.yaml", [
        "runtime.mode=local", "env.name=sd_fire", "env.params.obs_kinematics=true", "dqn.n_step=3",
        "dqn.dueling=true", "dqn.loss=mse", "dqn.lr_schedule=cosine", "explore.eps_schedule=exponential"])
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # Execute
    summary = driver.train(cfg, run_dir)
    # Assert: every round ran with the exact budget; the replay log holds n-step targets whose
    # discounts are powers of γ up to γ³; θ is a dueling network on the 22-feature observation.
    assert summary["rounds"] == cfg.run.rounds
    from fedhub.journal import experience, rundir

    z = experience.load_round(rundir.replay_dir(run_dir, 0), cfg.run.rounds - 1)
    assert len(z["tr/action"]) == cfg.protocol.budget
    g = cfg.dqn.gamma
    d = z["tr/discount_n"].astype(np.float64)[:, None]
    assert np.isclose(d, [g, g**2, g**3], rtol=1e-6).any(axis=1).all()
    assert z["tr/obs"].shape[1] == 22
    ckpt = rundir.latest_checkpoint(run_dir)
    assert "v.weight" in rundir.read_global(ckpt)[0]
