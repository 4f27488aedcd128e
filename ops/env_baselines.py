"""Reference-policy baselines of the two worlds (issue 3 tuning targets).

Runs every registered reference policy (`envs.baseline_names`: random, the hazard-blind
straight-to-goal heuristic, SD-Fire's lead pursuit, PD-Chem's plume-aware path) on fresh
episodes of PD-Chem and SD-Fire and reports, per UAV-episode, the success, hazard-failure,
out-of-bounds, collision and timeout rates, the mean return and the mean flight energy.

    .venv/bin/python ops/env_baselines.py [--episodes 2000] [--n-uavs 4] [--seed 0] [--quick]

Targets: random success < 10 % in both worlds; the PD-Chem heuristic clearly above random with
hazard failures left to remove. The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from fedhub import envs  # noqa: E402

KEYS = ("success_rate", "hazard_failure_rate", "out_of_bounds_rate", "collision_rate", "timeout_rate")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2000, help="episodes per (env, policy)")
    ap.add_argument("--n-uavs", type=int, default=4, help="UAVs per episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="250 episodes")
    args = ap.parse_args()
    n_ep = 250 if args.quick else args.episodes
    out = {"episodes": n_ep, "n_uavs": args.n_uavs, "seed": args.seed}
    print(f"{'env':8} {'policy':12} " + " ".join(f"{k.replace('_rate', ''):>15}" for k in KEYS)
          + f" {'return':>8} {'E_fly kJ':>9}")
    for name in envs.ENV_NAMES:
        for policy in envs.baseline_names(name):
            t0 = time.perf_counter()
            r = envs.evaluate(name, policy, n_ep, seed=args.seed, n_uavs=args.n_uavs)
            r["seconds"] = round(time.perf_counter() - t0, 2)
            out[f"{name}/{policy}"] = r
            print(f"{name:8} {policy:12} " + " ".join(f"{100 * r[k]:14.1f}%" for k in KEYS)
                  + f" {r['mean_return']:8.2f} {r['energy_fly_j'] / 1e3:9.2f}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
