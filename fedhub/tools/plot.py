"""PNG figures of one run from its metrics rows (the same data the live monitor shows).

`plot_run(run_dir, out_dir)` writes four figures and returns their paths (`plot_runs(run_dirs,
out_dir)` the same over several runs, e.g. seeds: mean lines with ± std bands):
- `success.png`: test success rate vs round, with the reference controllers as lines (random,
  the hazard-blind heuristic, the world's stronger hand-written controller);
- `ucr.png`: UCR (eq. 5, |∪_k M_k| / (K b)) per cluster and their mean vs round;
- `energy_split.png`: energy per round, stacked by term (fly/train/comm/agg), summed over clusters;
- `energy_cumulative.png`: cumulative energy per term (stacked) and the total.
Rounds on the x axes count from 1 (the files count from 0). Post hoc and headless (matplotlib's
Agg backend); never imported by the training path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedhub.journal import rundir

ENERGY_TERMS = rundir.ENERGY_TERMS
TERM_COLORS = {"fly": "tab:cyan", "train": "tab:purple", "comm": "tab:orange", "agg": "tab:blue"}
FIGURES = ("success.png", "ucr.png", "energy_split.png", "energy_cumulative.png")
#: The sharpest figures drawn: the widest (11 x 4 inches) is then 13,200 x 4,800 pixels, about
#: 250 MB while drawn; print quality is 300 dpi, and matplotlib's own limit lies far beyond
#: what memory holds (dpi 100,000 would need terabytes).
MAX_DPI = 1200


class PlotError(Exception):
    """The run dir cannot be plotted (missing or empty metrics); the message says why."""


@dataclass
class RunData:
    """The metrics rows of one run, de-duplicated by (round, cluster) (a resumed run repeats rows)."""

    clusters: dict[Any, dict[int, dict[str, Any]]] = field(default_factory=dict)  # c -> round -> row
    globals: dict[int, dict[str, Any]] = field(default_factory=dict)  # round -> row

    @property
    def rounds(self) -> list[int]:
        rs = set(self.globals)
        for rows in self.clusters.values():
            rs |= set(rows)
        return sorted(rs)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def load_run(run_dir: str | os.PathLike[str]) -> RunData:
    """Read the run's metrics rows; raise PlotError if there is nothing to plot."""
    rd = rundir.RunDir(run_dir)
    if not rd.path.is_dir():
        raise PlotError(f"no such run dir: {run_dir}")
    if not rd.metrics_path.is_file():
        raise PlotError(f"{rd.metrics_path} does not exist: the run has not written any metrics yet")
    data = RunData()
    for row in rd.rows():  # a partial last line of a running job is skipped
        if not _is_num(row.get("round")):
            continue
        rnd = int(row["round"])
        if row.get("kind") == rundir.GlobalRow.KIND:
            data.globals[rnd] = row
        elif row.get("kind") == rundir.ClusterRow.KIND:
            data.clusters.setdefault(row.get("cluster"), {})[rnd] = row
    if not data.globals and not data.clusters:
        raise PlotError(f"{rd.metrics_path} has no metrics rows (kind 'global' or 'cluster')")
    return data


def _env_section(run_dir: str | os.PathLike[str]) -> dict | None:
    from fedhub.configs import load_yaml

    try:
        env = (load_yaml(rundir.RunDir(run_dir).config_path.read_text()) or {}).get("env") or {}
    except Exception:  # unreadable or not YAML: the world is unknown
        return None
    return env if isinstance(env, dict) and isinstance(env.get("name", ""), str) else None


def world_of(run_dir: str | os.PathLike[str]) -> str | None:
    """The world the run flew, as its config.yaml says: a built-in's name, or a third-party
    world's name with its parameters (`gymnasium:make(id='CartPole-v1')`); None if unreadable."""
    from fedhub import envs

    env = _env_section(run_dir)
    if env is None:
        return None
    name = env.get("name", "pd_chem")
    if envs.is_builtin(name):
        return name
    params = env.get("params") or {}
    return f"{name}({', '.join(f'{k}={v!r}' for k, v in sorted(params.items()))})"


def builtin_world(run_dir: str | os.PathLike[str]) -> bool:
    """Whether the run flew a built-in world (which `fedhub render` draws)."""
    from fedhub import envs

    env = _env_section(run_dir)
    return env is not None and envs.is_builtin(env.get("name", "pd_chem"))


def _energy_terms(e: Any) -> dict[str, float]:
    e = e if isinstance(e, dict) else {}
    return {k: float(e[k]) if _is_num(e.get(k)) else 0.0 for k in ENERGY_TERMS}


def energy_per_round(data: RunData) -> tuple[list[int], dict[str, list[float]]]:
    """Energy of each round per term, summed over the clusters (J)."""
    rounds = sorted({r for rows in data.clusters.values() for r in rows})
    per = {k: [0.0] * len(rounds) for k in ENERGY_TERMS}
    pos = {r: i for i, r in enumerate(rounds)}
    for rows in data.clusters.values():
        for r, row in rows.items():
            for k, x in _energy_terms(row.get("energy")).items():
                per[k][pos[r]] += x
    return rounds, per


