"""Benchmark of fedhub's allocator setting (`fedhub.runtime.allocator`): one sweep trial, run in
a fresh process with the setting and with `FEDHUB_MALLOC=system` (glibc's defaults), in turn.

Each pair runs the same `configs/sweeps/paper_slice.yaml` cell (`sweep.execute_trial`, local mode,
as a sweep worker runs it) twice, tuned and untuned, alternating which goes first; the child's
wall time, CPU time (user + system), minor page faults and peak RSS come from the operating
system's accounting of the finished child (`os.wait4`). Figures: `allocator_wall_ratio` and
`allocator_cpu_ratio` (medians over the pairs of tuned / untuned), the faults and peak RSS of
both, and whether the trials' results were equal (they must be: the allocator changes no number;
the trials charge training energy by FLOPs, so no figure of the row depends on time).
`--quick`: the K = 64, b = 8 cell, 2 pairs (< 1 min); full: K = 64, b = 256, 5 pairs.
Prints one JSON object as the last line.

    .venv/bin/python ops/bench/allocator.py [--quick] [--pairs N] [--cell K,b,replay]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CHILD = """
import json, os, sys, tempfile
from pathlib import Path
from fedhub.study import spec as spec_mod, sweep
K, b, kind = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
spec = spec_mod.load_spec(Path(sys.argv[4]))
for t in spec.trials():
    o = dict(x.split("=", 1) for x in t.overrides)
    if (int(o["protocol.K"]), int(o["protocol.b"]), o["replay.kind"]) == (K, b, kind):
        break
else:
    raise SystemExit(f"no cell K={K} b={b} {kind} in the spec")
with tempfile.TemporaryDirectory() as d:
    # Training energy by FLOPs, not by the measured time, so the two rows must be equal.
    r = sweep.execute_trial(t.base, [*t.overrides, "energy.train_model=flops"], f"{d}/t")
if r["status"] != "ok":
    raise SystemExit(r["error"])
row = {k: v for k, v in r["row"].items() if k not in ("wall_s", "cpu_s")}
print(json.dumps(row, sort_keys=True, default=str))
"""


def run_child(cell: tuple[int, int, str], tuned: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "FEDHUB_MALLOC"}
    env.setdefault("OMP_NUM_THREADS", "1")
    if not tuned:
        env["FEDHUB_MALLOC"] = "system"
    spec = ROOT / "configs" / "sweeps" / "paper_slice.yaml"
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-c", CHILD, *map(str, cell), str(spec)],
                             stdout=out, stderr=err, env=env, cwd=ROOT)
        _, status, ru = os.wait4(p.pid, 0)  # the child's own accounting (Popen would lose it)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            err.seek(0)
            raise SystemExit(f"bench: the trial failed ({p.returncode}): {err.read()[-2000:]}")
        out.seek(0)
        row = out.read().strip().splitlines()[-1]
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "sys_s": ru.ru_stime,
            "minflt": ru.ru_minflt, "peak_mib": ru.ru_maxrss / 1024, "row": row}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="K=64, b=8, 2 pairs (< 1 min)")
    ap.add_argument("--pairs", type=int, default=None, help="pairs of runs (default 2 quick, 5 full)")
    ap.add_argument("--cell", default=None, help="K,b,replay of a paper_slice cell")
    args = ap.parse_args(argv)
    k, b, kind = (args.cell or ("64,8,per" if args.quick else "64,256,uniform")).split(",")
    cell = (int(k), int(b), kind)
    pairs = args.pairs or (2 if args.quick else 5)
    runs: dict[bool, list[dict]] = {True: [], False: []}
    for i in range(pairs):
        for tuned in ((True, False) if i % 2 == 0 else (False, True)):
            r = run_child(cell, tuned)
            runs[tuned].append(r)
            print(f"pair {i + 1}: {'tuned  ' if tuned else 'untuned'} wall {r['wall_s']:6.2f} s, "
                  f"CPU {r['cpu_s']:6.2f} s (kernel {r['sys_s']:5.2f}), {r['minflt']:>9,} minor "
                  f"faults, peak {r['peak_mib']:.0f} MiB", flush=True)

    def med(tuned: bool, key: str) -> float:
        return statistics.median(r[key] for r in runs[tuned])

    ratio = {key: statistics.median(a[key] / u[key] for a, u in zip(runs[True], runs[False], strict=True))
             for key in ("wall_s", "cpu_s")}
    result = {"bench": "allocator", "cell": {"K": cell[0], "b": cell[1], "replay": cell[2]},
              "pairs": pairs, "allocator_wall_ratio": round(ratio["wall_s"], 4),
              "allocator_cpu_ratio": round(ratio["cpu_s"], 4),
              "minflt_tuned": int(med(True, "minflt")), "minflt_untuned": int(med(False, "minflt")),
              "kernel_s_tuned": round(med(True, "sys_s"), 3), "kernel_s_untuned": round(med(False, "sys_s"), 3),
              "peak_mib_tuned": round(med(True, "peak_mib"), 1),
              "peak_mib_untuned": round(med(False, "peak_mib"), 1),
              "results_equal": len({r["row"] for rs in runs.values() for r in rs}) == 1,
              "loadavg_1m": round(os.getloadavg()[0], 2)}
    print(f"tuned / untuned: wall {ratio['wall_s']:.3f}, CPU {ratio['cpu_s']:.3f}; results "
          f"{'equal' if result['results_equal'] else 'DIFFER'}", flush=True)
    print(json.dumps(result))
    return 0 if result["results_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
