"""Benchmark of `fedhub sweep` (local engine): throughput, CPU use and overhead over doing it by hand.

- `trials_per_min`: trials finished per minute by a sweep with one worker per core;
- `cpu_utilisation`: busy cores / cores during that sweep: the CPU time (user + system) the
  worker processes spent in the trials (each trial's `cpu_s` in its result.json) over wall time ×
  cores (target ≥ 0.85); on a machine shared with other work it cannot reach what is not free;
- `overhead`: a one-worker sweep's wall time over running the same trials back to back by hand,
  one `fedhub up CONFIG --mode local --no-tui --set ...` after the other, minus 1 (target ≤ 5 %).
  Negative means the sweep is faster (its worker imports torch once, not once per trial).
- `ray_overhead` (with `--ray`): a sweep with `--engine ray` on a two-node Ray cluster started
  here (one CPU per node, the second node in another working and temp directory; the code and
  configs shipped) over the same trials run by hand two at a time (one `fedhub up` per node
  CPU), minus 1 (target ≤ 10 %). The cluster's start-up is not counted (the engine runs on an
  existing cluster); connecting to it and shipping the code are.

The trials are the smoke config (2 clusters × 8 UAVs); `--quick` runs 4 of 6 rounds (< 1 min).

- `trial_overhead_share`: of a `configs/sweeps/paper_slice.yaml` trial's CPU time in a warm sweep
  worker (`sweep.execute_trial` in this process, torch imported once, as the worker does), the
  share not spent in the study's own compute: the Explorers' env steps (acting included) and the
  Learners' updates (target ≤ 0.10). The rest is start-up, evaluation, diagnostics, replay,
  FedAvg, messages and the run dir. Pooled over the cells run (`--quick`: 3 cells × 10 rounds;
  full: 6 cells × the spec's 30 rounds, the largest K = 64, b = 256 among them), each cell's
  share is printed too. `--trial-only` runs just this part. The timing probes' own cost
  (two thread-clock reads and a call per probed call, most of them per env step) is not the
  trial's: it is measured on a no-op in the same run and taken out of the figures
  (`probe_s`, and the share without that correction as `trial_overhead_share_raw`).
Prints one JSON object as the last line.

    .venv/bin/python ops/bench/sweep.py [--quick] [--ray | --ray-only | --trial-only]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy, as a sweep's workers have it: one BLAS thread

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from fedhub.study import spec as spec_mod  # noqa: E402
from fedhub.study import sweep  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _spec(tmp: Path, seeds: list[int], rounds: int) -> spec_mod.Spec:
    p = tmp / "bench.yaml"
    p.write_text(yaml.safe_dump({
        "name": "bench", "base": str(ROOT / "configs" / "smoke.yaml"),
        "set": {"run.rounds": rounds, "replay.log_experience": False},
        "grid": {"protocol.b": [8, 16]}, "seeds": seeds}))
    return spec_mod.load_spec(p)


def by_hand(s: spec_mod.Spec, root: Path, parallel: int = 1) -> float:
    """Wall time of the trials as `fedhub up` processes, `parallel` at a time."""
    fedhub = Path(sys.executable).with_name("fedhub")
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t0 = time.perf_counter()
    queue = list(s.trials())
    running: list[subprocess.Popen] = []
    while queue or running:
        while queue and len(running) < parallel:
            t = queue.pop(0)
            cmd = [str(fedhub), "up", t.base, "--mode", "local", "--no-tui", "--run-dir",
                   str(root / t.id)]
            for o in t.overrides:
                cmd += ["--set", o]
            running.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, env=env))
        running[0].wait()
        for p in [p for p in running if p.poll() is not None]:
            if p.returncode != 0:
                raise SystemExit(f"bench: a by-hand trial failed ({p.args})")
            running.remove(p)
    return time.perf_counter() - t0


def ray_sweep(s: spec_mod.Spec, tmp: Path) -> float:
    """Wall time of the sweep through `fedhub sweep --engine ray` on two local nodes."""
    import ray

    sys.path.insert(0, str(ROOT / "tests"))
    from support import stop_node_groups
    from test_sweep_ray import start_two_nodes

    from fedhub import cli

    address, procs, nodes = start_two_nodes(tmp / "nodes", tmp)
    try:
        t0 = time.perf_counter()
        rc = cli.main(["sweep", s.path, "--out", str(tmp / "ray"), "--engine", "ray",
                       "--ray-address", address, "--no-progress"])
        wall = time.perf_counter() - t0
        if rc != 0:
            raise SystemExit("bench: the Ray sweep failed")
        return wall
    finally:
        ray.shutdown()
        stop_node_groups(procs)
        for d in nodes.values():
            shutil.rmtree(d["temp"], ignore_errors=True)


def timed_sweep(s: spec_mod.Spec, out: Path, workers: int) -> tuple[float, float]:
    """(wall s, CPU s the workers spent in the trials) of one sweep."""
    t0 = time.perf_counter()
    stats = sweep.run_sweep(s, out, sweep.LocalEngine(workers), progress=False, echo=lambda m: None)
    wall = time.perf_counter() - t0
    if stats["failed"]:
        raise SystemExit(f"bench: trials failed: {stats['failed']}")
    return wall, sum(float(sweep.read_result(out, t)["cpu_s"]) for t in s.trials())


QUICK_CELLS = [(8, 8, "per"), (16, 32, "uniform"), (32, 64, "per")]
FULL_CELLS = [(8, 8, "per"), (8, 256, "uniform"), (16, 32, "uniform"), (32, 64, "per"),
              (64, 8, "per"), (64, 256, "uniform")]


def _probe_cost(timed, part: dict, calls: dict, n: int = 20000, repeats: int = 7) -> tuple[float, float]:
    """(CPU-s a probe adds per call in all, of which inside its own window) on a no-op.

    A probed call costs the caller the probe's call, two thread-clock reads and its
    bookkeeping; part of that falls inside the window the probe adds to its key. Both are
    measured against the same no-op called bare (the median of `repeats` runs of `n` calls)."""
    def noop(self, a, b):
        return None

    probed = timed(noop, "probe")
    extra, inside = [], []
    for _ in range(repeats):
        part["probe"] = 0.0
        c0 = time.thread_time()
        for _ in range(n):
            noop(None, None, None)
        bare = time.thread_time() - c0
        c0 = time.thread_time()
        for _ in range(n):
            probed(None, None, None)
        wrapped = time.thread_time() - c0
        extra.append(max(0.0, (wrapped - bare) / n))
        inside.append(max(0.0, (part["probe"] - bare) / n))
    part.pop("probe"), calls.pop("probe")
    return float(np.median(extra)), float(np.median(inside))


def trial_overhead(cells: list[tuple[int, int, str]], rounds: int | None) -> dict:
    """CPU time of paper_slice trials split into the study's compute and the rest (evaluation
    and diagnostics shown apart), the timing probes' own cost taken out."""
    import functools

    from fedhub import envs
    from fedhub.actors.cluster_head import ClusterHead
    from fedhub.actors.explorer import Explorer
    from fedhub.rl import dqn

    keys = ("env", "update", "eval", "diag")
    part = dict.fromkeys(keys, 0.0)
    calls = dict.fromkeys(keys, 0)
    hooks = [(Explorer, "_step", "env"), (dqn.BatchedLearner, "update", "update"),
             (envs, "evaluate", "eval"), (ClusterHead, "diagnose", "diag")]
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in hooks]

    def timed(fn, key):
        @functools.wraps(fn)  # the runtime checks call signatures: keep the original's
        def wrapper(*a, **kw):
            calls[key] = calls.get(key, 0) + 1
            c0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                part[key] = part.get(key, 0.0) + time.thread_time() - c0
        return wrapper

    probe_extra, probe_inside = _probe_cost(timed, part, calls)
    spec = spec_mod.load_spec(ROOT / "configs" / "sweeps" / "paper_slice.yaml")
    by_cell = {}
    for t in spec.trials():
        o = dict(x.split("=", 1) for x in t.overrides)
        by_cell[(int(o["protocol.K"]), int(o["protocol.b"]), o["replay.kind"])] = t
    for owner, name, key in hooks:
        setattr(owner, name, timed(getattr(owner, name), key))
    out: dict = {"cells": []}
    extra = [f"run.rounds={rounds}"] if rounds else []
    sums = dict.fromkeys(("cpu", "cpu_raw", "study_raw", "probe", *keys), 0.0)
    try:
        with tempfile.TemporaryDirectory() as d:
            # Warm-up: a worker that already ran a trial of this sweep (as every worker but
            # for its first trial has), of the cheapest cell and the same rounds, so what a
            # worker keeps per seed (the reference controllers' flights on the episodes of
            # the last evaluation, `envs.evaluate`) is as in a sweep: flown once per worker.
            first = by_cell[cells[0]]
            sweep.execute_trial(first.base, [*first.overrides, *extra], f"{d}/warm")
            for i, cell in enumerate(cells):
                t = by_cell[cell]
                for k in keys:
                    part[k], calls[k] = 0.0, 0
                c0 = time.thread_time()
                res = sweep.execute_trial(t.base, [*t.overrides, *extra], f"{d}/t{i}")
                raw = time.thread_time() - c0
                if res["status"] != "ok":
                    raise SystemExit(f"bench: trial {t.id} failed: {res.get('error')}")
                probe = sum(calls.values()) * probe_extra
                cpu = raw - probe
                # What a probe's window holds of the probe itself is not its key's either.
                own = {k: max(0.0, part[k] - calls[k] * probe_inside) for k in keys}
                for k, v in (("cpu", cpu), ("cpu_raw", raw), ("probe", probe),
                             ("study_raw", part["env"] + part["update"]),
                             *((k, own[k]) for k in keys)):
                    sums[k] += v
                out["cells"].append({
                    "K": cell[0], "b": cell[1], "replay": cell[2], "cpu_s": round(cpu, 3),
                    **{f"{k}_s": round(v, 3) for k, v in own.items()},
                    "probe_s": round(probe, 3), "probed_calls": sum(calls.values()),
                    "overhead_share": round(1 - (own["env"] + own["update"]) / cpu, 3)})
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
    out["trial_overhead_share"] = round(1 - (sums["env"] + sums["update"]) / sums["cpu"], 3)
    # Without the correction (the figure as printed before the twelfth session): the probes'
    # cost counted as the trial's, and what their windows hold of it as the study's.
    out["trial_overhead_share_raw"] = round(1 - sums["study_raw"] / sums["cpu_raw"], 3)
    out["trial_eval_share"] = round(sums["eval"] / sums["cpu"], 3)
    out["trial_diag_share"] = round(sums["diag"] / sums["cpu"], 3)
    out["probe_s"] = round(sums["probe"], 3)
    out["probe_us_per_call"] = round(1e6 * probe_extra, 3)
    out["trial_rounds"] = int(spec_mod.trial_config(first.base, [*first.overrides, *extra]).run.rounds)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 trials of 6 rounds (< 1 min)")
    ap.add_argument("--ray", action="store_true",
                    help="also ray_overhead: the sweep on a two-node Ray cluster started here")
    ap.add_argument("--ray-only", action="store_true",
                    help="only ray_overhead (skip the local-engine figures)")
    ap.add_argument("--trial-only", action="store_true", help="only trial_overhead_share")
    args = ap.parse_args(argv)
    args.ray = args.ray or args.ray_only
    trial = {}
    if not args.ray_only:
        trial = trial_overhead(QUICK_CELLS if args.quick else FULL_CELLS, 10 if args.quick else None)
        for c in trial["cells"]:
            print(f"paper_slice K={c['K']} b={c['b']} {c['replay']}: {c['cpu_s']} CPU-s, env steps "
                  f"{c['env_s']} s, updates {c['update_s']} s, evaluation {c['eval_s']} s, "
                  f"diagnostics {c['diag_s']} s -> overhead share {c['overhead_share']}")
        if args.trial_only:
            print(json.dumps(trial))
            return 0
    seeds, rounds = ([0, 1], 6) if args.quick else ([0, 1, 2, 3], 12)
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        s = _spec(tmp, seeds, rounds)
        n = len(s.trials())
        ray_res, res = {}, {"trials": n, "rounds": rounds, "cores": cores}
        if not args.ray_only:
            hand = by_hand(s, tmp / "hand")
            one, _ = timed_sweep(s, tmp / "one", 1)
            wall, cpu = timed_sweep(s, tmp / "par", cores)
            res |= {"trials_per_min": round(60.0 * n / wall, 2),
                    "cpu_utilisation": round(cpu / (wall * cores), 3),
                    "overhead": round(one / hand - 1.0, 3),
                    "by_hand_s": round(hand, 2), "sweep_1_worker_s": round(one, 2),
                    "sweep_parallel_s": round(wall, 2)}
            print(f"{n} trials: by hand {hand:.1f} s, sweep 1 worker {one:.1f} s, "
                  f"{cores} workers {wall:.1f} s")
        if args.ray:
            hand2 = by_hand(s, tmp / "hand2", parallel=2)
            ray_wall = ray_sweep(s, tmp)
            ray_res = {"ray_overhead": round(ray_wall / hand2 - 1.0, 3),
                       "by_hand_2_parallel_s": round(hand2, 2), "sweep_ray_2_nodes_s": round(ray_wall, 2)}
    res |= {**ray_res, **trial, "load_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