def cumulative_energy(data: RunData) -> tuple[list[int], dict[str, list[float]]]:
    """Cumulative energy per term: the global rows' `energy_total` when present, else the
    running sum of the cluster rows."""
    rounds = sorted(r for r, g in data.globals.items() if isinstance(g.get("energy_total"), dict))
    if rounds:
        return rounds, {k: [_energy_terms(data.globals[r]["energy_total"])[k] for r in rounds]
                        for k in ENERGY_TERMS}
    rounds, per = energy_per_round(data)
    cum: dict[str, list[float]] = {}
    for k, xs in per.items():
        acc, out = 0.0, []
        for x in xs:
            acc += x
            out.append(acc)
        cum[k] = out
    return rounds, cum


def band(series: list[dict[int, float]]) -> tuple[list[int], list[float], list[float]]:
    """Mean and standard deviation over runs at the rounds every run has (one run: std 0)."""
    import numpy as np

    if not series:
        return [], [], []
    common = sorted(set.intersection(*(set(s) for s in series)))
    vals = np.array([[s[r] for r in common] for s in series], dtype=float).reshape(len(series), -1)
    return common, vals.mean(0).tolist(), vals.std(0).tolist()


def success_of(data: RunData) -> dict[int, float]:
    return {r: float(g["success_rate"]) for r, g in data.globals.items()
            if _is_num(g.get("success_rate"))}


def mean_ucr_of(data: RunData) -> dict[int, float]:
    """UCR averaged over the clusters, per round."""
    acc: dict[int, list[float]] = {}
    for rows in data.clusters.values():
        for r, row in rows.items():
            if _is_num(row.get("ucr")):
                acc.setdefault(r, []).append(float(row["ucr"]))
    return {r: sum(v) / len(v) for r, v in acc.items()}


def references_of(datas: list[RunData]) -> dict[str, float]:
    """Each reference controller's success (random baseline included), averaged over runs:
    from the newest global row that has them (runs before them have only random_baseline)."""
    got: dict[str, list[float]] = {}
    for data in datas:
        last = next((g for _, g in sorted(data.globals.items(), reverse=True)
                     if isinstance(g.get("references"), dict)
                     or _is_num(g.get("random_baseline"))), None)
        if last is None:
            continue
        refs = dict(last.get("references") or {})
        if _is_num(last.get("random_baseline")):
            refs["random"] = float(last["random_baseline"])
        for k, v in refs.items():
            if _is_num(v):
                got.setdefault(k, []).append(float(v))
    return {k: sum(v) / len(v) for k, v in got.items()}


def _line_with_band(ax, series: list[dict[int, float]], label: str, **kw) -> bool:
    rounds, mean, std = band(series)
    if not rounds:
        return False
    xs = [r + 1 for r in rounds]
    line = ax.plot(xs, mean, label=label + (f" (mean ± std, {len(series)} runs)"
                                          if len(series) > 1 else ""), **kw)[0]
    if len(series) > 1:
        lo = [m - d for m, d in zip(mean, std, strict=True)]
        hi = [m + d for m, d in zip(mean, std, strict=True)]
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    return True


REF_STYLE = {"random": ("tab:red", "--"), "heuristic": ("tab:gray", ":")}


def _success_figure(plt, datas: list[RunData], title: str):
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = _line_with_band(ax, [success_of(d) for d in datas], "EC-HFRL (greedy eval)",
                            marker="o", ms=3)
    for name, value in sorted(references_of(datas).items()):
        color, ls = REF_STYLE.get(name, ("tab:green", "-."))
        ax.axhline(value, color=color, ls=ls, lw=1.2, label=f"{name} policy ({value:.0%})")
    if not drawn:
        some = any(success_of(d) for d in datas)
        ax.text(0.5, 0.5, "no evaluation round that every run has" if some else
                "no evaluation rounds yet", ha="center", va="center", transform=ax.transAxes)
    ax.set(xlabel="round", ylabel="test success rate", ylim=(-0.02, 1.02),
           title=f"{title}: test success vs the reference controllers")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small")
    return fig


def _ucr_figure(plt, datas: list[RunData], title: str):
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(datas) == 1:  # one run: every cluster, and their mean
        data = datas[0]
        for c in sorted(data.clusters, key=lambda k: (0, int(k)) if str(k).isdigit() else (1, str(k))):
            pts = sorted((r, float(row["ucr"])) for r, row in data.clusters[c].items()
                         if _is_num(row.get("ucr")))
            if pts:
                ax.plot([r + 1 for r, _ in pts], [u for _, u in pts], lw=0.8, alpha=0.7,
                        label=f"cluster {c}")
    _line_with_band(ax, [mean_ucr_of(d) for d in datas], "mean over clusters", color="black", lw=1.6)
    ax.set(xlabel="round", ylabel=r"UCR $= |\bigcup_k M_k| \,/\, (K\,b)$", ylim=(0, 1.05),
           title=f"{title}: union coverage ratio (UCR) over rounds")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small", ncol=2)
    return fig


