"""`fedhub eval RUN_DIR|policy.pt [--episodes N] [--world W] [--seed S] [--json]`.

Flies the greedy policy, the random policy and the hazard-blind heuristic on the same episodes
(`fedhub.envs.evaluate`) and prints their success and failure rates. Without options the
episodes are the run's own test evaluation of that checkpoint, so the policy's success equals
the run's figure. `--json` prints one JSON object: the policy's rates at the top level
(`success_rate`, ...), then `random`, `heuristic` and `policy` with the same keys.
"""

from __future__ import annotations

import argparse
import json
import sys

HELP = "evaluate a trained policy against random and the heuristic on the same episodes"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="RUN_DIR|POLICY",
                        help="run dir, checkpoint dir, global.npz or an exported policy.pt")
    parser.add_argument("--round", type=int, default=None, metavar="N",
                        help="with a run dir: the checkpoint after round N (1-based; default latest)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes (default: the run's protocol.eval_episodes)")
    parser.add_argument("--uavs", type=int, default=None,
                        help="UAVs per episode (default: the run's protocol.eval_uavs)")
    parser.add_argument("--world", default=None, help="env name (default: the policy's world)")
    parser.add_argument("--seed", type=int, default=None,
                        help="episode seed (default: the seed of the run's own evaluation)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="env parameter, e.g. --set wind_speed_mps=[6,6] (repeatable)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _parse_sets(items: list[str]) -> dict:
    """Env parameters from `--set k=v` (or `env.params.k=v`), each read as the config reads a
    `--set` (`fedhub.config.parse_override`: a YAML value, bounded)."""
    from fedhub import config

    out = {}
    for text in items:
        try:
            parts, value = config.parse_override(text)
        except config.ConfigError as exc:
            raise ValueError(f"--set: {exc}") from None
        out[".".join(parts).removeprefix("env.params.")] = value
    return out


def format_table(res: dict) -> str:
    """The three policies side by side, one row per rate."""
    who = [w for w in ("policy", "random", "heuristic") if w in res]  # third-party: no heuristic
    rows = [("", *who)]
    for key in ("success_rate", "hazard_failure_rate", "collision_rate", "out_of_bounds_rate",
                "timeout_rate"):
        rows.append((key.removesuffix("_rate").replace("_", " "),
                     *(f"{res[w][key]:.1%}" for w in who)))
    rows.append(("mean return", *(f"{res[w]['mean_return']:.2f}" for w in who)))
    w0 = max(len(r[0]) for r in rows)
    lines = [f"{r[0]:<{w0}}  " + "  ".join(f"{c:>9}" for c in r[1:]) for r in rows]
    head = (f"{res['world']}: {res['episodes']} episodes x {res['uavs']} UAVs "
            f"({res['n_uav_episodes']} UAV-episodes), seed {res['seed']}")
    if res.get("run_success_rate") is not None:
        head += f"; the run measured {res['run_success_rate']:.1%} on these episodes"
    return "\n".join([head, *lines])


def run(args: argparse.Namespace) -> int:
    from fedhub import config, envs
    from fedhub.config.memory import machine_ram
    from fedhub.tools import policies

    try:
        pol = policies.load_policy(args.source, round=args.round)
        episodes, uavs, seed = policies.evaluation_size(pol, args.episodes, args.uavs, args.seed)
        world = args.world or pol.world
        # Every episode is flown at once: bounded as a config's evaluation is (half the RAM).
        policies.check_flight(episodes, uavs, seed, pol.obs_dim,
                              pairs=world is None or envs.is_builtin(world),
                              ram=machine_ram(), share=config.MEMORY_FRACTION)
        res = policies.evaluate(pol, episodes=episodes, seed=seed, uavs=uavs,
                                world=args.world, **_parse_sets(args.overrides))
    except (policies.PolicyError, ValueError, TypeError, OSError) as exc:
        print(f"fedhub eval: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0
