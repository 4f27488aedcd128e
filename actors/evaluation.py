"""The GlobalServer's test evaluation: the greedy global policy on fresh seeds every E rounds,
the reference controllers once on their own episodes, and κ's stage from the history.

Kept apart from the server's θ and round plans so each can be read (and restored) alone; the
server commits `state_dict()` with its own state and loads it back after a restart.
"""

from __future__ import annotations

from fedhub.config import Config


class TestEvaluation:
    """Test success of the global model, the reference controllers' success, and the stage."""

    __test__ = False  # not a pytest class, whatever its name

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.seed = cfg.run.seed
        self.rounds = cfg.run.rounds
        self.evals: list[tuple[int, float]] = []  # (round, test success rate)
        self.random_baseline: float | None = None
        self.references: dict[str, float] | None = None  # success of the reference controllers

    def fly(self, policy_fn, seed: int) -> dict:
        """`envs.evaluate` of `policy_fn` (a callable or a baseline's name) on the run's world,
        `protocol.eval_episodes` × `protocol.eval_uavs` UAV-episodes from `seed`."""
        from fedhub import envs

        p, env = self.cfg.protocol, self.cfg.env
        return envs.evaluate(env.name, policy_fn, p.eval_episodes, int(seed), p.eval_uavs,
                             world=env.world_options(), **env.params)

    def baseline(self) -> float:
        """The random policy's test success rate, measured once by the same evaluator; the
        world's other reference controllers (`envs.baseline_names`: the hazard-blind heuristic,
        the stronger hand-written one) are measured with it on the same episodes (`references`)."""
        from fedhub import envs
        from fedhub.protocol import metrics

        if self.random_baseline is None or self.references is None:
            seed = metrics.baseline_seed(self.seed)
            self.references = {name: float(self.fly(name, seed)["success_rate"])
                               for name in envs.baseline_names(self.cfg.env.name)}
            if self.random_baseline is None:  # a restored one stays as it was (the same value)
                self.random_baseline = self.references["random"]
        return self.random_baseline

    def evaluate(self, t: int, theta: dict) -> dict:
        """The greedy policy of `theta` on round t's fresh seeds (never used in training)."""
        from fedhub.protocol import metrics
        from fedhub.rl import policy

        return self.fly(policy.greedy_policy(theta), metrics.eval_seed(self.seed, t))

    def test(self, t: int, theta: dict) -> float:
        """Round t's test success rate of `theta`, recorded in the history the stage reads."""
        success = float(self.evaluate(t, theta)["success_rate"])
        self.evals.append((int(t), success))
        return success

    def stage(self, t: int | None = None) -> str:
        """κ's stage for round `t` (`protocol.stage`: fixed, a schedule, or auto: discovery until
        the rolling test success rate of the last `stage_window` evaluations reaches
        `stage_threshold`, refinement from then on)."""
        from fedhub.protocol import metrics

        p = self.cfg.protocol
        return metrics.stage_at(p.stage, -1 if t is None else t, [sr for _, sr in self.evals],
                                threshold=p.stage_threshold, window=p.stage_window,
                                switch_round=p.stage_switch_round)

    def state_dict(self) -> dict:
        return {"evals": self.evals, "random_baseline": self.random_baseline,
                "references": self.references}

    def load_state_dict(self, state: dict) -> None:
        self.evals = [(int(r), float(s)) for r, s in state["evals"]]
        self.random_baseline = state["random_baseline"]
        self.references = state.get("references")  # older states: measured again, once
