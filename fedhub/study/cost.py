"""The sweep's cost model: CPU seconds of a trial from its config, fitted on measured trials.

Per world, a trial's CPU time is modelled as

    cpu_s = rounds · clusters · (a + c1 · K · L + c2 · K · L · b)

with L = protocol.local_steps: `a` is a cluster's fixed work per round (exploring B transitions,
the round's evaluation share, aggregation), `c1` a learner's per-step overhead, `c2` its
per-sample work. `fit` takes measured trials (each with its config and the CPU time the trial's
process used, `cpu_s` of result.json) and solves for (a, c1, c2) by non-negative least squares
on the per-round-per-cluster cost; `MODEL_FILE` stores the coefficients with how they were
measured (`ops/fit_cost.py` writes it). The model assumes the cost is linear in rounds and
clusters; a trial of 300 rounds is predicted from trials of fewer rounds on that assumption.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

MODEL_FILE = Path(__file__).with_name("cost_model.json")
FEATURES = ("per_round", "per_step", "per_sample")


def features(cfg) -> np.ndarray:
    """(1, K·L, K·L·b) of one cluster-round, and rounds·clusters the multiplier."""
    p = cfg.protocol
    kl = float(p.K) * float(p.local_steps)
    return np.array([1.0, kl, kl * float(p.b)])


def multiplier(cfg) -> float:
    return float(cfg.run.rounds) * float(cfg.topology.clusters)


def fit(samples: list[tuple[object, float]]) -> dict:
    """Per world: coefficients (FEATURES) from (config, measured CPU s) pairs, with the fit's
    R² and the largest relative error over the samples."""
    from scipy.optimize import nnls

    by_world: dict[str, list[tuple[object, float]]] = {}
    for cfg, cpu in samples:
        if cpu is not None and math.isfinite(cpu) and cpu > 0:
            by_world.setdefault(cfg.env.name, []).append((cfg, float(cpu)))
    out = {}
    for world, ss in sorted(by_world.items()):
        X = np.array([features(c) for c, _ in ss])
        y = np.array([cpu / multiplier(c) for c, cpu in ss])
        coef, _ = nnls(X, y)
        pred = X @ coef
        ss_res = float(((y - pred) ** 2).sum())
        ss_tot = float(((y - y.mean()) ** 2).sum())
        out[world] = {"coef": dict(zip(FEATURES, (float(c) for c in coef), strict=True)),
                      "r2": 1 - ss_res / ss_tot if ss_tot > 0 else None,
                      "max_rel_error": float(np.max(np.abs(pred - y) / y)), "trials": len(ss)}
    return out


def load_model(path: str | Path | None = None) -> dict:
    p = Path(path) if path is not None else MODEL_FILE
    return json.loads(p.read_text())


def predict(cfg, model: dict | None = None) -> float | None:
    """Predicted CPU seconds of a trial; None when the model has no coefficients for its world."""
    model = model if model is not None else load_model()
    w = (model.get("worlds") or {}).get(cfg.env.name)
    if not w:
        return None
    coef = np.array([w["coef"][f] for f in FEATURES])
    return float(multiplier(cfg) * (features(cfg) @ coef))


def predictions(trials, model: dict | None = None, *, strict: bool = True) -> list[tuple]:
    """(trial, world, predicted CPU s or None) of each trial, one config loaded per grid point
    (`Trial.point`: the seeds of a point cost the same). With `strict` off, a trial whose config
    cannot be loaded or predicted gets (trial, None, None) instead of raising."""
    from fedhub.study.spec import trial_config

    model = model if model is not None else load_model()
    memo: dict[tuple, tuple] = {}
    out = []
    for t in trials:
        got = memo.get(t.point)
        if got is None:
            try:
                cfg = trial_config(t.base, t.overrides)
                got = (cfg.env.name, predict(cfg, model))
            except Exception:  # noqa: BLE001 - reported by the caller in strict mode
                if strict:
                    raise
                got = (None, None)
            memo[t.point] = got
        out.append((t, *got))
    return out


def estimate(spec, model: dict | None = None) -> dict:
    """What a sweep costs by the model: trials, CPU core-hours, the longest trial, per world."""
    model = model if model is not None else load_model()
    per = predictions(spec.trials(), model)
    known = [(t, w, s) for t, w, s in per if s is not None]
    worlds: dict[str, dict] = {}
    for _, w, s in known:
        d = worlds.setdefault(w, {"trials": 0, "core_hours": 0.0})
        d["trials"] += 1
        d["core_hours"] += s / 3600
    longest = max(known, key=lambda x: x[2]) if known else None
    return {"trials": len(per), "modelled": len(known),
            "unmodelled": sorted({w for _, w, s in per if s is None}),
            "core_hours": sum(s for *_, s in known) / 3600, "worlds": worlds,
            "longest": None if longest is None else {"trial": longest[0].id,
                                                    "cpu_s": longest[2]},
            "measured": model.get("measured")}
