"""The decisive runs' statistics: PER against uniform (paired over seeds) and ρ(SR, KER).

    .venv/bin/python ops/decisive_stats.py runs/sweeps/decisive_per_2core [runs/sweeps/decisive_ker_2core]

From the first sweep's `results.csv`: per world and b, the paired difference PER − uniform of
the final test success over seeds (mean, 95 % bootstrap CI over seeds, paired t-test p) and the
ratio PER / uniform; then pooled over b (Wilcoxon signed-rank and paired t over all pairs).
From the PER trials of all the sweeps given: per world, Spearman ρ between final success and
KER at the converged stage (`ker_converged`) over the (K, b) configurations (mean over seeds,
the paper's protocol) and over the trials, with p, a bootstrap CI (configurations resampled)
and the power of the test to detect the paper's ρ (0.37 PD-Chem, 0.70 SD-Fire) at α = 0.05:
the report's own p and power (`fedhub.study.stats`: exact permutation p up to 9 points). Also the buffers' κ fraction from the trials' diagnostics. Markdown tables, and
the last line one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

from fedhub.journal import rundir
from fedhub.study import stats as study_stats

PAPER_RHO = {"pd_chem": 0.37, "sd_fire": 0.70}


def rows_of(sweep: Path) -> list[dict]:
    path = sweep / "results.csv"
    if not path.exists():
        return []
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("status", "ok") == "ok"]
    for r in rows:
        r["_sweep"] = sweep
    return rows


def num(x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v


def boot_ci(x: np.ndarray, stat=np.mean, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of `stat` over the values (seeds or configurations)."""
    x = np.asarray(x, float)
    if x.size < 2 or np.ptp(x) == 0:
        v = float(stat(x)) if x.size else float("nan")
        return v, v
    res = stats.bootstrap((x,), stat, n_resamples=10_000, confidence_level=0.95,
                          method="percentile", random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def per_vs_uniform(rows: list[dict]) -> list[dict]:
    cells: dict = defaultdict(dict)
    for r in rows:
        cells[(r["env"], int(r["protocol.b"]))].setdefault(r["replay.kind"], {})[int(r["seed"])] = \
            num(r["final_success"])
    out = []
    for (env, b), kinds in sorted(cells.items()):
        per, uni = kinds.get("per", {}), kinds.get("uniform", {})
        seeds = sorted(set(per) & set(uni))
        if not seeds:
            continue
        p = np.array([per[s] for s in seeds])
        u = np.array([uni[s] for s in seeds])
        d = p - u
        lo, hi = boot_ci(d)
        t_p = float(stats.ttest_rel(p, u).pvalue) if len(seeds) > 1 and np.ptp(d) > 0 else float("nan")
        out.append({"env": env, "b": b, "n": len(seeds), "per": float(p.mean()), "uniform": float(u.mean()),
                    "diff": float(d.mean()), "ci": [lo, hi], "p_ttest": t_p,
                    "ratio": float(p.mean() / u.mean()) if u.mean() > 0 else float("inf"),
                    "pairs": [[float(a), float(c)] for a, c in zip(p, u, strict=True)]})
    return out


def power_paired_t(effect: float, sd: float, n: int, alpha: float = 0.05) -> float:
    """Power of the two-sided paired t-test with n pairs to detect a mean difference `effect`
    when the differences have standard deviation `sd` (noncentral t)."""
    if n < 2 or not sd > 0:
        return float("nan")
    df, nc = n - 1, effect / (sd / math.sqrt(n))
    crit = stats.t.ppf(1 - alpha / 2, df)
    power = float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc))
    return power if math.isfinite(power) else float(abs(nc) > crit)  # nct fails at huge nc


def paper_effect(env: str, uniform: float) -> float:
    """The paper's PER − uniform claim in success points: PD-Chem +8 (the low end of 8–15),
    SD-Fire 2× (the low end of 2–5×), i.e. + the uniform rate."""
    return 0.08 if env == "pd_chem" else uniform


