"""The paper's findings, each tested on a sweep's trials (fedhub/study/stats.py decides).

Each finding is a test on the trials (seed-level rows) of one world within one regime, with
an effect, its bootstrap CI over seeds, a p-value, the power against the paper's effect and
the verdict of `stats.verdict`. docs/reproduction.md, "How the report decides", states each
finding's test.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fedhub.study import stats
from fedhub.study.table import (
    B_KEY,
    K_KEY,
    KIND_KEY,
    configurations,
    finite,
    fmt,
    fmt_ci,
    monotone_frac,
    regime_keys,
    regimes,
    worlds,
)

#: The findings that concern task success (the target: pure noise never reproduces one).
SUCCESS_SIDE = {"per_chem", "per_fire", "rho_chem", "rho_fire", "rho_k", "rho_ucr", "b_success"}
#: |ρ| bound of the paper's "negligible" correlations (PD-Chem, §V).
RHO_BOUND = 0.05
#: The smallest UCR cut along K or b that counts as "UCR falls" (relative, over the swept range).
UCR_SESOI = 0.10
#: Learning energy "grows with K" only by at least this much over the swept K range (the paper:
#: "substantially different energy costs") and by more than twice its seed-to-seed noise.
ENERGY_SESOI = 0.10


@dataclass
class Finding:
    id: str
    paper: str
    check: Callable[[list[dict], str], dict]  # (trial rows of one regime, env) -> result


class NotMeasured(Exception):
    """The sweep lacks what a finding needs (the reason is the message)."""


def _kind_rows(rows: list[dict], env: str, kind: str | None = None) -> list[dict]:
    """The trials of a world; with several replay kinds, those of `kind` (PER by default)."""
    rs = [r for r in rows if r.get("env") == env]
    kinds = sorted({r.get(KIND_KEY) for r in rs if r.get(KIND_KEY)})
    if kinds:
        kind = kind or ("per" if "per" in kinds else kinds[0])
        rs = [r for r in rs if r.get(KIND_KEY) == kind]
    return rs


class _Layout:
    """Trials grouped by configuration (`keys`, default (K, b)), laid out cell after cell for
    `stats.boot_index`; only trials where every column of `need` is finite."""

    def __init__(self, rows: list[dict], need: tuple[str, ...], keys=(K_KEY, B_KEY)):
        cells: dict[tuple, list[dict]] = {}
        for r in rows:
            if all(finite(r.get(c)) for c in need) and all(r.get(k) is not None for k in keys):
                cells.setdefault(tuple(r.get(k) for k in keys), []).append(r)
        self.keys = sorted(cells, key=lambda k: tuple(str(type(v)) + str(v).zfill(12) for v in k))
        self.cells = [sorted(cells[k], key=lambda r: r.get("seed", 0)) for k in self.keys]
        self.rows = [r for c in self.cells for r in c]
        self.sizes = [len(c) for c in self.cells]
        self.key_names = keys

    def col(self, name: str) -> np.ndarray:
        return np.array([float(r[name]) for r in self.rows])

    def cell_col(self, key: str) -> np.ndarray:
        """A configuration column, one value per cell."""
        i = self.key_names.index(key)
        return np.array([k[i] for k in self.keys])

    def means(self, name: str) -> np.ndarray:
        return np.array([np.mean([float(r[name]) for r in c]) for c in self.cells])

    def boot(self, cells_too: bool):
        return stats.boot_index(self.sizes, cells_too=cells_too)

    def __len__(self) -> int:
        return len(self.rows)


def _result(test: str, n: int, effect, lo, hi, p, power, verdict: str, text: str, **extra) -> dict:
    return {"test": test, "n": n, "effect": effect, "lo": lo, "hi": hi, "p": p, "power": power,
            "verdict": verdict, "measured": text, **extra}


def _design(lay: _Layout, axes: list[str], fixed: str | None = None) -> np.ndarray:
    """[cells, k]: 1, log2 of each axis, one dummy per further level of `fixed`."""
    cols = [np.ones(len(lay.keys))] + [np.log2(lay.cell_col(a).astype(float)) for a in axes]
    if fixed:
        f = lay.cell_col(fixed)
        cols += [(f == v).astype(float) for v in sorted(set(f.tolist()))[1:]]
    return np.column_stack(cols)


def _fit(lay: _Layout, X_cells: np.ndarray, y: np.ndarray) -> dict:
    """OLS over the trials (each with its cell's design row), seeds as replicates."""
    X = np.repeat(X_cells, lay.sizes, axis=0)
    return stats.ols(X, y)


def _se(fit: dict, i: int) -> float:
    return math.sqrt(max(0.0, float(fit["cov"][i, i])))


def _check_ucr_slope(axis: str, other: str):
    """UCR falls with `axis` (the other fixed): OLS of log UCR on log2(axis) with one level per
    value of `other`, trials as replicates; the claim is a cut of at least UCR_SESOI over the
    swept range."""
    def check(rows, env):
        lay = _Layout([r for r in _kind_rows(rows, env) if finite(r.get("ucr_mean"))
                       and r["ucr_mean"] > 0], ("ucr_mean",))
        values = sorted(set(lay.cell_col(axis).tolist())) if lay.keys else []
        if len(values) < 2:
            raise NotMeasured(f"fewer than two values of {axis}")
        span = math.log2(values[-1]) - math.log2(values[0])
        beta, se, df, slopes, lo, hi = _log_linear(lay, _design(lay, [axis], other), "ucr_mean",
                                                   span)
        sesoi = math.log(1 - UCR_SESOI) / span  # the claimed slope: at least a 10 % cut
        power = stats.power_z(-sesoi, _boot_se(slopes))
        verdict = stats.verdict(lo, hi, null=0.0, region=(-math.inf, -UCR_SESOI), side=-1,
                                power=power, effect=math.expm1(beta * span))
        falls, steps = monotone_frac(configurations(lay.rows), axis, other, "ucr_mean")
        rel = math.expm1(beta * span)
        name = axis.split(".")[-1]
        text = (f"UCR changes by {100 * rel:+.0f} % over {name} {values[0]}→{values[-1]} (95 % CI "
                f"{fmt_ci(lo, hi, '+.0%')}; log-linear fit, {other.split('.')[-1]} fixed); falls in "
                f"{100 * falls:.0f} % of {steps} steps")
        return _result(f"OLS log UCR ~ log2 {name} + level of {other.split('.')[-1]}", len(lay),
                       rel, lo, hi, stats.t_p(beta, se, df), power, verdict, text)
    return check


def _log_linear(lay: _Layout, X: np.ndarray, col: str, span: float):
    """OLS of log `col` on the design X (column 1 the swept axis in log2): its coefficient, SE
    and degrees of freedom, the bootstrap draws of it, and the 95 % CI of the relative change
    over `span` octaves."""
    if len(lay) <= X.shape[1]:
        raise NotMeasured("too few trials for the regression")
    y = np.log(lay.col(col))
    fit = _fit(lay, X, y)
    idx, mask = lay.boot(cells_too=False)
    slopes = stats.ols_within(X, y, idx, mask)[:, 1]
    lo, hi = stats.ci(np.expm1(slopes * span))
    return float(fit["beta"][1]), _se(fit, 1), fit["df"], slopes, lo, hi


def _boot_se(draws: np.ndarray) -> float | None:
    d = np.asarray(draws, float)
    d = d[np.isfinite(d)]
    return float(np.std(d, ddof=1)) if d.size > 1 else None


def _cut(cm: np.ndarray, axis_vals: np.ndarray, lo_v, hi_v) -> np.ndarray:
    """1 − mean UCR at axis = hi_v / at lo_v, per row of cell means `cm` [n, cells]."""
    a = cm[..., axis_vals == lo_v].mean(-1)
    b = cm[..., axis_vals == hi_v].mean(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(a > 0, 1.0 - b / a, np.nan)


def _check_b_cuts_ucr(rows, env):
    lay = _Layout(_kind_rows(rows, env), ("ucr_mean",))
    if not lay.keys or not {8, 256} <= set(lay.cell_col(B_KEY).tolist()):
        raise NotMeasured("needs b = 8 and b = 256")
    bv, kv = lay.cell_col(B_KEY), lay.cell_col(K_KEY)
    ks = sorted(set(kv.tolist()))
    k_lo, k_hi = (8, 64) if {8, 64} <= set(ks) else (ks[0], ks[-1])
    y = lay.col("ucr_mean")
    cut_b = float(_cut(lay.means("ucr_mean"), bv, 8, 256))
    idx, mask = lay.boot(cells_too=False)
    cm = stats.cell_means(y, idx, mask)
    draws = _cut(cm, bv, 8, 256)
    lo, hi = stats.ci(draws)
    fin = draws[np.isfinite(draws)]
    se = float(np.std(fin, ddof=1)) if fin.size > 1 else None
    p = float(max(np.mean(fin <= 0.60), 1 / fin.size)) if fin.size else None
    power = stats.power_z(0.10, se)  # a cut 10 points beyond the paper's bound
    verdict = stats.verdict(lo, hi, null=0.60, region=(0.60, 1.0), side=+1, power=power,
                            effect=cut_b)
    text = f"b 8→256 cuts UCR by {100 * cut_b:.0f} % (95 % CI {fmt_ci(lo, hi, '.0%')})"
    if len(ks) >= 2:
        cut_k = float(_cut(lay.means("ucr_mean"), kv, k_lo, k_hi))
        dlo, dhi = stats.ci(draws - _cut(cm, kv, k_lo, k_hi))
        text += (f", K {k_lo}→{k_hi} by {100 * cut_k:.0f} % (b's cut − K's: 95 % CI "
                 f"{fmt_ci(dlo, dhi, '+.0%')})")
        if verdict == stats.REPRODUCED and not (dlo is not None and dlo > 0):
            verdict = stats.INCONCLUSIVE  # b's cut is not shown to exceed K's
        if dhi is not None and dhi < 0 and power is not None and power >= stats.MIN_POWER:
            verdict = stats.CONTRADICTED
    else:
        text += f"; K's cut not measured (one K: {ks[0]})"
        if verdict == stats.REPRODUCED:
            verdict = stats.INCONCLUSIVE  # the claim's second half is untested
    return _result("bootstrap over seeds, one-sided against 60 %", len(lay), cut_b, lo, hi, p,
                   power, verdict, text)


def _pairs(rows: list[dict], env: str) -> _Layout:
    """One row per (K, b, seed) with both PER and uniform: `per` and `uniform` final success."""
    by: dict[tuple, dict] = {}
    for r in rows:
        if r.get("env") == env and finite(r.get("final_success")) and r.get(KIND_KEY):
            key = (r.get(K_KEY), r.get(B_KEY), r.get("seed"))
            by.setdefault(key, {})[r[KIND_KEY]] = r["final_success"]
    pairs = [{K_KEY: k, B_KEY: b, "seed": s, "per": v["per"], "uniform": v["uniform"]}
             for (k, b, s), v in by.items() if {"per", "uniform"} <= set(v)]
    return _Layout(pairs, ("per", "uniform"))


def _check_per_beats_uniform(region: tuple[float, float], ratio: bool):
    def check(rows, env):
        lay = _pairs(rows, env)
        if not len(lay):
            raise NotMeasured("needs PER and uniform at the same (K, b) and seed")
        pv, uv = lay.col("per"), lay.col("uniform")
        t = stats.paired_t(pv - uv)
        mp, mu = float(pv.mean()), float(uv.mean())
        se = t["sd"] / math.sqrt(t["n"]) if t["sd"] is not None else None
        idx, mask = lay.boot(cells_too=True)
        if ratio:
            bu = stats.grand_mean(uv, idx, mask)
            with np.errstate(divide="ignore", invalid="ignore"):
                draws = np.where(bu > 0, stats.grand_mean(pv, idx, mask) / bu, np.nan)
            effect = mp / mu if mu > 0 else None
            delta, null = (region[0] - 1.0) * mu, 1.0  # the paper's smallest ratio as a difference
            text = (f"PER / uniform success = {fmt(effect, '.2f')}× (95 % CI {fmt_ci(*stats.ci(draws), '.2f')}) "
                    f"over {t['n']} paired trials ({100 * mp:.1f} % vs {100 * mu:.1f} %)")
        else:
            draws = stats.grand_mean(pv - uv, idx, mask)
            effect, delta, null = t["mean"], region[0], 0.0
            text = (f"PER − uniform = {100 * effect:+.1f} points (95 % CI "
                    f"{fmt_ci(*stats.ci(draws), '+.1%')}) over {t['n']} paired trials "
                    f"({100 * mp:.1f} % vs {100 * mu:.1f} %)")
        lo, hi = stats.ci(draws)
        power = stats.power_t(delta, se, t["n"] - 1) if t["n"] >= 2 else None
        verdict = stats.verdict(lo, hi, null=null, region=region, side=+1, power=power,
                                effect=effect)
        return _result("paired t-test over seeds (PER − uniform)", t["n"], effect, lo, hi, t["p"],
                       power, verdict, text)
    return check


def _spearman_cells(rows, env, col):
    """ρ(final success, col) over the configurations' means, and its 95 % CI from a two-stage
    bootstrap (configurations and seeds)."""
    need = ("final_success",) if col in (K_KEY, B_KEY) else ("final_success", col)
    lay = _Layout(_kind_rows(rows, env), need)
    if len(lay.keys) < 3:
        raise NotMeasured(f"ρ(SR, {col}) needs ≥ 3 configurations")
    x = (lay.cell_col(col).astype(float) if col in (K_KEY, B_KEY) else lay.means(col))
    sp = stats.spearman(lay.means("final_success"), x)
    if sp["rho"] is None:
        raise NotMeasured(f"ρ(SR, {col}) undefined (a constant)")
    idx, mask = lay.boot(cells_too=True)
    sr = stats.cell_means(lay.col("final_success"), idx, mask)
    if col in (K_KEY, B_KEY):
        xb = np.repeat(x, lay.sizes)[idx[..., 0]]  # constant within a cell
    else:
        xb = stats.cell_means(lay.col(col), idx, mask)
    lo, hi = stats.ci(stats.spearman_rows(sr, xb))
    return lay, sp, lo, hi


def _check_rho(target: float):
    def check(rows, env):
        _, sp, lo, hi = _spearman_cells(rows, env, "ker_converged")
        power = stats.power_spearman(target, sp["n"])
        verdict = stats.verdict(lo, hi, null=0.0, region=(target / 2, 1.0), side=+1, power=power,
                                effect=sp["rho"])
        text = (f"ρ = {sp['rho']:+.2f} (95 % CI {fmt_ci(lo, hi, '+.2f')}, p = {sp['p']:.2g}) over "
                f"{sp['n']} configurations; power at ρ = {target}: {fmt(power, '.2f')}")
        return _result("Spearman over configurations (PER, KER at the converged stage)", sp["n"],
                       sp["rho"], lo, hi, sp["p"], power, verdict, text)
    return check


def _check_rho_negligible(col: str, name: str):
    def check(rows, env):
        _, sp, lo, hi = _spearman_cells(rows, env, col)
        tost = stats.tost_spearman(sp["rho"], sp["n"], RHO_BOUND)
        power = stats.power_tost_spearman(sp["n"], RHO_BOUND)
        verdict = stats.verdict_tost(tost["p"], sp["p"], lo, hi, RHO_BOUND, power)
        text = (f"ρ(SR, {name}) = {sp['rho']:+.2f} (95 % CI {fmt_ci(lo, hi, '+.2f')}); TOST at "
                f"±{RHO_BOUND}: p = {fmt(tost['p'], '.2g')}, power {fmt(power, '.2f')} with n = "
                f"{sp['n']} configurations")
        return _result(f"TOST equivalence |ρ| < {RHO_BOUND} (Fisher z)", sp["n"], sp["rho"], lo, hi,
                       tost["p"], power, verdict, text)
    return check


def _check_b_moves_success(rows, env):
    lay = _Layout(_kind_rows(rows, env), ("final_success",))
    bs = sorted(set(lay.cell_col(B_KEY).tolist())) if lay.keys else []
    ks = sorted(set(lay.cell_col(K_KEY).tolist())) if lay.keys else []
    if len(bs) < 2 or len(ks) < 2:
        raise NotMeasured("needs ≥ 2 values of both b and K")
    X = _design(lay, [B_KEY, K_KEY])
    y = lay.col("final_success")
    fit = _fit(lay, X, y)
    if fit["df"] < 1:
        raise NotMeasured("too few trials for the regression")
    bb, bk = float(fit["beta"][1]), float(fit["beta"][2])
    cov = fit["cov"]
    sb, sk = (1 if bb >= 0 else -1), (1 if bk >= 0 else -1)
    d = abs(bb) - abs(bk)
    se_d = math.sqrt(max(0.0, cov[1, 1] + cov[2, 2] - 2 * sb * sk * cov[1, 2]))
    span_b = math.log2(bs[-1]) - math.log2(bs[0])
    e_b = abs(bb) * span_b  # the success change b makes over the swept range
    idx, mask = lay.boot(cells_too=False)
    B = stats.ols_within(X, y, idx, mask)
    d_draws = np.abs(B[:, 1]) - np.abs(B[:, 2])
    e_draws = np.abs(B[:, 1]) * span_b
    dlo, dhi = stats.ci(d_draws)
    elo, ehi = stats.ci(e_draws)
    # At the paper's smallest effect (b moves SR by 10 points over the range, K by nothing).
    p_d = stats.power_z(0.10 / span_b, _boot_se(d_draws))
    p_e = stats.power_z(0.10, _boot_se(e_draws))
    v_d = stats.verdict(dlo, dhi, null=0.0, region=(0.0, math.inf), side=+1, power=p_d,
                        effect=d)
    v_e = stats.verdict(elo, ehi, null=0.0, region=(0.10, 0.18), side=+1, power=p_e,
                        effect=e_b)
    # Both halves must hold to reproduce; either half contradicted (by its own test, at its own
    # power) contradicts the claim, and the power shown is then that half's.
    parts = {"b's effect": (v_e, p_e), "b beyond K": (v_d, p_d)}
    against = [name for name, (v, _p) in parts.items() if v == stats.CONTRADICTED]
    if against:
        verdict, power = stats.CONTRADICTED, parts[against[0]][1]
    else:
        verdict = stats.REPRODUCED if v_d == v_e == stats.REPRODUCED else stats.INCONCLUSIVE
        power = min(p_d, p_e) if p_d is not None and p_e is not None else None
    p = stats.t_p(d, se_d, fit["df"])
    text = (f"SR per doubling: b {100 * bb:+.2f} points, K {100 * bk:+.2f}; |b| − |K| = "
            f"{100 * d:+.2f} (95 % CI {fmt_ci(dlo, dhi, '+.2%')}, p = {fmt(p, '.2g')}, power "
            f"{fmt(p_d, '.2f')}); b {bs[0]}→{bs[-1]} moves SR by {100 * e_b:.1f} points (95 % CI "
            f"{fmt_ci(elo, ehi, '.1%')}; the paper: 10–18; power {fmt(p_e, '.2f')})")
    if against:
        text += f"; contradicted by {' and '.join(against)}"
    return _result("OLS SR ~ log2 b + log2 K, seeds as replicates; Wald test of |β_b| − |β_K|",
                   len(lay), d, dlo, dhi, p, power, verdict, text,
                   effect_b=e_b, effect_b_lo=elo, effect_b_hi=ehi)


def _check_energy_k(rows, env):
    lay = _Layout([r for r in _kind_rows(rows, env) if finite(r.get("energy_learn_kj"))
                   and r["energy_learn_kj"] > 0], ("energy_learn_kj",))
    ks = sorted(set(lay.cell_col(K_KEY).tolist())) if lay.keys else []
    if len(ks) < 2:
        raise NotMeasured("needs ≥ 2 values of K")
    axes = [K_KEY] + ([B_KEY] if len(set(lay.cell_col(B_KEY).tolist())) > 1 else [])
    span = math.log2(ks[-1]) - math.log2(ks[0])
    beta, se, df, slopes, lo, hi = _log_linear(lay, _design(lay, axes), "energy_learn_kj", span)
    sds = [np.std([r["energy_learn_kj"] for r in c], ddof=1) / np.mean([r["energy_learn_kj"] for r in c])
           for c in lay.cells if len(c) > 1]
    noise = float(np.sqrt(np.mean(np.square(sds)))) if sds else None  # relative, seed to seed
    floor = max(ENERGY_SESOI, 2 * noise) if noise is not None else ENERGY_SESOI
    effect = math.expm1(beta * span)
    # At the smallest effect the claim needs; with no seed noise at all the power is 1.
    power = stats.power_z(math.log1p(floor) / span, _boot_se(slopes)) if noise is not None else None
    verdict = stats.verdict(lo, hi, null=0.0, region=(floor, math.inf), side=+1, power=power,
                            effect=effect)
    text = (f"learning energy {100 * effect:+.1f} % over K {ks[0]}→{ks[-1]} (95 % CI "
            f"{fmt_ci(lo, hi, '+.1%')}; log-linear fit); seed noise "
            f"{fmt(None if noise is None else 100 * noise, '.1f')} % of the mean; the claim needs "
            f"≥ {100 * floor:.0f} %")
    return _result("OLS log energy ~ log2 K (+ log2 b), seeds as replicates", len(lay), effect,
                   lo, hi, stats.t_p(beta, se, df), power, verdict, text)


FINDINGS = [
    Finding("ucr_k", "UCR falls monotonically with K (b fixed)", _check_ucr_slope(K_KEY, B_KEY)),
    Finding("ucr_b", "UCR falls monotonically with b (K fixed)", _check_ucr_slope(B_KEY, K_KEY)),
    Finding("ucr_b_cut", "b 8→256 cuts UCR by > 60 %, K 8→64 by less", _check_b_cuts_ucr),
    Finding("per_chem", "PER beats uniform by 8–15 % success (PD-Chem)",
            _check_per_beats_uniform((0.08, 0.15), ratio=False)),
    Finding("per_fire", "PER beats uniform 2–5× in success (SD-Fire)",
            _check_per_beats_uniform((2.0, 5.0), ratio=True)),
    Finding("rho_chem", "ρ(SR, KER) ≈ 0.37 (PD-Chem)", _check_rho(0.37)),
    Finding("rho_fire", "ρ(SR, KER) ≈ 0.70 (SD-Fire)", _check_rho(0.70)),
    Finding("rho_k", "|ρ(SR, K)| < 0.05 (PD-Chem)", _check_rho_negligible(K_KEY, "K")),
    Finding("rho_ucr", "|ρ(SR, UCR)| < 0.05 (PD-Chem)", _check_rho_negligible("ucr_mean", "UCR")),
    Finding("b_success", "b moves success by 10–18 %, K by less", _check_b_moves_success),
    Finding("energy_k", "learning energy grows with K", _check_energy_k),
]
#: Findings the paper states for one world only.


WORLD_OF = {"per_chem": "pd_chem", "per_fire": "sd_fire", "rho_chem": "pd_chem",
            "rho_fire": "sd_fire", "rho_k": "pd_chem", "rho_ucr": "pd_chem"}


ALL_WORLDS = ("pd_chem", "sd_fire")


def findings(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """(tested, untested): each finding × world in the sweep × regime, with its test, n, effect,
    95 % CI, p, power and verdict; `untested` lists what the sweep lacks for the others. Findings
    about a world the sweep never ran are left out."""
    have = set(worlds(rows))
    keys = regime_keys(rows)
    tested, untested = [], []
    for regime, rs in regimes(rows, keys):
        for f in FINDINGS:
            for env in ([WORLD_OF[f.id]] if f.id in WORLD_OF else ALL_WORLDS):
                if env not in have:
                    continue
                base = {"id": f.id, "world": env, "regime": regime, "paper": f.paper,
                        "side": "success" if f.id in SUCCESS_SIDE else "other"}
                try:
                    tested.append(base | f.check(rs, env))
                except NotMeasured as why:
                    untested.append(base | {"reason": str(why)})
    return tested, untested


def spearman_table(rows: list[dict]) -> dict:
    """Per world: ρ(final success, ·) for KER at the converged stage, K and UCR, one point per
    (K, b) configuration of the PER trials (mean over seeds, as in the paper), with the 95 % CI of
    a bootstrap over configurations and seeds."""
    out = {}
    for env in worlds(rows):
        res = {}
        for name, col in (("KER", "ker_converged"), ("K", K_KEY), ("UCR", "ucr_mean")):
            try:
                _, sp, lo, hi = _spearman_cells(rows, env, col)
                res[name] = sp | {"lo": lo, "hi": hi}
            except NotMeasured:
                res[name] = {"rho": None, "p": None, "lo": None, "hi": None, "n": 0}
        out[env] = res
    return out
