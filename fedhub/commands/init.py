"""`fedhub init [NAME] [--world package.module:factory [--param K=V ...]] [--out PATH]`.

Without NAME: every field at its default (the tuned PD-Chem values), each with its doc and what
it allows as a comment. With NAME: a copy of that built-in config (`pd_chem`, `sd_fire`,
`smoke`, ...). With `--world`: every field documented, for that third-party world (an import
path or an entry-point name, docs/worlds.md), checked first (importable, params accepted,
spaces supported) and sized to its agents per copy. Either way the file starts with the
yaml-language-server `$schema` line, so an editor that has the schema
(`fedhub schema --out fedhub.schema.json`) completes and checks it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "write a commented config file to start from (all defaults, or a built-in config)"

SCHEMA_LINE = "# yaml-language-server: $schema=fedhub.schema.json\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", nargs="?", help="a built-in config to copy (default: every field "
                        "at its default, documented)")
    parser.add_argument("--out", metavar="PATH",
                        help="file to write (default: ./<NAME>.yaml, or ./fedhub.yaml)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")
    parser.add_argument("--world", metavar="MODULE:FACTORY", help="a third-party world: import "
                        "path of a factory returning a Gymnasium Env or PettingZoo ParallelEnv, or "
                        "an entry-point name (docs/worlds.md)")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="with --world: a keyword argument of the factory (env.params; "
                        "YAML value, repeatable), e.g. --param id=CartPole-v1")


def render_world(world: str, params: dict) -> str:
    """The text `fedhub init --world WORLD` writes: all fields documented, the topology sized
    so every env instance holds whole copies of the world (m agents each)."""
    from fedhub import config
    from fedhub.envs import registry

    try:
        sp = registry.spec(world, params)
    except registry.WorldError as exc:
        raise config.ConfigError(f"env.{exc.field}", exc.reason) from None
    m = sp.agents_per_instance
    cfg = config.from_dict({
        "run": {"rounds": 100, "checkpoint_every": 25},
        "env": {"name": world, "params": params},  # success etc.: the factory's, else auto
        "topology": {"clusters": 2, "uavs_per_cluster": 8 * m, "explorer_uavs": 4 * m,
                     "envs_per_explorer": 4},
        "protocol": {"K": 4, "eval_episodes": 16, "eval_uavs": m},
    })
    head = (f"# A fedhub run config for the third-party world {world} ({sp.kind} adapter: "
            f"obs_dim {sp.obs_dim}, {sp.n_actions} actions, {m} agent(s) per copy).\n"
            f"# Success of an agent-episode, as env.success stands (unset: the factory's default,\n"
            f"# else auto): {sp.success}.\n"
            "# Set env.success if that is not what success means in it (docs/worlds.md).\n"
            "# Check the file with `fedhub validate FILE`, run it with `fedhub up FILE`.\n")
    return SCHEMA_LINE + head + config.commented(cfg)


def render(name: str | None) -> str:
    """The text `fedhub init NAME` writes."""
    from fedhub import config

    if name is None:
        head = ("# A fedhub run config: every field at its default, with its doc and allowed values."
                "\n# Delete what you do not change; check it with `fedhub validate FILE`.\n")
        return SCHEMA_LINE + head + config.commented()
    builtins = config.builtin_configs()
    if name not in builtins:
        raise config.ConfigError("", f"no built-in config {name!r}; built-in: {', '.join(builtins)}")
    return SCHEMA_LINE + builtins[name].read_text(encoding="utf-8")


def run(args: argparse.Namespace) -> int:
    from fedhub import config

    default = args.name or (args.world.replace(":", "_").replace(".", "_") if args.world else "fedhub")
    out = Path(args.out or f"{default}.yaml")
    if out.exists() and not args.force:
        print(f"fedhub init: {out} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    try:
        if args.param and not args.world:
            raise config.ConfigError("", "--param sets a keyword argument of a --world factory; "
                                     "for a built-in config, edit the written file or use "
                                     "`fedhub up FILE --set env.params.KEY=VALUE`")
        if args.world:
            if args.name:
                raise config.ConfigError("", "give a built-in NAME or --world, not both")
            params = {}
            for item in args.param:
                key, sep, _raw = item.partition("=")
                if not sep or not key.strip() or "." in key:
                    raise config.ConfigError("", f"--param {item[:80]!r} is not KEY=VALUE")
                # Read as `--set` reads a value (the config's one YAML reader and its bounds).
                _path, params[key.strip()] = config.parse_override(item)
            text = render_world(args.world, params)
        else:
            text = render(args.name)
    except config.ConfigError as exc:
        print(f"fedhub init: {exc}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"fedhub init: wrote {out}; run it with: fedhub up {out}", file=sys.stderr)
    return 0
