"""`fedhub render [CONFIG] --out FILE.png|.gif|.mp4`: picture (or film) one episode of the world.

The env comes from the config (`env.name`, `env.params`), or from `--env NAME`; `--set k=v`
sets an env parameter (`--set env.params.k=v` also works, and other `a.b=c` keys go to the
config). `--policy` is `heuristic`, `random` or a trained policy: a run dir (its latest
checkpoint), a checkpoint dir, its global.npz, an exported policy.pt or a .npz of Params, all read
by `fedhub.tools.policies`. Without a config or --env, a trained policy's own world and env params are
used.
"""

from __future__ import annotations

import argparse
import sys

HELP = "render one episode (hazard field, goal or fire front, trajectories) to a PNG, or a film (.gif/.mp4)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", default=None, help="YAML config (optional with --env)")
    parser.add_argument("--out", required=True,
                        help="output file: .png (a picture), .gif or .mp4 (a film; .mp4 needs ffmpeg)")
    parser.add_argument("--env", default=None, help="env name (overrides the config): pd_chem or sd_fire")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="env parameter (e.g. --set wind_speed_mps=[4,4]) or config key path (repeatable)")
    parser.add_argument("--policy", default="heuristic",
                        help="heuristic | random | plume_aware (PD-Chem) | lead_pursuit (SD-Fire) | "
                        "RUN_DIR | checkpoint dir | policy.pt | .npz of Params (default: heuristic)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    parser.add_argument("--n-uavs", type=int, default=4, help="UAVs in the episode (default 4)")
    parser.add_argument("--fps", type=int, default=10, help="film: frames per second (default 10)")
    parser.add_argument("--every", type=int, default=1, metavar="K",
                        help="film: a frame every K steps (default 1)")


def _resolve(args, trained=None) -> tuple[str, dict]:
    """(env name, env params) from config file, --env and --set; a trained policy's world when
    neither a config nor --env names one."""
    from fedhub import config

    short, cfg_over = {}, []
    for text in args.overrides:  # read as the config reads a --set: a YAML value, bounded
        try:
            parts, value = config.parse_override(text)
        except config.ConfigError as exc:
            raise ValueError(f"--set: {exc}") from None
        key = ".".join(parts)
        if key.startswith("env.params."):
            short[key[len("env.params."):]] = value
        elif "." in key:
            cfg_over.append(text)
        else:
            short[key] = value
    name, params = "pd_chem", {}
    if (trained is not None and trained.world is not None and args.config is None
            and args.env in (None, trained.world)):
        name, params = trained.world, trained.env_params
    if args.config is not None:
        try:
            cfg = config.load(args.config, cfg_over, check_env=False)
        except config.ConfigError as exc:
            raise ValueError(str(exc)) from None
        name, params = cfg.env.name, dict(cfg.env.params or {})
    if args.env is not None:
        if args.config is not None and args.env != name:
            params = {}  # the config's params belong to another env
        name = args.env
    params.update(short)
    return name, params


#: What `--out` may end in: a picture, or a film (`fedhub.envs.film`).
PICTURE, FILMS = ".png", (".gif", ".mp4")


def _check_flags(args) -> None:
    """The flags that need no world: --out's suffix, --fps, --every (ValueError naming it)."""
    from pathlib import Path

    suffix = Path(args.out).suffix
    if suffix not in (PICTURE, *FILMS):
        raise ValueError(f"--out {args.out}: give a file ending in {PICTURE} (a picture), "
                         f"{' or '.join(FILMS)} (a film; .mp4 needs ffmpeg)"
                         + (f", not {suffix}" if suffix else ""))
    for flag, value in (("--fps", args.fps), ("--every", args.every)):
        if value < 1:
            raise ValueError(f"{flag} must be ≥ 1, got {value}")


def _policy_names(envs) -> str:
    """The reference policies --policy names, each with the worlds that have it."""
    worlds: dict[str, list[str]] = {}
    for w in envs.ENV_NAMES:
        for n in envs.baseline_names(w):
            worlds.setdefault(n, []).append(w)
    return ", ".join(n if len(ws) == len(envs.ENV_NAMES) else f"{n} ({', '.join(ws)})"
                     for n, ws in worlds.items())


def _load_trained(policies, envs, text: str):
    """The trained policy --policy names; an unknown name that is no path lists the names."""
    import difflib
    from pathlib import Path

    if not Path(text).exists():
        names = [n for w in envs.ENV_NAMES for n in envs.baseline_names(w)]
        near = difflib.get_close_matches(text, names, n=1)
        raise ValueError(f"--policy {text}: no such file or directory, and no reference policy "
                         f"of that name: {_policy_names(envs)}, or a run dir, checkpoint dir, "
                         f"policy.pt or .npz of Params"
                         + (f" (did you mean {near[0]}?)" if near else ""))
    return policies.load_policy(text)


def run(args: argparse.Namespace) -> int:
    from fedhub import config, envs
    from fedhub.config.memory import machine_ram
    from fedhub.envs import registry
    from fedhub.envs.render import render_episode
    from fedhub.tools import policies

    trained = None
    try:
        _check_flags(args)
        references = {n for w in envs.ENV_NAMES for n in envs.baseline_names(w)}
        if args.policy not in references:
            trained = _load_trained(policies, envs, args.policy)
        name, params = _resolve(args, trained)
        if not envs.is_builtin(name):
            registry.spec(name, params)  # an unknown name says so (WorldError), not "third-party"
            raise ValueError(f"{name} is a third-party world: fedhub render draws the built-in "
                             f"worlds only ({', '.join(envs.ENV_NAMES)}); use the env's own "
                             "render_mode (docs/worlds.md, 'Limits')")
        world = envs.make_params(name, **params)
        if trained is not None:
            trained.check_world(name, params)
        # The episode's UAVs are bounded as a config's evaluation is (half the RAM).
        policies.check_flight(1, args.n_uavs, args.seed, registry.spec(name, params).obs_dim,
                              steps=world.max_steps + 1, ram=machine_ram(),
                              share=config.MEMORY_FRACTION,
                              flags={"episodes": None, "uavs": "--n-uavs"})
    except (ValueError, TypeError, OSError) as exc:  # PolicyError, WorldError are ValueErrors
        print(f"fedhub render: {exc}", file=sys.stderr)
        return 2
    try:
        policy = trained.act if trained else args.policy
        if args.out.endswith(FILMS):
            from fedhub.envs.film import animate_episode

            res = animate_episode(name, args.out, policy=policy, seed=args.seed,
                                  n_uavs=args.n_uavs, fps=args.fps, every=args.every, **params)
        else:
            res = render_episode(name, args.out, policy=policy, seed=args.seed,
                                 n_uavs=args.n_uavs, **params)
    except ValueError as exc:
        print(f"fedhub render: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {name}, policy {args.policy}, {res['steps']} steps, "
          f"outcomes {', '.join(res['outcomes'])}")
    return 0
