"""A sweep's results as the report reads them: trial rows, configurations (means over seeds),
worlds and regimes, and the small formatting helpers the report and `advise` share."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from fedhub.study.results import DESIGN, design

K_KEY, B_KEY, KIND_KEY = DESIGN


def unusable(sweep_dir: str | Path) -> tuple[int, str] | None:
    """Why `fedhub report`/`advise` cannot read this sweep dir, as (exit code, message), or None:
    no `results.jsonl` (2: not a sweep dir), or no finished trial in it (1: nothing to test)."""
    path = Path(sweep_dir) / "results.jsonl"
    if not path.is_file():
        return 2, f"{sweep_dir} has no results.jsonl (run `fedhub sweep` first)"
    status: dict[str, int] = {}
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line) if line.strip() else None
        except ValueError:
            row = {"status": "unreadable"}
        if isinstance(row, dict):
            s = str(row.get("status", "ok"))
            status[s] = status.get(s, 0) + 1
    if status.get("ok"):
        return None
    seen = ", ".join(f"{n} {s}" for s, n in sorted(status.items())) or "no trials"
    return 1, (f"{sweep_dir}: no finished trial to read ({seen} in {path.name}); a failed "
               f"trial's error is in trials/<id>/result.json, and `fedhub sweep SPEC --out "
               f"{sweep_dir}` runs again every trial that did not finish")


def load_rows(sweep_dir: str | Path) -> list[dict]:
    """The finished trials' rows of `results.jsonl`. A table written before every row carried
    the DESIGN columns (K, b and replay kind when the grid did not vary them) gets them from each
    trial's own config, so its findings are tested at the K and b it ran."""
    rows = []
    for line in (Path(sweep_dir) / "results.jsonl").read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    rows = [r for r in rows if r.get("status", "ok") == "ok"]
    for r in rows:
        if any(r.get(k) is None for k in DESIGN):
            for k, v in _trial_design(Path(sweep_dir), r.get("trial")).items():
                if r.get(k) is None:
                    r[k] = v
    return rows


def _trial_design(sweep_dir: Path, trial: str | None) -> dict:
    """DESIGN of one trial from its run dir's config; empty when it has none or this version
    cannot read it (the findings that need it then say so instead of the report failing)."""
    from fedhub.config import ConfigError
    from fedhub.journal import rundir

    rd = rundir.RunDir(sweep_dir / "trials" / str(trial))
    if not trial or not rd.config_path.is_file():
        return {}
    try:
        return design(rd.config())
    except ConfigError:
        return {}


def finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def config_key_names(rows: list[dict]) -> list[str]:
    """The columns that name a configuration: env plus every grid column (a dotted config key;
    `base` is left out, the world names it). Any other column is a value, so a results table
    with columns this version does not know still groups by configuration."""
    names = []
    for r in rows:
        for k in r:
            if "." in k and k not in names:
                names.append(k)
    return ["env", *names]


POINT_COLS = ("final_success", "best_success", "ucr_mean", "ker", "ktc", "ker_converged",
              "ktc_converged",
              "energy_learn_kj", "energy_fly_kj", "wall_s", "random_success", "heuristic_success",
              "reference_success")


def configurations(rows: list[dict]) -> list[dict]:
    """One point per configuration: the mean of each numeric column over its seeds, and in
    `sd` / `se` (dicts by column) their standard deviation and standard error (None for one
    seed)."""
    keys = config_key_names(rows)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        point = dict(zip(keys, key, strict=True)) | {"n_seeds": len(rs), "sd": {}, "se": {}}
        for col in POINT_COLS:
            vals = [r[col] for r in rs if finite(r.get(col))]
            point[col] = float(np.mean(vals)) if vals else None
            sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
            point["sd"][col] = sd
            point["se"][col] = sd / math.sqrt(len(vals)) if sd is not None else None
        names = sorted({r.get("reference_policy") for r in rs if r.get("reference_policy")})
        point["reference_policy"] = ", ".join(names) or None
        out.append(point)
    return out


def select(points: list[dict], **where) -> list[dict]:
    return [p for p in points if all(p.get(k) == v for k, v in where.items())]


def worlds(points: list[dict]) -> list[str]:
    return sorted({p["env"] for p in points})


VALUE_COLS = {"n_seeds", "sd", "se", "reference_policy", *POINT_COLS}


def grid_means(pts: list[dict], axis: str, col: str) -> dict:
    """Mean of `col` for each value of `axis` over the points."""
    vals: dict = {}
    for p in pts:
        if finite(p.get(col)) and p.get(axis) is not None:
            vals.setdefault(p[axis], []).append(p[col])
    return {k: float(np.mean(v)) for k, v in sorted(vals.items())}


def lines(pts: list[dict], axis: str) -> list[list[dict]]:
    """The points grouped by every configuration column except `axis` (one line per group)."""
    groups: dict = {}
    for p in pts:
        key = tuple(sorted((k, str(v)) for k, v in p.items() if k not in VALUE_COLS and k != axis))
        groups.setdefault(key, []).append(p)
    return list(groups.values())


def monotone_frac(pts: list[dict], axis: str, other: str, col: str) -> tuple[float, int]:
    """Fraction of consecutive steps along `axis` (all else fixed) where `col` does not rise."""
    steps = down = 0
    for group in lines(pts, axis):
        line = sorted((p[axis], p[col]) for p in group if finite(p.get(col)))
        for (_, a), (_, b) in zip(line, line[1:], strict=False):
            steps += 1
            down += b <= a + 1e-9
    return (down / steps if steps else float("nan")), steps


def regime_keys(rows: list[dict]) -> list[str]:
    """The configuration columns other than world, K, b and replay kind (e.g. replay.capacity):
    each finding is tested within one regime."""
    return [k for k in config_key_names(rows) if k not in ("env", K_KEY, B_KEY, KIND_KEY)]


def regimes(items: list[dict], keys: list[str] | None = None) -> list[tuple[str, list[dict]]]:
    """`items` (trial rows or configuration points) split by regime."""
    keys = keys if keys is not None else [k for k in (config_key_names(items) if items else [])
                                          if k not in ("env", K_KEY, B_KEY, KIND_KEY)]
    groups: dict[str, list[dict]] = {}
    for p in items:
        groups.setdefault(regime_label(p, keys), []).append(p)
    return sorted(groups.items(), key=lambda kv: kv[0])


def regime_label(row: dict, keys: list[str]) -> str:
    """The regime label of one row (as `regimes` names it)."""
    return ", ".join(f"{k}={row.get(k)}" for k in keys) or "all"


def fmt_ci(lo, hi, fmt: str) -> str:
    if lo is None or hi is None:
        return "–"
    return f"[{format(lo, fmt)}, {format(hi, fmt)}]"


def fmt(x, fmt: str) -> str:
    return "–" if x is None or not finite(x) else format(x, fmt)
