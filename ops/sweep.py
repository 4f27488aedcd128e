"""Sweeps: configs x variants x seeds through the real system (`fedhub up`, local mode), one table.

Each run is a `fedhub up CONFIG --mode local --no-tui --run-dir runs/sweeps/<name>/<config>/<variant>/
seed<s>` subprocess (the same code path as a user's run; local mode is cheaper and meant to
give the same numbers as process mode, a property tested on the smoke config; docs/results.md
records one case where they diverge). A small pool (at most 2 workers on
this 2-core machine) runs them; a run dir that already holds a summary.json is reused, so an
interrupted sweep continues where it stopped. The table (mean ± std over seeds) is printed and
written to `runs/sweeps/<name>/table.{json,md}`; `--figures DIR` also draws the mean learning
curves (± std band) per config.

A sweep is a YAML spec (configs/experiments/*.yaml) or the same from the command line:

    name: compare                   # run dirs under runs/sweeps/compare/
    configs: [configs/pd_chem.yaml, configs/sd_fire.yaml]
    seeds: [0, 1, 2]
    set: [run.rounds=150]           # applied to every run (stated in the table)
    set_per_config:                 # applied to the runs of one config only (by file or stem)
      pd_chem: [env.params.failure_penalty=50]
    variants:                       # name -> extra --set overrides; "base" = none
      base: []
      uniform: [replay.kind=uniform]

    .venv/bin/python ops/sweep.py configs/experiments/compare.yaml [--workers 2] [--figures DIR]
    .venv/bin/python ops/sweep.py --name k --config configs/pd_chem.yaml --seeds 0 1 2 \\
        --variant K8=protocol.K=8 --variant K32=protocol.K=32 --set run.rounds=100
    .venv/bin/python ops/sweep.py configs/experiments/compare.yaml --table-only   # just re-tabulate

Columns: final and best test success (the system's evaluator: greedy policy, fresh seeds), the
random baseline (summary.json) and the hazard-blind straight-line heuristic, evaluated here by
the same evaluator on the same episodes as each run's final evaluation; mean UCR over all
learning rounds and clusters; mean KER/KTC over the diagnostic rounds; energy per term (kJ,
whole run, all clusters); wall time per run; and per config the Spearman ρ over all its runs
between final success and KER, UCR and K. The last output line is the table as JSON.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fedhub import rundir  # noqa: E402 - after the path is set

TERMS = ("fly", "train", "comm", "agg", "total")
MAX_WORKERS = 2  # this machine has 2 cores; every run is one process in local mode
_ROUND = re.compile(r"^round\s+(\d+)/(\d+)")


# ---- the spec ---------------------------------------------------------------------------------


def load_spec(args: argparse.Namespace) -> dict:
    """The sweep as {name, configs, seeds, set, variants} from the YAML file and/or the flags."""
    spec = {"name": None, "configs": [], "seeds": [0, 1, 2], "set": [], "set_per_config": {},
            "variants": {}}
    if args.spec:
        import yaml

        text = yaml.safe_load(Path(args.spec).read_text()) or {}
        unknown = sorted(set(text) - set(spec))
        if unknown:
            raise SystemExit(f"sweep: {args.spec}: unknown keys {unknown}; allowed: {sorted(spec)}")
        spec.update({k: v for k, v in text.items() if v is not None})
        spec["name"] = spec["name"] or Path(args.spec).stem
    if args.name:
        spec["name"] = args.name
    if args.config:
        spec["configs"] = list(args.config)
    if args.seeds:
        spec["seeds"] = list(args.seeds)
    spec["set"] = [str(s) for s in spec["set"]] + list(args.overrides)
    variants = {str(k): [str(x) for x in (v or [])] for k, v in dict(spec["variants"]).items()}
    for v in args.variant:
        name, _, sets = v.partition("=")
        variants[name] = [s for s in sets.split(";") if s] if sets else []
    spec["variants"] = variants or {"base": []}
    per = {Path(str(k)).stem: [str(x) for x in (v or [])] for k, v in dict(spec["set_per_config"]).items()}
    unknown = sorted(set(per) - {Path(c).stem for c in spec["configs"]})
    if unknown:
        raise SystemExit(f"sweep: set_per_config names configs not in the sweep: {unknown}")
    spec["set_per_config"] = per
    if not spec["name"] or not spec["configs"]:
        raise SystemExit("sweep: need a name and at least one config (a spec file or --name/--config)")
    for s in spec["set"] + [x for v in variants.values() for x in v] + [x for v in per.values() for x in v]:
        if "=" not in s or s.split("=", 1)[0].startswith("runtime.mode"):
            raise SystemExit(f"sweep: bad override {s!r}: want section.field=value (mode is always local)")
    return spec


def plan_runs(spec: dict, root: Path) -> list[dict]:
    """Every (config, variant, seed) run with its run dir and `fedhub up` command line."""
    runs = []
    for cfg in spec["configs"]:
        stem = Path(cfg).stem
        for vname, vsets in spec["variants"].items():
            for seed in spec["seeds"]:
                run_dir = root / stem / vname / f"seed{seed}"
                sets = [*spec["set"], *spec["set_per_config"].get(stem, []), *vsets, f"run.seed={seed}"]
                cmd = [str(ROOT / ".venv" / "bin" / "fedhub"), "up", str(cfg), "--mode", "local", "--no-tui",
                       "--run-dir", str(run_dir)]
                for s in sets:
                    cmd += ["--set", s]
                runs.append({"config": str(cfg), "env_config": stem, "variant": vname, "seed": int(seed),
                             "run_dir": run_dir, "cmd": cmd, "sets": sets})
    return runs


# ---- running ----------------------------------------------------------------------------------


class Progress:
    """One status line per event: runs done / total, and the rounds of the runs in flight."""

    def __init__(self, total: int):
        self.total, self.done, self.failed = total, 0, 0
        self.live: dict[str, tuple[int, int]] = {}
        self.lock = threading.Lock()
        self.t0 = time.time()
        self._last = 0.0

    def update(self, key: str, rnd: int, of: int, force: bool = False) -> None:
        with self.lock:
            self.live[key] = (rnd, of)
            now = time.time()
            if force or now - self._last > 10:
                self._last = now
                self._print()

    def finish(self, key: str, ok: bool, note: str = "") -> None:
        with self.lock:
            self.live.pop(key, None)
            self.done += 1
            self.failed += 0 if ok else 1
            print(f"[sweep] {'done' if ok else 'FAILED'} {key} {note}", flush=True)
            self._print()

    def _print(self) -> None:
        el = time.time() - self.t0
        inflight = ", ".join(f"{k} {r}/{n}" for k, (r, n) in sorted(self.live.items()))
        print(f"[sweep] {self.done}/{self.total} runs done ({self.failed} failed), {el / 60:.1f} min"
              + (f"; running: {inflight}" if inflight else ""), flush=True)


def run_one(run: dict, progress: Progress) -> bool:
    """One `fedhub up` subprocess; its per-round lines feed the progress display."""
    key = f"{run['env_config']}/{run['variant']}/seed{run['seed']}"
    rd = run["run_dir"]
    if rundir.read_summary(rd) is not None:
        progress.finish(key, True, "(already done, reused)")
        return True
    if rd.exists():  # debris of an interrupted run: start it again from scratch
        import shutil

        shutil.rmtree(rd)
    rd.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    log = rd.parent / f"{rd.name}.log"
    t0 = time.time()
    with open(log, "w") as f:
        proc = subprocess.Popen(run["cmd"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, env=env)
        try:
            for line in proc.stdout:
                f.write(line)
                m = _ROUND.match(line)
                if m:
                    progress.update(key, int(m.group(1)), int(m.group(2)))
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            proc.wait(timeout=30)
            raise
    ok = rc == 0 and rundir.read_summary(rd) is not None
    progress.finish(key, ok, f"in {time.time() - t0:.0f} s" + ("" if ok else f" (exit {rc}, see {log})"))
    return ok


def run_all(runs: list[dict], workers: int) -> list[bool]:
    progress = Progress(len(runs))
    with cf.ThreadPoolExecutor(max_workers=workers) as pool:
        futs = [pool.submit(run_one, r, progress) for r in runs]
        try:
            return [f.result() for f in futs]
        except KeyboardInterrupt:
            for f in futs:
                f.cancel()
            raise


# ---- collecting -------------------------------------------------------------------------------


def final_eval_seed(seed: int, t: int) -> int:
    """The seed of the system's evaluation at round t (actors/global_server.py, `evaluate`)."""
    import numpy as np

    from fedhub.actors.global_server import _TAG_EVAL

    return int(np.random.default_rng([int(seed), _TAG_EVAL, int(t)]).integers(2**31))


