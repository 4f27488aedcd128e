"""`fedhub advise`: the Pareto front of success against learning energy (and UCR) over (K, b).

A configuration is on the front when no other has at least its success for at most its energy
(one strictly better). The recommendation: with `target`, the cheapest front point that reaches
it; with `energy_budget`, the most successful front point within it; with both, the cheapest
that meets the target within the budget; with neither, the knee (largest success per kJ above
the front's cheapest point is not meaningful at zero, so: the highest success).
"""

from __future__ import annotations

import math
from pathlib import Path

from fedhub.study.figures import pyplot as _plt
from fedhub.study.table import (
    B_KEY,
    K_KEY,
    config_key_names,
    configurations,
    load_rows,
)
from fedhub.study.table import finite as _finite


def pareto_front(points: list[dict], x: str = "energy_learn_kj", y: str = "final_success",
                 minimize_x: bool = True) -> list[dict]:
    """Points not dominated in (x low, y high) (x high when not `minimize_x`), sorted by x."""
    pts = [p for p in points if _finite(p.get(x)) and _finite(p.get(y))]
    sx = 1.0 if minimize_x else -1.0
    front = []
    for p in pts:
        dominated = any(sx * q[x] <= sx * p[x] and q[y] >= p[y]
                        and (sx * q[x] < sx * p[x] or q[y] > p[y]) for q in pts)
        if not dominated:
            front.append(p)
    return sorted(front, key=lambda p: sx * p[x])


def joules(kj: float, up: bool = False) -> str:
    """Energy in kJ shown in joules (the unit of `--energy-budget`) to 3 significant figures, so
    a budget can be read off the table: 0.0289 kJ is 28.9, 25 kJ is 25,000, 1.2 mJ is 0.00120.
    `up`: rounded up instead, the smallest such budget that the energy fits."""
    j = 1e3 * kj
    if not _finite(j) or j == 0:
        return f"{j:g}"
    digits = 2 - math.floor(math.log10(abs(j)))  # decimals that leave 3 significant figures
    if up:  # (rounded first to 6 places: 28.900000000000002 J still fits 28.9)
        j = math.ceil(round(j * 10.0 ** digits, 6)) / 10.0 ** digits
    return f"{round(j, digits):,.{max(digits, 0)}f}"


#: A budget the energy exceeds by less than this share still fits it (floating-point noise:
#: 0.0289 kJ is 28.900000000000002 J, and a budget of 28.9 read off the table must take it).
BUDGET_SLACK = 1e-9


def as_given(x: float) -> str:
    """A number a person typed, shown as typed (0.05 stays 0.05; 25000 is 25,000)."""
    return f"{int(x):,}" if float(x).is_integer() and abs(x) < 1e15 else repr(float(x))


def recommend(front: list[dict], energy_budget: float | None = None,
              target: float | None = None) -> tuple[dict | None, str]:
    """The recommended front point and why."""
    cand = list(front)
    if energy_budget is not None:
        cand = [p for p in cand
                if p["energy_learn_kj"] * 1e3 <= energy_budget * (1 + BUDGET_SLACK)]
        if not cand:
            least = min((p["energy_learn_kj"] for p in front), default=None)
            return None, (f"no configuration fits the energy budget of {as_given(energy_budget)} J"
                          + (f"; the cheapest needs a budget of {joules(least, up=True)} J"
                             if least is not None else ""))
    if target is not None:
        hit = [p for p in cand if p["final_success"] >= target]
        if not hit:
            best = max(cand, key=lambda p: p["final_success"])
            return best, (f"no configuration reaches {100 * target:.0f} %; the best within the "
                          f"budget is shown")
        return min(hit, key=lambda p: p["energy_learn_kj"]), (
            f"the cheapest configuration reaching {100 * target:.0f} %")
    if not cand:
        return None, "no configuration with success and energy"
    return max(cand, key=lambda p: p["final_success"]), (
        "the most successful configuration" + (" within the budget" if energy_budget else ""))


def advise(sweep_dir: str | Path, energy_budget: float | None = None, target: float | None = None,
           out: str | Path | None = None) -> dict:
    rows = load_rows(sweep_dir)
    points = configurations(rows)
    keys = config_key_names(rows)
    result = {"keys": keys, "worlds": {}}
    for env in sorted({p["env"] for p in points}):
        pts = [p for p in points if p["env"] == env]
        front = pareto_front(pts)
        front_ucr = pareto_front(pts, x="ucr_mean", minimize_x=False)
        rec, why = recommend(front, energy_budget, target)
        result["worlds"][env] = {"front": front, "front_ucr": front_ucr, "recommended": rec,
                                 "why": why, "points": pts}
    if out is not None:
        result["figure"] = str(_figure(result, Path(out)))
    return result


def _figure(result: dict, out: Path) -> Path:
    plt = _plt()
    envs = list(result["worlds"])
    fig, axes = plt.subplots(2, max(1, len(envs)), figsize=(5 * max(1, len(envs)), 7.5), squeeze=False)
    for j, env in enumerate(envs):
        w = result["worlds"][env]
        for row, (xcol, front, xl) in enumerate((("energy_learn_kj", w["front"], "learning energy, kJ"),
                                                 ("ucr_mean", w["front_ucr"], "UCR"))):
            ax = axes[row][j]
            pts = [p for p in w["points"] if _finite(p.get(xcol)) and _finite(p.get("final_success"))]
            ax.scatter([p[xcol] for p in pts], [100 * p["final_success"] for p in pts], c="grey",
                       s=14, label="configurations")
            ax.plot([p[xcol] for p in front], [100 * p["final_success"] for p in front], "o-",
                    color="C3", label="Pareto front")
            for p in front:
                ax.annotate(f"K{p.get(K_KEY)} b{p.get(B_KEY)}", (p[xcol], 100 * p["final_success"]),
                            fontsize=6)
            rec = w["recommended"]
            if rec is not None and row == 0:
                ax.scatter([rec[xcol]], [100 * rec["final_success"]], marker="*", s=160, c="gold",
                           edgecolors="black", zorder=5, label="recommended")
            ax.set_xlabel(xl)
            ax.set_ylabel("final success %")
            ax.set_title(f"{env}", fontsize=9)
            ax.legend(fontsize=7)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pareto.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(result: dict) -> str:
    keys = [k for k in result["keys"] if k != "env"]
    lines = []
    for env, w in result["worlds"].items():
        lines.append(f"{env}: Pareto front of final success against learning energy")
        lines.append("  " + "  ".join(f"{k:>14}" for k in keys)
                     + "  success %   energy J   UCR")
        for p in w["front"]:
            mark = " *" if p is w["recommended"] else ""
            ucr = p.get("ucr_mean")
            lines.append("  " + "  ".join(f"{str(p.get(k)):>14}" for k in keys)
                         + f"  {100 * p['final_success']:9.1f}  {joules(p['energy_learn_kj']):>9}  "
                         + (f"{ucr:5.3f}" if _finite(ucr) else "    –") + mark)
        rec = w["recommended"]
        if rec is None:
            lines.append(f"  recommended: none ({w['why']})")
        else:
            desc = ", ".join(f"{k}={rec.get(k)}" for k in keys)
            lines.append(f"  recommended: {desc} ({w['why']}): {100 * rec['final_success']:.1f} % "
                         f"for {joules(rec['energy_learn_kj'])} J")
    return "\n".join(lines)


__all__ = ["advise", "as_given", "joules", "pareto_front", "recommend", "table", "math"]
