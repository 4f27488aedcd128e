"""The statistics behind `fedhub report`'s verdicts: pure functions of numbers, no I/O.

A sweep's data reach here as *cells* (one configuration: world, K, b, replay kind, ...) each
holding its *replicates* (one value or record per seed). The pieces:

- `boot_index` and friends: bootstrap replicates resampling seeds within each cell and
  (optionally) the cells themselves (a two-stage bootstrap: the grid is a sample of
  configurations too), vectorised; `ci` the percentile interval;
- `paired_t`, `ols`, `spearman`: the tests and their p-values (two-sided);
- `power_t`, `power_spearman`, `power_tost_spearman`: the probability that the finding's test
  rejects its null at `ALPHA` if the effect were the paper's (noncentral t analytically,
  Spearman by simulation), with the noise measured in the sweep;
- `tost_spearman`: the two one-sided tests for |ρ| < bound (Fisher z of Spearman ρ with the
  Fieller–Hartley–Pearson variance 1.06 / (n − 3));
- `verdict`: the one decision rule (below).

The decision rule. A claim has a *null boundary* (the value the CI must exclude, on the claim's
side, for the data to support it: 0 for "PER beats uniform", 0.6 for "cuts UCR by more than 60 %")
and a *claimed region* [lo, hi] (the paper's magnitude: 8–15 points, 2–5×, ρ ≥ half the paper's
ρ, ...). `contradicted`: the 95 % CI lies entirely on the wrong side of the null boundary (the
opposite effect, shown whatever the power); else, when the power is below `MIN_POWER`,
`inconclusive`; else `reproduced` when the CI lies beyond the null boundary on the claim's side
and the estimate lies in the claimed region, `contradicted` when the CI misses the claimed region
entirely, and `inconclusive` otherwise (the CI spans the boundary, or the estimate is outside
the region while the CI still reaches it).

Power. For a t-test (paired differences) the noncentral t at the paper's effect with the
measured standard deviation; for Spearman ρ a simulation at the paper's ρ with the sweep's number
of configurations; for TOST the analytic power at ρ = 0; for a regression slope or a bootstrap
statistic a one-sided z-test at the paper's effect with the statistic's bootstrap standard error
over seeds (so a lack of fit of the regression, which is not noise, does not count as noise).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence

import numpy as np

REPRODUCED, CONTRADICTED, INCONCLUSIVE = "reproduced", "contradicted", "inconclusive"
VERDICTS = (REPRODUCED, CONTRADICTED, INCONCLUSIVE)
ALPHA = 0.05
MIN_POWER = 0.8
N_BOOT = 1000
N_SIM = 2000


def _finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


# ---- the bootstrap --------------------------------------------------------------------------
#
# Vectorised: the trials are laid out cell after cell (`sizes[c]` seeds in cell c), and one call
# draws every bootstrap replicate as an index array idx [n_boot, cells, max seeds] into that
# layout with a mask of the slots in use. A statistic is then a few array operations over idx.


def boot_index(sizes: Sequence[int], *, cells_too: bool, n_boot: int = N_BOOT,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(idx, mask): `n_boot` bootstrap replicates of trials laid out cell after cell. Within each cell
    the seeds are drawn with replacement; with `cells_too` the cells are drawn first (a
    two-stage bootstrap: the grid is a sample of configurations too). mask[b, c, j] says whether
    slot j of cell c is used (a cell has its own number of seeds)."""
    sizes = np.asarray(sizes, int)
    if sizes.size == 0 or (sizes < 1).any():
        raise ValueError("every cell needs at least one replicate")
    rng = np.random.default_rng(seed)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    c, nmax = sizes.size, int(sizes.max())
    chosen = (rng.integers(0, c, (n_boot, c)) if cells_too
              else np.broadcast_to(np.arange(c), (n_boot, c)))
    n_sel = sizes[chosen]
    r = np.floor(rng.random((n_boot, c, nmax)) * n_sel[..., None]).astype(int)
    return offsets[chosen][..., None] + r, np.arange(nmax)[None, None, :] < n_sel[..., None]