def heuristic_success(cfg: dict, t: int) -> float:
    """The straight-line heuristic on exactly the episodes of the run's evaluation at round t."""
    from fedhub import envs

    p, e = cfg["protocol"], cfg["env"]
    res = envs.evaluate(e["name"], "heuristic", int(p["eval_episodes"]),
                        final_eval_seed(int(cfg["run"]["seed"]), t), int(p["eval_uavs"]), **e["params"])
    return float(res["success_rate"])


def read_run(rd: Path) -> dict | None:
    """One run's figures from its summary, metrics rows and config (through fedhub.rundir)."""
    summ = rundir.read_summary(rd)
    if summ is None:
        return None
    import yaml

    cfg = yaml.safe_load((rd / rundir.CONFIG).read_text())
    ucr, ker, ktc, curve = [], [], [], []
    ucr_by_round: dict[int, list[float]] = {}
    for row in rundir.metrics_rows(rd):
        if row.get("kind") == "cluster" and row.get("ucr") is not None:
            ucr.append(row["ucr"])
            ucr_by_round.setdefault(int(row["round"]), []).append(float(row["ucr"]))
        elif row.get("kind") == "global":
            if row.get("ker") is not None:
                ker.append(row["ker"])
            if row.get("ktc") is not None:
                ktc.append(row["ktc"])
            if row.get("success_rate") is not None:
                curve.append((int(row["round"]), float(row["success_rate"])))
    evals = summ.get("evaluations") or []
    last_t = int(evals[-1]["round"]) if evals else int(summ["rounds"]) - 1
    return {
        "final": summ.get("final_success_rate"), "best": summ.get("best_success_rate"),
        "random": summ.get("random_baseline"), "heuristic": heuristic_success(cfg, last_t),
        "ucr": _mean(ucr), "ker": _mean(ker), "ktc": _mean(ktc),
        "energy_kj": {k: float(summ["energy_total"].get(k, 0.0)) / 1e3 for k in TERMS},
        "wall_s": float(summ.get("wall_time_s", float("nan"))), "rounds": int(summ["rounds"]),
        "curve": curve, "ucr_curve": [(t, sum(v) / len(v)) for t, v in sorted(ucr_by_round.items())],
        "K": cfg["protocol"]["K"], "b": cfg["protocol"]["b"],
        "replay": cfg["replay"]["kind"], "budget": cfg["protocol"]["budget"],
    }


