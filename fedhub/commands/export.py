"""`fedhub export RUN_DIR [--round N] --out policy.pt`: the global Q-network as a torch state_dict.

Writes `policy.pt` (a `state_dict` of `fedhub.rl.dqn.QNet`, loadable with
`torch.load(..., weights_only=True)`) and `policy.json` beside it (architecture, observation and
action spaces, world, env params, config hash, round). The loader is `fedhub.tools.policies`.
"""

from __future__ import annotations

import argparse
import sys

HELP = "export a run's global Q-network as a torch state_dict (policy.pt + policy.json)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="RUN_DIR",
                        help="run dir (or a checkpoint dir / global.npz) to export")
    parser.add_argument("--round", type=int, default=None, metavar="N",
                        help="the checkpoint after round N (1-based; default: the latest)")
    parser.add_argument("--out", required=True,
                        help="output file ending in .pt, e.g. policy.pt (sidecar: policy.json)")


def run(args: argparse.Namespace) -> int:
    from fedhub.tools import policies

    try:
        meta = policies.export(args.source, args.out, round=args.round)
    except (policies.PolicyError, OSError) as exc:
        print(f"fedhub export: {exc}", file=sys.stderr)
        return 2
    rnd = meta.get("rounds_completed")
    print(f"wrote {args.out} and {policies.sidecar_path(args.out)}: {meta.get('world') or 'world unknown'}, "
          f"layers {meta['architecture']['layer_sizes']}"
          + (f", after round {rnd}" if rnd is not None else ""))
    return 0