def pooled(cells: list[dict]) -> list[dict]:
    out = []
    for env in sorted({c["env"] for c in cells}):
        pairs = np.array([pr for c in cells if c["env"] == env for pr in c["pairs"]])
        d = pairs[:, 0] - pairs[:, 1]
        lo, hi = boot_ci(d)
        w = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) and d.size >= 2 else float("nan")
        t = float(stats.ttest_rel(pairs[:, 0], pairs[:, 1]).pvalue) if np.ptp(d) > 0 else float("nan")
        effect = paper_effect(env, float(pairs[:, 1].mean()))
        sd = float(np.std(d, ddof=1)) if d.size > 1 else float("nan")
        out.append({"env": env, "n_pairs": int(d.size), "per": float(pairs[:, 0].mean()),
                    "sd_diff": sd, "paper_effect": effect,
                    "power_at_paper_effect": power_paired_t(effect, sd, int(d.size)),
                    "uniform": float(pairs[:, 1].mean()), "diff": float(d.mean()), "ci": [lo, hi],
                    "p_wilcoxon": w, "p_ttest": t,
                    "ratio": float(pairs[:, 0].mean() / pairs[:, 1].mean())
                    if pairs[:, 1].mean() > 0 else float("inf")})
    return out


def rho_ker(rows: list[dict], col: str = "ker_converged") -> list[dict]:
    """Spearman ρ of final success against `col` (ker_converged, ucr_mean or protocol.K)."""
    out = []
    per = [r for r in rows if r.get("replay.kind", "per") == "per"]
    for env in sorted({r["env"] for r in per}):
        trials = {}
        for r in per:
            if r["env"] != env:
                continue
            K = int(r.get("protocol.K") or 16)
            sr, k = num(r["final_success"]), (K if col == "protocol.K" else num(r[col]))
            if math.isfinite(sr) and math.isfinite(k):
                key = (int(r.get("protocol.K") or 16), int(r["protocol.b"]), int(r["seed"]))
                trials[key] = (sr, k)  # the same trial in two sweeps counts once
        configs: dict = defaultdict(list)
        for (K, b, _s), v in trials.items():
            configs[(K, b)].append(v)
        pts = np.array([np.mean(v, axis=0) for _, v in sorted(configs.items())])
        tp = np.array(list(trials.values()))
        row = {"env": env, "x": col, "n_configs": len(pts), "n_trials": len(tp),
               "cells": [[K, b, len(v)] for (K, b), v in sorted(configs.items())]}
        for name, x in (("configs", pts), ("trials", tp)):
            if len(x) >= 3 and np.ptp(x[:, 0]) > 0 and np.ptp(x[:, 1]) > 0:
                res = study_stats.spearman(x[:, 0], x[:, 1])  # the report's: exact p for n <= 9
                rng = np.random.default_rng(1)
                boots = []
                for _ in range(2000):
                    i = rng.integers(0, len(x), len(x))
                    if np.ptp(x[i, 0]) > 0 and np.ptp(x[i, 1]) > 0:
                        boots.append(stats.spearmanr(x[i, 0], x[i, 1]).statistic)
                lo, hi = (np.percentile(boots, [2.5, 97.5]) if boots else (float("nan"),) * 2)
                row[name] = {"rho": res["rho"], "p": res["p"], "ci": [float(lo), float(hi)],
                             "power_at_paper_rho": study_stats.power_spearman(
                                 PAPER_RHO.get(env, 0.5), len(x))}
        out.append(row)
    return out


