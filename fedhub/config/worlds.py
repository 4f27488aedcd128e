"""The config's checks of a world (`env.*`), run by the schema's validators before any process
starts: a built-in's parameters, a third-party world's import, params and spaces, and that a
multi-agent world's agents fill whole env instances (docs/worlds.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fedhub.config.schema import RuleError

if TYPE_CHECKING:
    from fedhub.config.schema import Config, EnvConfig


def check_env_section(env: EnvConfig) -> None:
    """Raise a RuleError (path relative to `env`) for a world that cannot run as configured."""
    from fedhub import envs
    from fedhub.envs import registry

    try:
        if envs.is_builtin(env.name):
            for key in ("success", "energy_per_step_j", "max_episode_steps"):
                if getattr(env, key) is not None:
                    raise RuleError(key, f"got {getattr(env, key)!r}; {env.name} defines its own "
                                    "(this field is for third-party worlds, docs/worlds.md)")
            try:
                envs.make_params(env.name, **env.params)
            except envs.ParamsError as exc:
                fields, hint = envs.params_class(env.name).model_fields, ""
                if exc.key and exc.key not in fields:  # a near miss (a known key: a bad value)
                    from fedhub.config.describe import did_you_mean

                    hint = did_you_mean(exc.key, fields)
                head, sep, rest = exc.reason.partition("; allowed")
                raise RuleError(f"params.{exc.key}" if exc.key else "params",
                                head + hint + sep + rest) from None
        else:
            registry.spec(env.name, env.params, env.world_options())
        if env.kappa:
            registry.check_kappa(env.kappa)
    except registry.WorldError as exc:
        raise RuleError(exc.field, exc.reason) from None


def check_agents_fill_instances(cfg: Config) -> None:
    """Raise a RuleError unless every env instance and evaluation episode holds whole copies
    of an m-agent third-party world."""
    from fedhub.envs import registry

    if registry.is_builtin(cfg.env.name):
        return
    m = registry.spec(cfg.env.name, cfg.env.params, cfg.env.world_options()).agents_per_instance
    t = cfg.topology
    per_env = t.explorer_uavs // t.explorer_procs // t.envs_per_explorer
    if per_env % m:
        raise RuleError("topology.explorer_uavs", (
            f"{cfg.env.name} has {m} agents per copy; explorer UAVs per env instance "
            f"(explorer_uavs / explorer_procs / envs_per_explorer = {per_env}) must be a "
            f"multiple of {m}"))
    if cfg.protocol.eval_uavs % m:
        raise RuleError("protocol.eval_uavs", f"got {cfg.protocol.eval_uavs}, must be a "
                        f"multiple of {m} ({cfg.env.name} has {m} agents per copy)")