def _mean_per_round(datas: list[RunData], fn) -> tuple[list[int], dict[str, list[float]]]:
    """The per-term series of `fn(data)` averaged over runs at their common rounds."""
    got = [fn(d) for d in datas]
    common = sorted(set.intersection(*(set(r) for r, _ in got))) if got else []
    out = {k: [0.0] * len(common) for k in ENERGY_TERMS}
    for rounds, per in got:
        pos = {r: i for i, r in enumerate(rounds)}
        for k in ENERGY_TERMS:
            for j, r in enumerate(common):
                out[k][j] += per[k][pos[r]] / len(got)
    return common, out


def _energy_split_figure(plt, datas: list[RunData], title: str):
    # Energy per round, stacked by term; flight dominates, so the right axes zoom on the rest.
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    rounds, per = _mean_per_round(datas, energy_per_round)
    for axis, terms in ((ax, ENERGY_TERMS), (ax2, ENERGY_TERMS[1:])):
        bottom = [0.0] * len(rounds)
        for k in terms:
            axis.bar([r + 1 for r in rounds], per[k], bottom=bottom, color=TERM_COLORS[k], label=k, width=0.9)
            bottom = [b + x for b, x in zip(bottom, per[k], strict=True)]
        axis.set(xlabel="round")
        axis.legend(loc="best")
        axis.grid(alpha=0.3, axis="y")
    mean = " (mean over runs)" if len(datas) > 1 else ""
    ax.set(ylabel=f"energy per round (J, all clusters){mean}", title=f"{title}: energy split per round")
    ax2.set(ylabel="J", title="without flight: train / comm / agg")
    return fig


def _cumulative_figure(plt, datas: list[RunData], title: str):
    fig, ax = plt.subplots(figsize=(7, 4))
    rounds, cum = _mean_per_round(datas, cumulative_energy)
    if rounds:
        ax.stackplot([r + 1 for r in rounds], *[cum[k] for k in ENERGY_TERMS], labels=list(ENERGY_TERMS),
                     colors=[TERM_COLORS[k] for k in ENERGY_TERMS], alpha=0.8)
        totals = []
        for d in datas:
            rs, c = cumulative_energy(d)
            totals.append({r: sum(c[k][i] for k in ENERGY_TERMS) for i, r in enumerate(rs)})
        _line_with_band(ax, totals, "total", color="black", lw=1)
        ax.legend(loc="upper left")
    ax.set(xlabel="round", ylabel="cumulative energy (J)", title=f"{title}: cumulative energy")
    ax.grid(alpha=0.3)
    return fig


def check_dpi(dpi: int, name: str = "dpi") -> None:
    """PlotError unless `dpi` is a resolution the figures can be drawn at (1..`MAX_DPI`);
    `name` is how the caller spells it (`--dpi` on the command line)."""
    if isinstance(dpi, bool) or not isinstance(dpi, int) or not 1 <= dpi <= MAX_DPI:
        raise PlotError(f"{name} must be between 1 and {MAX_DPI} (dots per inch; default 120, "
                        f"print quality 300), got {dpi!r}")


def plot_run(run_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None,
             dpi: int = 120) -> list[Path]:
    """Write the four figures of `run_dir` to `out_dir` (default RUN_DIR/figures)."""
    return plot_runs([run_dir], out_dir if out_dir is not None else Path(run_dir) / "figures", dpi)


def plot_runs(run_dirs, out_dir: str | os.PathLike[str], dpi: int = 120) -> list[Path]:
    """The four figures over several runs (e.g. seeds of one config): mean lines with ± std
    bands; one run is drawn as itself."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check_dpi(dpi)
    run_dirs = [Path(d) for d in run_dirs]
    if not run_dirs:
        raise PlotError("no run dir given")
    datas = [load_run(d) for d in run_dirs]
    worlds = {str(d): world_of(d) for d in run_dirs}
    if len(set(worlds.values())) > 1:
        said = ", ".join(f"{d}: {w or 'unreadable config'}" for d, w in worlds.items())
        raise PlotError(f"the runs are of different worlds ({said}); a mean over them means "
                        "nothing: plot each world's runs on their own")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [d.resolve().name for d in run_dirs]
    title = names[0] if len(names) == 1 else f"{len(names)} runs ({', '.join(names[:3])}" + (
        ", ...)" if len(names) > 3 else ")")
    paths: list[Path] = []
    for fname, make in zip(FIGURES, (_success_figure, _ucr_figure, _energy_split_figure,
                                     _cumulative_figure), strict=True):
        fig = make(plt, datas, title)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=dpi)
        plt.close(fig)
        paths.append(out / fname)
    return paths
