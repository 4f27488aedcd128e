"""Ablations of the learner's options: variants x seeds of one world, run and tabulated.

Each trial is `fedhub up CONFIG --mode local --no-tui --run-dir DIR --set ...` (the same driver,
`fedhub.job.driver.train`, that every run uses), in a subprocess under `nice -n 10`, `--workers` at a
time; a trial whose run dir already has a summary.json is reused. The table compares each
variant's final test success with the world's hand-written baselines evaluated by the same
evaluator (`fedhub.envs.evaluate`) on exactly the episodes of that run's final evaluation
(paired per seed), and the figure plots test success against transitions consumed
(rounds x clusters x B) for every variant (mean ± std over seeds).

    .venv/bin/python ops/ablate.py configs/sd_fire.yaml --seeds 0 1 2 --rounds 150 \\
        --variant base= --variant nstep3=dqn.n_step=3 --variant dueling=dqn.dueling=true \\
        --out runs/ablate/sd_fire --figure docs/figures/ablate_sd_fire.png

A variant is NAME=OVERRIDE[,OVERRIDE...] (config paths as for `--set`; `base=` changes nothing).
`--table-only` re-tabulates what is there. The last output line is one JSON object.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from fedhub.journal import rundir  # noqa: E402


def parse_variant(text: str) -> tuple[str, list[str]]:
    if "=" not in text:
        raise SystemExit(f"--variant {text!r}: expected NAME=OVERRIDE[,OVERRIDE...]")
    name, rest = text.split("=", 1)
    return name, [o for o in rest.split(",") if o]


def trial_cmd(config: str, run_dir: Path, seed: int, rounds: int | None, overrides: list[str]) -> list[str]:
    cmd = ["nice", "-n", "10", str(ROOT / ".venv/bin/fedhub"), "up", config, "--mode", "local", "--no-tui",
           "--run-dir", str(run_dir), "--set", f"run.seed={seed}", "--set", "replay.log_experience=false"]
    if rounds:
        cmd += ["--rounds", str(rounds)]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def run_trial(cmd: list[str], run_dir: Path) -> tuple[bool, float]:
    """Run one trial's `fedhub up` command into `run_dir` (log beside it, one BLAS thread):
    (finished, seconds). A finished run dir is reused; one whose lock holder is alive belongs
    to another invocation running it now and is left alone (not finished here, 0 s)."""
    if (run_dir / rundir.SUMMARY).is_file():
        return True, 0.0
    pid = rundir.holder(run_dir) if run_dir.exists() else None
    if pid is not None and rundir.pid_alive(pid):
        return False, 0.0
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t0 = time.time()
    with open(run_dir.parent / f"{run_dir.name}.log", "w") as log:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
    return rc == 0 and (run_dir / rundir.SUMMARY).is_file(), time.time() - t0


def final_eval_seed(seed: int, t: int) -> int:
    """The seed of the global server's evaluation at round t (`fedhub.protocol.metrics.eval_seed`)."""
    from fedhub.protocol import metrics

    return metrics.eval_seed(seed, t)


def read_trial(run_dir: Path) -> dict | None:
    """Final success, its curve against transitions consumed, and the baselines on the final
    evaluation's episodes."""
    from fedhub import envs

    rd = rundir.RunDir(run_dir)
    summ = rd.summary()
    if summ is None:
        return None
    cfg = rd.config()
    p, e = cfg.protocol, cfg.env
    evals = summ["evaluations"]
    last_t = evals[-1]["round"]
    per_round = cfg.topology.clusters * p.budget
    seed = final_eval_seed(cfg.run.seed, last_t)
    base = {pol: envs.evaluate(e.name, pol, p.eval_episodes, seed, p.eval_uavs,
                               **e.params)["success_rate"]
            for pol in envs.baseline_names(e.name) if pol != "random"}
    return {"final": summ["final_success_rate"], "best": summ["best_success_rate"],
            "random": summ["random_baseline"], "wall_s": summ.get("wall_time_s"),
            "curve": [((ev["round"] + 1) * per_round, ev["success_rate"]) for ev in evals],
            "baselines": base, "world": e.name}


def _ms(xs) -> tuple[float, float]:
    a = np.asarray([x for x in xs if x is not None], float)
    return (float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0) if len(a) else (float("nan"), 0.0)