def cell_means(x: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[n_boot, cells]: each replicate's mean of `x` (trial values) per (drawn) cell."""
    return (x[idx] * mask).sum(-1) / mask.sum(-1)


def grand_mean(x: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[n_boot]: each replicate's mean of `x` over all its drawn trials."""
    return (x[idx] * mask).sum((1, 2)) / mask.sum((1, 2))


def ci(draws: np.ndarray, level: float = 0.95) -> tuple[float | None, float | None]:
    """The percentile interval of the finite draws (None, None when fewer than 20 are)."""
    d = np.asarray(draws, float)
    d = d[np.isfinite(d)]
    if d.size < 20:
        return None, None
    q = 100 * (1 - level) / 2
    return float(np.percentile(d, q)), float(np.percentile(d, 100 - q))


def spearman_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Spearman ρ of a[i] against b[i] for every row i (nan where a row is constant)."""
    from scipy import stats

    ra = stats.rankdata(a, axis=1)
    rb = stats.rankdata(b, axis=1)
    ra -= ra.mean(1, keepdims=True)
    rb -= rb.mean(1, keepdims=True)
    den = np.sqrt((ra * ra).sum(1) * (rb * rb).sum(1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, (ra * rb).sum(1) / den, np.nan)


def ols_within(X_cells: np.ndarray, y: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[n_boot, k]: least-squares coefficients of every replicate of a within-cell bootstrap
    (`cells_too=False`), where every trial of cell c has the design row X_cells[c]: the design
    is the same in every replicate, only y is redrawn, so one matrix product fits them all."""
    w = mask[0].astype(float)  # [cells, max seeds], the same in every replicate
    Xs = np.repeat(X_cells[:, None, :], w.shape[1], axis=1).reshape(-1, X_cells.shape[1])
    wf = w.reshape(-1)
    A = np.linalg.pinv(Xs.T @ (Xs * wf[:, None])) @ (Xs * wf[:, None]).T  # [k, slots]
    Y = (y[idx] * mask).reshape(idx.shape[0], -1)
    return Y @ A.T


# ---- tests ----------------------------------------------------------------------------------


def paired_t(d: Sequence[float]) -> dict:
    """Two-sided one-sample t-test of mean(d) = 0: {"mean", "sd", "n", "t", "p"}."""
    from scipy import stats

    d = np.asarray([x for x in d if _finite(x)], float)
    n = d.size
    if n < 2:
        return {"mean": float(d.mean()) if n else None, "sd": None, "n": n, "t": None, "p": None}
    sd = float(d.std(ddof=1))
    mean = float(d.mean())
    if sd == 0:
        return {"mean": mean, "sd": 0.0, "n": n, "t": None, "p": 0.0 if mean != 0 else 1.0}
    t = mean / (sd / math.sqrt(n))
    return {"mean": mean, "sd": sd, "n": n, "t": t, "p": float(2 * stats.t.sf(abs(t), n - 1))}


def power_t(delta: float, se: float | None, df: int, alpha: float = ALPHA) -> float | None:
    """Power of a two-sided t-test at level `alpha` when the true effect is `delta` and the
    estimate's standard error is `se` (noncentral t with ncp = delta / se, `df` degrees)."""
    from scipy import stats

    if se is None or df < 1 or not math.isfinite(se):
        return None
    if se == 0:
        return 1.0 if delta != 0 else alpha
    crit = stats.t.ppf(1 - alpha / 2, df)
    ncp = abs(delta) / se
    pw = float(stats.nct.sf(crit, df, ncp) + stats.nct.cdf(-crit, df, ncp))
    if not math.isfinite(pw):  # far outside scipy's noncentral t range: the normal limit
        pw = float(stats.norm.sf(crit - ncp) + stats.norm.cdf(-crit - ncp))
    return pw


def power_z(delta: float, se: float | None, alpha: float = ALPHA) -> float | None:
    """Power of a one-sided z-test (normal approximation) of an effect `delta` beyond its null,
    with standard error `se` (e.g. from the bootstrap)."""
    from scipy import stats

    if se is None or not math.isfinite(se):
        return None
    if se == 0:
        return 1.0 if delta > 0 else alpha
    return float(stats.norm.sf(stats.norm.ppf(1 - alpha) - delta / se))


def ols(X: np.ndarray, y: np.ndarray) -> dict:
    """Least squares y = X β + ε: {"beta", "cov", "df", "sigma"} (cov = σ² (XᵀX)⁻¹)."""
    X, y = np.asarray(X, float), np.asarray(y, float)
    n, k = X.shape
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ beta
    df = n - np.linalg.matrix_rank(X)
    sigma2 = float(resid @ resid / df) if df > 0 else float("nan")
    cov = sigma2 * np.linalg.pinv(X.T @ X)
    return {"beta": beta, "cov": cov, "df": int(df), "sigma": math.sqrt(sigma2) if df > 0 else None}


def t_p(est: float, se: float | None, df: int) -> float | None:
    """Two-sided p of a t statistic est / se on `df` degrees."""
    from scipy import stats

    if se is None or df < 1 or not math.isfinite(se):
        return None
    if se == 0:
        return 0.0 if est != 0 else 1.0
    return float(2 * stats.t.sf(abs(est / se), df))


#: Up to this many points the Spearman p-value is exact (every permutation of the ranks); the
#: t approximation scipy uses is far off there (n = 3 with ρ = ±1 gives p = 0, the exact p is 1/3).
EXACT_SPEARMAN_MAX = 9


def _rank_rho(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pearson r of rank rows: a (n,) against each row of b (m, n)."""
    a = a - a.mean()
    b = b - b.mean(axis=-1, keepdims=True)
    return (b @ a) / np.sqrt((a @ a) * (b * b).sum(axis=-1))


@functools.lru_cache(maxsize=16)
def _permutations(n: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64)


def _exact_spearman_p(rx: np.ndarray, ry: np.ndarray, rho: float) -> float:
    """Two-sided exact p: the share of the n! pairings of the ranks whose |ρ| reaches |rho|."""
    null = _rank_rho(rx, ry[_permutations(rx.size)])
    return float(np.mean(np.abs(null) >= abs(rho) - 1e-12))


def spearman(x: Sequence[float], y: Sequence[float]) -> dict:
    """Spearman ρ and its two-sided p: exact by permutation up to EXACT_SPEARMAN_MAX points
    (ties kept as average ranks), scipy's t approximation above; {"rho": None, ...} if undefined
    (n < 3, a constant)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"rho": None, "p": None, "n": int(x.size)}
    r = stats.spearmanr(x, y)
    rho = float(r.statistic)
    if x.size <= EXACT_SPEARMAN_MAX:
        p = _exact_spearman_p(stats.rankdata(x), stats.rankdata(y), rho)
    else:
        p = float(r.pvalue)
    return {"rho": rho, "p": p, "n": int(x.size)}


def power_spearman(rho: float, n: int, alpha: float = ALPHA, sims: int = N_SIM,
                   seed: int = 0) -> float | None:
    """Power of the two-sided Spearman test of `spearman` at level `alpha` with `n` points when
    the population Spearman correlation is `rho`: simulated on bivariate normals with Pearson
    r = 2 sin(π ρ / 6); each simulated ρ's p as `spearman` computes it (exact for small n)."""
    from scipy import stats

    if n < 3:
        return None
    r = 2 * math.sin(math.pi * rho / 6)
    rng = np.random.default_rng(seed)
    z1 = rng.standard_normal((sims, n))
    z2 = r * z1 + math.sqrt(max(0.0, 1 - r * r)) * rng.standard_normal((sims, n))
    a = stats.rankdata(z1, axis=1)
    b = stats.rankdata(z2, axis=1)
    a -= a.mean(1, keepdims=True)
    b -= b.mean(1, keepdims=True)
    rs = (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1))
    if n <= EXACT_SPEARMAN_MAX:  # no ties in continuous draws: one null distribution serves all
        base = np.arange(n, dtype=float)
        null = np.sort(np.abs(_rank_rho(base, base[_permutations(n)])))
        p = 1.0 - np.searchsorted(null, np.abs(rs) - 1e-12, side="left") / null.size
    else:  # scipy's t with n − 2 degrees
        with np.errstate(divide="ignore", invalid="ignore"):
            t = rs * np.sqrt((n - 2) / np.clip(1 - rs * rs, 1e-300, None))
        p = 2 * stats.t.sf(np.abs(t), n - 2)
    return float(np.mean(p < alpha))


def _fisher_se(n: int) -> float:
    return math.sqrt(1.06 / (n - 3))


def tost_spearman(rho: float, n: int, bound: float, alpha: float = ALPHA) -> dict:
    """Two one-sided tests of H0: |ρ| ≥ bound against H1: |ρ| < bound (Fisher z): {"p", "lo",
    "hi"} with (lo, hi) the 1 − 2α CI of ρ; p < α means equivalence shown. Needs n > 3."""
    from scipy import stats

    if n <= 3 or rho is None:
        return {"p": None, "lo": None, "hi": None}
    z = math.atanh(max(-0.999999, min(0.999999, rho)))
    se = _fisher_se(n)
    zb = math.atanh(bound)
    p_lower = stats.norm.sf((z + zb) / se)   # H0: ρ ≤ −bound
    p_upper = stats.norm.cdf((z - zb) / se)  # H0: ρ ≥ +bound
    q = stats.norm.ppf(1 - alpha)
    return {"p": float(max(p_lower, p_upper)), "lo": math.tanh(z - q * se),
            "hi": math.tanh(z + q * se)}


def power_tost_spearman(n: int, bound: float, alpha: float = ALPHA) -> float | None:
    """Power of `tost_spearman` when the true ρ is 0: P(both one-sided tests reject)."""
    from scipy import stats

    if n <= 3:
        return None
    k = math.atanh(bound) / _fisher_se(n) - stats.norm.ppf(1 - alpha)
    return float(max(0.0, 2 * stats.norm.cdf(k) - 1))


# ---- the decision ---------------------------------------------------------------------------


def verdict(lo: float | None, hi: float | None, *, null: float, region: tuple[float, float],
            side: int, power: float | None, effect: float | None = None,
            min_power: float = MIN_POWER) -> str:
    """The verdict of a claim from its 95 % CI [lo, hi] and point estimate `effect` (default:
    the CI's midpoint) (module docstring): `side` = +1 when the claim says the effect exceeds
    `null`, −1 when it says the effect is below it."""
    if lo is None or hi is None:
        return INCONCLUSIVE
    if (hi < null if side > 0 else lo > null):
        return CONTRADICTED  # the opposite direction, significantly: whatever the power
    if power is None or power < min_power:
        return INCONCLUSIVE
    beyond = lo > null if side > 0 else hi < null
    overlaps = hi >= region[0] and lo <= region[1]
    effect = (lo + hi) / 2 if effect is None else effect
    if beyond and region[0] <= effect <= region[1]:
        return REPRODUCED
    if not overlaps:
        return CONTRADICTED
    return INCONCLUSIVE


def verdict_tost(p_tost: float | None, p_diff: float | None, lo: float | None, hi: float | None,
                 bound: float, power: float | None, alpha: float = ALPHA,
                 min_power: float = MIN_POWER) -> str:
    """|ρ| < bound: `reproduced` when TOST shows equivalence (p_tost < α) with power ≥ min_power;
    `contradicted` when ρ differs from 0 (p_diff < α) and its CI lies outside (−bound, bound);
    else `inconclusive`."""
    if p_tost is not None and p_tost < alpha and power is not None and power >= min_power:
        return REPRODUCED
    if (p_diff is not None and p_diff < alpha and lo is not None and hi is not None
            and (lo >= bound or hi <= -bound)):
        return CONTRADICTED
    return INCONCLUSIVE