def _mean(xs):
    return float(sum(xs) / len(xs)) if xs else None


def _ms(xs) -> dict:
    """mean, sample std and n of the non-null values."""
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    if not xs:
        return {"mean": None, "std": None, "n": 0}
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return {"mean": m, "std": sd, "n": len(xs)}


def tabulate(spec: dict, runs: list[dict]) -> list[dict]:
    """One row per (config, variant): mean ± std over seeds, plus the per-seed values."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["env_config"], r["variant"]), [])
        got = read_run(r["run_dir"])
        if got is not None:
            groups[(r["env_config"], r["variant"])].append({"seed": r["seed"], **got})
    rows = []
    for (env_cfg, variant), rs in groups.items():
        if not rs:
            rows.append({"config": env_cfg, "variant": variant, "n": 0})
            continue
        row = {"config": env_cfg, "variant": variant, "n": len(rs), "seeds": [r["seed"] for r in rs],
               "K": rs[0]["K"], "b": rs[0]["b"], "replay": rs[0]["replay"], "budget": rs[0]["budget"],
               "rounds": rs[0]["rounds"]}
        for k in ("final", "best", "random", "heuristic", "ucr", "ker", "ktc", "wall_s"):
            row[k] = _ms([r[k] for r in rs])
        # Paired: each run's final success minus the heuristic on the same episodes.
        row["final_minus_heuristic"] = _ms([r["final"] - r["heuristic"] for r in rs if r["final"] is not None])
        row["energy_kj"] = {t: _ms([r["energy_kj"][t] for r in rs])["mean"] for t in TERMS}
        row["per_seed"] = {k: [r[k] for r in rs] for k in ("final", "best", "heuristic")}
        row["runs"] = [{k: r[k] for k in ("seed", "final", "ker", "ucr", "K", "b")} for r in rs]
        row["curves"] = {r["seed"]: r["curve"] for r in rs}
        row["ucr_curves"] = {r["seed"]: r["ucr_curve"] for r in rs}
        rows.append(row)
    return rows


def correlations(rows: list[dict]) -> dict:
    """Per config, Spearman ρ over all its runs (every variant and seed) between final success and
    the run's mean KER, mean UCR and K (paper §V-C computes SR-KER, SR-K and SR-UCR this way)."""
    from fedhub import metrics

    out = {}
    for env_cfg in dict.fromkeys(r["config"] for r in rows):
        runs = [x for r in rows if r["config"] == env_cfg and r["n"] for x in r["runs"]]
        runs = [x for x in runs if x["final"] is not None and x["ker"] is not None and x["ucr"] is not None]
        if len(runs) < 3:
            continue
        fin = [x["final"] for x in runs]
        res = {"n_runs": len(runs)}
        for key in ("ker", "ucr", "K"):
            try:
                sp = metrics.spearman(fin, [float(x[key]) for x in runs])
                res[key] = {"rho": float(sp.rho), "p": float(sp.pvalue)}
            except ValueError:
                res[key] = None
        out[env_cfg] = res
    return out


