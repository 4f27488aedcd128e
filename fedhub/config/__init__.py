"""One typed schema for a fedhub run: pydantic models, a one-line doc under every field.

`load(path_or_name, overrides)` reads YAML over the defaults and `--set a.b=c` overrides over
the YAML (values parsed as YAML scalars); a built-in name (`pd_chem`, `sd_fire`, `smoke`, ...:
`builtin_configs()`) stands for the config shipped in the package (`resolve`). Everything is
checked here, once, before any process or run dir exists: unknown keys (with the allowed keys
listed), wrong types and out-of-range values (with what is allowed), the cross-field rules (the
model validators in `schema`; each rule's docstring is what docs/config.md prints), the env's
parameters, the energy profiles and a memory estimate of the run. Every error is a
`ConfigError` naming the key path and the bad value.

The defaults are the tuned values of configs/pd_chem.yaml: an empty config is a run that learns.
Actors receive their sections as these models; across a process boundary a section travels as
`section.model_dump()` and is rebuilt with `section_of(Model, data)` (the runtime's codec carries
plain data only).

The package's modules: `schema` (the models, the cross-field rules, the memory estimate),
`describe` (fields, what they allow, the rules, the JSON Schema, and errors built from them),
`files` (overrides, built-in configs, loading and writing YAML). Import every name from
`fedhub.config`.

Paper symbols: B = `protocol.budget` (new transitions per cluster per round, independent of K),
K = `protocol.K` (active learners per cluster per round), b = `protocol.b` (minibatch size).
"""


from __future__ import annotations

from fedhub.config.aggregation import AggregationConfig, CheckConfig, StrategyConfig
from fedhub.config.describe import (
    RESUME_MAY_CHANGE,
    allowed_text,
    cross_field_rules,
    did_you_mean,
    from_dict,
    iter_fields,
    json_schema,
    resume_changes,
    resume_refusal,
    study_digest,
    to_dict,
)
from fedhub.config.files import (
    apply_overrides,
    builtin_configs,
    commented,
    dump,
    load,
    load_yaml,
    loads,
    parse_override,
    resolve,
)
from fedhub.config.schema import (
    DQN_DERIVED,
    MAX_FILE_BYTES,
    MAX_SEED,
    MEMORY_FRACTION,
    Config,
    ConfigError,
    EnergyConfig,
    EnvConfig,
    ExploreConfig,
    LoggingConfig,
    Num,
    ProtocolConfig,
    ReplayConfig,
    RuleError,
    RunConfig,
    RuntimeConfig,
    Section,
    TopologyConfig,
    estimate_memory,
    section_of,
)
from fedhub.rl.dqn_config import DQNConfig

__all__ = [
    "Config",
    "ConfigError",
    "DQNConfig",
    "DQN_DERIVED",
    "did_you_mean",
    "EnergyConfig",
    "EnvConfig",
    "ExploreConfig",
    "AggregationConfig",
    "CheckConfig",
    "LoggingConfig",
    "StrategyConfig",
    "MAX_FILE_BYTES",
    "MAX_SEED",
    "MEMORY_FRACTION",
    "Num",
    "ProtocolConfig",
    "ReplayConfig",
    "RuleError",
    "RunConfig",
    "RuntimeConfig",
    "Section",
    "TopologyConfig",
    "allowed_text",
    "apply_overrides",
    "builtin_configs",
    "commented",
    "cross_field_rules",
    "dump",
    "estimate_memory",
    "from_dict",
    "iter_fields",
    "json_schema",
    "load",
    "load_yaml",
    "loads",
    "parse_override",
    "resolve",
    "resume_changes",
    "resume_refusal",
    "RESUME_MAY_CHANGE",
    "section_of",
    "study_digest",
    "to_dict",
]