def key_fractions(rows: list[dict]) -> list[dict]:
    acc: dict = defaultdict(lambda: {"key": [], "resolved": [], "stage": set()})
    seen = set()
    for r in rows:
        d = r["_sweep"] / "trials" / r["trial"] / rundir.DIAGNOSTICS
        if not d.exists() or (r["env"], r["trial"]) in seen:
            continue
        seen.add((r["env"], r["trial"]))
        for x in rundir.read_jsonl(d):
            a = acc[(r["env"], r.get("replay.kind", "per"))]
            if x.get("key_fraction") is not None:
                a["key"].append(float(x["key_fraction"]))
            if x.get("resolved_fraction") is not None:
                a["resolved"].append(float(x["resolved_fraction"]))
            a["stage"].add(x.get("stage"))
    return [{"env": env, "kind": kind, "n": len(a["key"]),
             "key_mean": float(np.mean(a["key"])) if a["key"] else None,
             "key_min": float(np.min(a["key"])) if a["key"] else None,
             "key_max": float(np.max(a["key"])) if a["key"] else None,
             "resolved_mean": float(np.mean(a["resolved"])) if a["resolved"] else None,
             "stages": sorted(s for s in a["stage"] if s)}
            for (env, kind), a in sorted(acc.items())]


def pct(x: float) -> str:
    return f"{100 * x:.1f}" if math.isfinite(x) else "–"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweeps", nargs="+", type=Path)
    a = ap.parse_args(argv)
    first = rows_of(a.sweeps[0])
    allrows = [r for s in a.sweeps for r in rows_of(s)]
    cells = per_vs_uniform(first)
    pool = pooled(cells) if cells else []
    rho = [r for col in ("ker_converged", "ucr_mean", "protocol.K") for r in rho_ker(allrows, col)]
    kf = key_fractions(allrows)
    print("| world | b | pairs | PER % | uniform % | PER − uniform, points [95 % CI] | paired t p | PER / uniform |")
    print("|---|---|---|---|---|---|---|---|")
    for c in cells:
        print(f"| {c['env']} | {c['b']} | {c['n']} | {pct(c['per'])} | {pct(c['uniform'])} | "
              f"{100 * c['diff']:+.1f} [{100 * c['ci'][0]:+.1f}, {100 * c['ci'][1]:+.1f}] | "
              f"{c['p_ttest']:.2f} | {c['ratio']:.2f} |")
    for c in pool:
        print(f"| {c['env']} | all | {c['n_pairs']} | {pct(c['per'])} | {pct(c['uniform'])} | "
              f"{100 * c['diff']:+.1f} [{100 * c['ci'][0]:+.1f}, {100 * c['ci'][1]:+.1f}] | "
              f"t {c['p_ttest']:.2f}, Wilcoxon {c['p_wilcoxon']:.2f} | {c['ratio']:.2f} |")
    for c in pool:
        print(f"{c['env']}: paired-t power to detect the paper's effect (+{100 * c['paper_effect']:.1f}"
              f" points) with {c['n_pairs']} pairs, sd of the differences {100 * c['sd_diff']:.1f}"
              f" points: {c['power_at_paper_effect']:.2f}")
    print()
    print("| world | x | points | n | ρ(SR, x) | p | 95 % CI | power at the paper's ρ(SR, KER) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rho:
        for name in ("configs", "trials"):
            if name in r:
                x = r[name]
                n = r["n_configs"] if name == "configs" else r["n_trials"]
                print(f"| {r['env']} | {r['x']} | {name} | {n} | {x['rho']:+.2f} | {x['p']:.2f} | "
                      f"[{x['ci'][0]:+.2f}, {x['ci'][1]:+.2f}] | {x['power_at_paper_rho']:.2f} |")
    print()
    print("| world | replay | diagnostics | stage | κ fraction mean (min–max) | resolved mean |")
    print("|---|---|---|---|---|---|")
    for k in kf:
        if k["n"]:
            print(f"| {k['env']} | {k['kind']} | {k['n']} | {', '.join(k['stages'])} | "
                  f"{pct(k['key_mean'])} % ({pct(k['key_min'])}–{pct(k['key_max'])}) | "
                  f"{pct(k['resolved_mean'] or float('nan'))} % |")
    print(json.dumps({"per_vs_uniform": cells, "pooled": pool, "rho_ker": rho, "kappa": kf},
                     default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