def _f(x: dict, pct: bool = True, digits: int = 1) -> str:
    if not x or x.get("mean") is None:
        return "–"
    s = 100.0 if pct else 1.0
    return f"{s * x['mean']:.{digits}f} ± {s * x['std']:.{digits}f}"


def markdown(spec: dict, rows: list[dict]) -> str:
    head = ("| config | variant | replay | K | b | seeds | final success % | best success % | random % "
            "| heuristic % | final − heuristic (paired) | UCR | KER | KTC | E fly kJ | E train kJ | E comm kJ | E agg kJ | wall s/run |")
    per = "".join(f"; {c} only: `{' '.join(v)}`" for c, v in spec["set_per_config"].items() if v)
    lines = [f"Sweep `{spec['name']}`: seeds {spec['seeds']}; common overrides: "
             f"`{' '.join(spec['set']) or '(none)'}`{per}. Mean ± std over seeds.", "", head,
             "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        if not r["n"]:
            lines.append(f"| {r['config']} | {r['variant']} | (no finished run) |")
            continue
        e = r["energy_kj"]
        lines.append(
            f"| {r['config']} | {r['variant']} | {r['replay']} | {r['K']} | {r['b']} | {r['n']} "
            f"| {_f(r['final'])} | {_f(r['best'])} | {_f(r['random'])} | {_f(r['heuristic'])} "
            f"| {_f(r['final_minus_heuristic'])} "
            f"| {_f(r['ucr'], False, 3)} | {_f(r['ker'], False, 3)} | {_f(r['ktc'], False, 3)} "
            f"| {e['fly']:,.0f} | {e['train']:,.2f} | {e['comm']:,.1f} | {e['agg']:,.0f} "
            f"| {_f(r['wall_s'], False, 0)} |")
    lines.append("")
    for r in rows:
        if r["n"]:
            fin = ", ".join(f"{100 * x:.1f}" for x in r["per_seed"]["final"])
            heu = ", ".join(f"{100 * x:.1f}" for x in r["per_seed"]["heuristic"])
            lines.append(f"- {r['config']} / {r['variant']}, seeds {r['seeds']}: final {fin} %; "
                         f"heuristic on the same episodes {heu} %")
    for env_cfg, c in correlations(rows).items():
        parts = [f"{k.upper()} ρ = {v['rho']:+.2f} (p = {v['p']:.2f})" if v and math.isfinite(v["rho"])
                 else f"{k.upper()} ρ undefined" for k, v in ((k, c[k]) for k in ("ker", "ucr", "K"))]
        lines.append(f"- {env_cfg}: Spearman over {c['n_runs']} runs, final success vs " + ", ".join(parts))
    return "\n".join(lines) + "\n"


def _band(ax, curves: list, label: str, scale: float = 1.0) -> bool:
    """Mean ± std over seeds of curves [(round, value)] on the rounds all of them have."""
    import numpy as np

    rounds = sorted(set.intersection(*[{t for t, _ in c} for c in curves])) if curves else []
    if not rounds:
        return False
    ys = np.array([[dict(c)[t] for t in rounds] for c in curves])
    x = np.asarray(rounds) + 1
    m = ys.mean(0)
    s = ys.std(0, ddof=1) if len(ys) > 1 else np.zeros(len(rounds))
    ax.plot(x, scale * m, label=label)
    ax.fill_between(x, scale * (m - s), scale * (m + s), alpha=0.15)
    return True


def figures(spec: dict, rows: list[dict], out: Path) -> list[Path]:
    """Per config: mean test success vs round and mean UCR vs round (± std band over seeds) per
    variant, one PNG each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def finish(fig, ax, ylabel: str, title: str, path: Path) -> Path:
        """Label a per-round figure, save it and free it."""
        ax.set_xlabel("round")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for env_cfg in dict.fromkeys(r["config"] for r in rows):
        mine = [r for r in rows if r["config"] == env_cfg and r["n"]]
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for r in mine:
            _band(ax, list(r["curves"].values()), f"{r['variant']} (n={r['n']})", 100.0)
        if mine:
            ax.axhline(100 * mine[0]["random"]["mean"], color="grey", ls=":", label="random (same evaluator)")
            heur = [r["heuristic"]["mean"] for r in mine]
            ax.axhline(100 * sum(heur) / len(heur), color="black", ls="--", lw=0.8,
                       label="straight-line heuristic (final-eval episodes)")
        paths.append(finish(fig, ax, "test success rate, %",
                            f"{env_cfg}: sweep {spec['name']}, mean ± std over seeds",
                            out / f"{spec['name']}_{env_cfg}_success.png"))
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for r in mine:
            _band(ax, list(r["ucr_curves"].values()), f"{r['variant']} (K={r['K']}, b={r['b']}, {r['replay']})")
        paths.append(finish(fig, ax, "UCR = |∪ M_k| / (K b), mean over clusters",
                            f"{env_cfg}: replay exposure, mean ± std over seeds",
                            out / f"{spec['name']}_{env_cfg}_ucr.png"))
    return paths


# ---- main -------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", nargs="?", help="sweep spec YAML (configs/experiments/*.yaml)")
    ap.add_argument("--name", help="sweep name (run dirs under <root>/<name>)")
    ap.add_argument("--config", action="append", help="config file (repeatable)")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 0 1 2)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override applied to every run (repeatable)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=K=V[;K=V]",
                    help="a variant: name and its overrides separated by ';' (repeatable)")
    ap.add_argument("--workers", type=int, default=2, help=f"parallel runs (at most {MAX_WORKERS})")
    ap.add_argument("--root", default=str(ROOT / "runs" / "sweeps"), help="parent of the sweep's dir")
    ap.add_argument("--figures", help="also write the mean learning curves (PNG) to this directory")
    ap.add_argument("--table-only", action="store_true", help="do not run anything; tabulate what exists")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    args = ap.parse_args(argv)
    spec = load_spec(args)
    workers = max(1, min(int(args.workers), MAX_WORKERS))
    root = Path(args.root) / spec["name"]
    runs = plan_runs(spec, root)
    if args.dry_run:
        for r in runs:
            print(" ".join(r["cmd"]))
        return 0
    print(f"[sweep] {spec['name']}: {len(runs)} runs ({len(spec['configs'])} configs x "
          f"{len(spec['variants'])} variants x {len(spec['seeds'])} seeds), {workers} workers, "
          f"dirs under {root}", flush=True)
    t0 = time.time()
    ok = [True] * len(runs) if args.table_only else run_all(runs, workers)
    rows = tabulate(spec, runs)
    root.mkdir(parents=True, exist_ok=True)
    md = markdown(spec, rows)
    (root / "table.md").write_text(md)
    corr = correlations(rows)
    result = {"name": spec["name"], "spearman": corr, "seeds": spec["seeds"], "set": spec["set"],
              "set_per_config": spec["set_per_config"], "variants": spec["variants"],
              "configs": spec["configs"], "rows": rows, "sweep_wall_s": time.time() - t0,
              "failed": sum(1 for x in ok if not x)}
    (root / "table.json").write_text(json.dumps(result, indent=1, default=str))
    print(md)
    if args.figures:
        for p in figures(spec, rows, Path(args.figures)):
            print(f"[sweep] figure {p}")
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}
                     | {"rows": [{k: v for k, v in r.items() if k not in ("curves", "ucr_curves")}
                                 for r in rows]}, default=str))
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
