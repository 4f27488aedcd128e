"""The `aggregation` section: each level's strategy with its own parameters, and the update
check (docs/strategies.md). A strategy's parameters are declared and checked by the strategy
itself (`fedhub.rl.strategies`), so a user's strategy brings its own."""

from __future__ import annotations

from typing import Any

from pydantic import ConfigDict, Field, model_validator

from fedhub.config.base import Num, RuleError, Section


class StrategyConfig(Section):
    """One level's aggregation strategy: `name` and the strategy's own parameters beside it
    (docs/strategies.md), e.g. `{name: trimmed_mean, trim: 0.25}`."""

    model_config = ConfigDict(**{**Section.model_config, "extra": "allow"})

    name: str = "fedavg"
    """fedavg, fedprox (mu), fedadam / fedyogi / fedadagrad (eta, beta1, beta2, tau; global
    level only), median, trimmed_mean (trim), krum (f, m), or a user's `pkg.mod:Class`"""

    @model_validator(mode="after")
    def _params_are_the_strategys(self) -> StrategyConfig:
        """An aggregation level's keys besides `name` are the parameters of its strategy,
        checked by the strategy's own model (`fedhub.rl.strategies`, docs/strategies.md)."""
        from fedhub.rl import strategies

        try:
            strategies.make(self.name, **(self.model_extra or {}))
        except strategies.StrategyError as exc:
            raise RuleError(exc.key or "", str(exc)) from None
        return self

    def params(self) -> dict[str, Any]:
        """The strategy's parameters (the keys besides `name`)."""
        return dict(self.model_extra or {})


class CheckConfig(Section):
    """Which updates count, at both levels, before any strategy sees them."""

    enabled: bool = True
    """reject non-finite updates and outlying delta norms (an `update_rejected` event each)"""
    norm_factor: Num = Field(10.0, gt=1.0)
    """m: an update whose delta norm ‖θ_k − θ_t‖ exceeds m × the round's median delta norm is
    rejected"""
    norm_floor: Num = Field(1e-3, ge=0.0)
    """a delta norm at or below this is never rejected for its size"""
    min_updates: int = Field(3, ge=2)
    """the norm rule applies when at least this many finite updates are there (a median of
    fewer says nothing)"""


class AggregationConfig(Section):
    """How models are aggregated: at the cluster head over its K learners, at the global
    server over the clusters (docs/strategies.md)."""

    model_config = ConfigDict(**{**Section.model_config, "validate_by_name": True,
                                 "validate_by_alias": True, "serialize_by_alias": True})

    cluster: StrategyConfig = Field(default_factory=StrategyConfig)
    """the cluster head's strategy over its K active learners"""
    global_: StrategyConfig = Field(default_factory=StrategyConfig, alias="global")
    """the global server's strategy over the cluster models"""
    check: CheckConfig = Field(default_factory=CheckConfig)
    """the update check"""

    @model_validator(mode="after")
    def _stateful_only_global(self) -> AggregationConfig:
        """Server optimisers (fedadam, fedyogi, fedadagrad) keep state across rounds and run
        only at `aggregation.global` (their state is committed with θ)."""
        from fedhub.rl import strategies

        if strategies.resolve(self.cluster.name).stateful:
            raise RuleError("cluster.name", f"got {self.cluster.name!r}: a strategy with state "
                            "across rounds runs only at aggregation.global")
        return self


def check_moments_averaged(cfg) -> None:
    """`RuleError` unless both levels average their updates when the config federates the
    optimiser state (`Config._moments_are_averaged` states the rule)."""
    from fedhub.rl import strategies

    if cfg.dqn.optimizer_state != "federated":
        return
    if cfg.dqn.optimizer != "adam":
        raise RuleError("dqn.optimizer_state", f"federated carries Adam's moments across rounds; "
                        f"dqn.optimizer {cfg.dqn.optimizer!r} has none (use optimizer: adam, or "
                        f"optimizer_state: fresh)")
    averaging = ", ".join(n for n, c in strategies.STRATEGIES.items() if c.averages)
    for level, sc in (("cluster", cfg.aggregation.cluster), ("global", cfg.aggregation.global_)):
        if not strategies.resolve(sc.name).averages:
            raise RuleError(f"aggregation.{level}.name",
                            f"got {sc.name!r}, which does not average its updates; "
                            "dqn.optimizer_state: federated averages the learners' Adam moments "
                            f"beside θ, so it needs an averaging strategy ({averaging}) or "
                            "optimizer_state: fresh")
