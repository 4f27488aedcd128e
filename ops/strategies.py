"""Aggregation strategies under clean and Byzantine rounds: trials run, then tabulated.

Each trial is `fedhub up CONFIG --mode local --no-tui --run-dir DIR --set ... [--chaos SPEC]`
(the same driver every run uses), in a subprocess under `nice -n 10`, `--workers` at a time; a
trial whose run dir already has a summary.json is reused. The table gives per trial the final
and best test success, the energy total, the updates rejected and corrupted (events), and
whether the final θ is finite.

    .venv/bin/python ops/strategies.py byzantine --config configs/learn_check.yaml \\
        --set topology.clusters=4 --set protocol.eval_episodes=64 --out runs/byz
    .venv/bin/python ops/strategies.py compare --config configs/pd_chem.yaml --rounds 150 \\
        --seeds 0 --out runs/strat

`byzantine`: a clean FedAvg run, then for "1 bad learner per cluster" (scale:50 on the first
active learner of every cluster) and "1 bad cluster of 4" (scale:50 on cluster 0): FedAvg
without the check, FedAvg with the check, and median / trimmed mean / Krum at both levels with
the check off. `compare`: every built-in strategy, clean, at its default parameters. The last
output line is one JSON object.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from fedhub.journal import rundir  # noqa: E402

sys.path.insert(0, str(ROOT / "ops"))
import ablate  # noqa: E402  (ops/ablate.py: the trial runner)

NOCHECK = ["aggregation.check.enabled=false"]


def both(name: str, *params: str) -> list[str]:
    return [f"aggregation.{lv}.name={name}" for lv in ("cluster", "global")] + [
        f"aggregation.{lv}.{p}" for lv in ("cluster", "global") for p in params]


ROBUST = {"median": both("median"), "trimmed_mean": both("trimmed_mean", "trim=0.25"),
          "krum": both("krum", "f=1", "m=3")}
ATTACKS = {"learner": "byzantine=scale:50,who=learner:c*:0",
           "cluster": "byzantine=scale:50,who=cluster:c0"}
COMPARE = {"fedavg": [], "fedprox": ["aggregation.cluster.name=fedprox",
                                     "aggregation.cluster.mu=0.01"],
           "fedadam": ["aggregation.global.name=fedadam"],
           "fedyogi": ["aggregation.global.name=fedyogi"],
           "fedadagrad": ["aggregation.global.name=fedadagrad"],
           **ROBUST}


def trials(kind: str) -> dict[str, tuple[list[str], str | None]]:
    if kind == "compare":
        return {n: (o, None) for n, o in COMPARE.items()}
    out = {"clean/fedavg": ([], None)}
    for a in ("learner", "cluster"):
        out[f"{a}/fedavg_nocheck"] = (NOCHECK, ATTACKS[a])
        out[f"{a}/fedavg_check"] = ([], ATTACKS[a])
        for n, o in ROBUST.items():
            out[f"{a}/{n}"] = (o + NOCHECK, ATTACKS[a])
    return out


def run_trial(cmd: list[str], run_dir: Path) -> float:
    """`ops/ablate.py`'s trial runner (reuse, skip a trial another invocation runs); seconds."""
    return ablate.run_trial(cmd, run_dir)[1]


def read_trial(run_dir: Path) -> dict | None:
    summ = rundir.read_summary(run_dir)
    if summ is None:
        return None
    kinds: dict[str, int] = {}
    for ev in rundir.read_jsonl(run_dir / rundir.EVENTS):
        kinds[ev.get("kind")] = kinds.get(ev.get("kind"), 0) + 1
    ck = rundir.latest_checkpoint(run_dir)
    finite = None
    if ck is not None:
        theta = rundir.read_theta(ck / rundir.GLOBAL_NPZ)
        finite = bool(all(np.isfinite(v).all() for v in theta.values()))
    return {"final": summ.get("final_success_rate"), "best": summ.get("best_success_rate"),
            "energy_kj": (summ.get("energy_total") or {}).get("total", float("nan")) / 1e3,
            "rounds": summ.get("rounds"), "rejected": kinds.get("update_rejected", 0),
            "corrupted": kinds.get("fault_injected", 0), "theta_finite": finite,
            "wall_s": summ.get("wall_time_s")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=("byzantine", "compare"))
    ap.add_argument("--config", default="configs/learn_check.yaml")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--rounds", type=int)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--only", nargs="*", help="trial names to run (default: all)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    every = trials(args.kind)
    todo = {k: every[k] for k in args.only} if args.only else every  # --only: in its order
    jobs = []
    for name, (overrides, chaos) in todo.items():
        for seed in args.seeds:
            d = out / name / f"seed{seed}"
            cmd = ["nice", "-n", "10", str(ROOT / ".venv/bin/fedhub"), "up", args.config, "--mode",
                   "local", "--no-tui", "--run-dir", str(d), "--set", f"run.seed={seed}"]
            if args.rounds:
                cmd += ["--rounds", str(args.rounds)]
            for o in [*args.overrides, *overrides]:
                cmd += ["--set", o]
            if chaos:
                cmd += ["--chaos", chaos]
            jobs.append((name, seed, cmd, d))
    if not args.table_only:
        with cf.ThreadPoolExecutor(args.workers) as pool:
            futs = {pool.submit(run_trial, cmd, d): (n, s) for n, s, cmd, d in jobs}
            for f in cf.as_completed(futs):
                n, s = futs[f]
                print(f"done {n} seed {s} in {f.result():.0f} s", flush=True)
    results: dict[str, list[dict]] = {}
    for name, seed, _, d in jobs:
        r = read_trial(d)
        if r is not None:
            results.setdefault(name, []).append({"seed": seed, **r})
    print("| trial | seeds | rounds | final success % (per seed) | mean | best % | energy kJ | "
          "updates rejected | updates corrupted | θ finite |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    summary = {}
    for name, rs in results.items():
        fin = [r["final"] for r in rs if r["final"] is not None]
        mean = float(np.mean(fin)) * 100 if fin else float("nan")
        summary[name] = {"final_mean": mean, "seeds": [r["seed"] for r in rs],
                         "energy_kj": float(np.mean([r["energy_kj"] for r in rs])),
                         "rejected": sum(r["rejected"] for r in rs),
                         "theta_finite": all(r["theta_finite"] for r in rs)}
        per = ", ".join(f"{r['final'] * 100:.1f}" if r["final"] is not None else "—" for r in rs)
        best = np.mean([r["best"] or 0 for r in rs]) * 100
        print(f"| {name} | {len(rs)} | {rs[0]['rounds']} | {per} | {mean:.1f} | {best:.1f} | "
              f"{summary[name]['energy_kj']:.0f} | {summary[name]['rejected']} | "
              f"{sum(r['corrupted'] for r in rs)} | {summary[name]['theta_finite']} |")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