def tabulate(results: dict[str, list[dict]]) -> tuple[str, dict]:
    rows, out = [], {}
    world = next(r["world"] for rs in results.values() for r in rs)
    from fedhub import envs

    pols = [p for p in envs.baseline_names(world) if p != "random"]
    head = ("| variant | seeds | final success % | per seed | best % | "
            + " | ".join(f"{p} % (same episodes)" for p in pols) + " | "
            + " | ".join(f"final − {p} (paired)" for p in pols) + " | wall s/run |")
    rows.append(head)
    rows.append("|" + "---|" * (6 + 2 * len(pols)))
    for name, rs in results.items():
        if not rs:
            continue
        fin = [100 * r["final"] for r in rs]
        m, sd = _ms(fin)
        bm, bsd = _ms([100 * r["best"] for r in rs])
        cells = [f"{name}", f"{len(rs)}", f"{m:.1f} ± {sd:.1f}", ", ".join(f"{x:.1f}" for x in fin),
                 f"{bm:.1f} ± {bsd:.1f}"]
        rec = {"final": fin, "mean": m, "std": sd}
        for p in pols:
            hm, hsd = _ms([100 * r["baselines"][p] for r in rs])
            cells.append(f"{hm:.1f} ± {hsd:.1f}")
            rec[p] = [100 * r["baselines"][p] for r in rs]
        for p in pols:
            dm, dsd = _ms([100 * (r["final"] - r["baselines"][p]) for r in rs])
            cells.append(f"{dm:+.1f} ± {dsd:.1f}")
            rec[f"minus_{p}"] = [100 * (r["final"] - r["baselines"][p]) for r in rs]
        wm, _ = _ms([r["wall_s"] for r in rs])
        cells.append(f"{wm:.0f}")
        rows.append("| " + " | ".join(cells) + " |")
        out[name] = rec
    return "\n".join(rows), out


def figure(results: dict[str, list[dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    base_lines = {}
    for name, rs in results.items():
        if not rs:
            continue
        n = min(len(r["curve"]) for r in rs)
        x = np.asarray([c[0] for c in rs[0]["curve"][:n]], float)
        y = np.asarray([[100 * c[1] for c in r["curve"][:n]] for r in rs])
        m, sd = y.mean(0), (y.std(0, ddof=1) if len(rs) > 1 else np.zeros(n))
        (line,) = ax.plot(x / 1e3, m, label=f"{name} ({len(rs)} seeds)")
        ax.fill_between(x / 1e3, m - sd, m + sd, color=line.get_color(), alpha=0.15)
        for p in rs[0]["baselines"]:
            base_lines.setdefault(p, []).extend(100 * r["baselines"][p] for r in rs)
    for (p, vals), style in zip(base_lines.items(), ("--", ":", "-."), strict=False):
        ax.axhline(float(np.mean(vals)), color="k", ls=style, lw=1, label=f"{p} (final-eval episodes)")
    ax.set_xlabel("transitions consumed (thousands, all clusters)")
    ax.set_ylabel("test success %")
    ax.set_title(title)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--variant", action="append", default=[], help="NAME=OVERRIDE[,OVERRIDE...]")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, help="override run.rounds")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True, help="root of the trials' run dirs")
    ap.add_argument("--figure", help="PNG of success vs transitions consumed")
    ap.add_argument("--title", default="")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args(argv)
    variants = dict(parse_variant(v) for v in (a.variant or ["base="]))
    out = Path(a.out)
    trials = [(name, seed, out / name / f"seed{seed}") for name in variants for seed in a.seeds]
    if not a.table_only:
        with cf.ThreadPoolExecutor(max_workers=a.workers) as pool:
            futs = {pool.submit(run_trial, trial_cmd(a.config, rd, seed, a.rounds, variants[name]), rd):
                    (name, seed) for name, seed, rd in trials}
            for f in cf.as_completed(futs):
                ok, dt = f.result()
                print(f"{futs[f][0]} seed {futs[f][1]}: {'ok' if ok else 'FAILED'} {dt:.0f} s", flush=True)
    results = {name: [r for s in a.seeds if (r := read_trial(out / name / f"seed{s}"))] for name in variants}
    table, rec = tabulate(results)
    print(table)
    if a.figure:
        figure(results, Path(a.figure), a.title or Path(a.config).stem)
    print(json.dumps({"config": a.config, "rounds": a.rounds, "seeds": a.seeds, "variants": variants,
                      "results": rec}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
