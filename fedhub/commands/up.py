"""`fedhub up CONFIG [...]` / `fedhub up --resume RUN_DIR`: run a whole EC-HFRL training job.

Everything is validated before anything starts: a bad config exits with code 2 and a message
naming the field, leaving no run dir and no process behind. Ctrl-C or SIGTERM (or 'q' in the
live monitor) stops gracefully: the round in flight finishes, a checkpoint is written, every
actor is stopped; a second Ctrl-C abandons the round.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

HELP = "run a training job (EC-HFRL actors as OS processes) from a config"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", help="YAML config file (omit with --resume)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set protocol.K=32 (repeatable)")
    parser.add_argument("--rounds", type=int, help="override run.rounds")
    parser.add_argument("--mode", choices=("process", "local", "ray"), help="override runtime.mode")
    parser.add_argument("--ray-address", metavar="auto|HOST:PORT",
                        help="ray mode: join this Ray cluster (default: start a local one)")
    parser.add_argument("--no-tui", action="store_true",
                        help="print one progress line per round instead of the live monitor")
    parser.add_argument("--run-dir", help="run directory (default: <run.runs_root>/<run.name>)")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue a run from its last checkpoint (its config.yaml is used)")


def _fail(msg: str) -> int:
    print(f"fedhub up: {msg}", file=sys.stderr)
    return 2


def progress_line(rep) -> str:
    """One concise line per round for the non-TUI output."""
    g = rep.global_row
    ucrs = [r["ucr"] for r in rep.cluster_rows if r.get("ucr") is not None]
    losses = [r["td_loss"] for r in rep.cluster_rows if r.get("td_loss") is not None]
    used = sum(r["budget_used"] for r in rep.cluster_rows)
    width = len(str(rep.rounds_total))
    parts = [f"round {rep.round + 1:>{width}}/{rep.rounds_total}"]
    sr = g.get("success_rate")
    parts.append(f"success {sr:6.1%}" if sr is not None else "success    -  ")
    parts.append(f"random {g['random_baseline']:.1%}" if g.get("random_baseline") is not None else "")
    parts.append(f"ucr {sum(ucrs) / len(ucrs):.3f}" if ucrs else "ucr   -  ")
    parts.append(f"loss {sum(losses) / len(losses):.4f}" if losses else "loss    -   ")
    parts.append(f"exp {used}")
    parts.append(f"ε {g['epsilon']:.2f}")
    parts.append(f"E {g['energy_total']['total'] / 1e3:,.1f} kJ")
    parts.append(f"{g['round_time_s']:.2f} s")
    if g.get("ker") is not None:
        parts.append(f"KER {g['ker']:+.3f}")
    n_ev = sum(1 for e in rep.events if e.get("kind") not in ("ch_rotated",))
    if n_ev:
        parts.append(f"({n_ev} event{'s' if n_ev > 1 else ''})")
    return "  ".join(p for p in parts if p)


def run(args: argparse.Namespace) -> int:
    import os

    # One BLAS thread per process, set before numpy loads here and in the forkserver (an
    # actor cannot change OpenBLAS' pool after numpy was imported; torch threads are separate).
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from fedhub import config

    overrides = list(args.overrides)
    if args.rounds is not None:
        overrides.append(f"run.rounds={args.rounds}")
    if args.mode is not None:
        overrides.append(f"runtime.mode={args.mode}")
    if args.ray_address is not None:
        overrides.append(f"runtime.ray_address={args.ray_address}")
    if args.resume:
        if args.config or args.run_dir:
            return _fail("--resume RUN_DIR takes no CONFIG or --run-dir (the run dir has its config)")
        run_dir = Path(args.resume)
        if not (run_dir / "config.yaml").is_file():
            return _fail(f"{run_dir} is not a run dir (no config.yaml)")
        config_path = run_dir / "config.yaml"
    else:
        if not args.config:
            return _fail("give a CONFIG file (or --resume RUN_DIR)")
        config_path = Path(args.config)
    try:
        cfg = config.load(config_path, overrides)
    except config.ConfigError as exc:
        return _fail(f"invalid config {config_path}: {exc}")

    if cfg.runtime.mode == "ray":
        from fedhub.runtime import ray_backend

        try:
            ray_backend.require_ray()
        except ray_backend.RayMissing as exc:
            return _fail(str(exc))

    from fedhub import run as run_mod

    if args.resume:
        run_dir = Path(args.resume)
    else:
        try:
            run_dir = run_mod.new_run_dir(cfg, args.run_dir)
        except (run_mod.RunError, OSError) as exc:
            return _fail(str(exc))

    stop = run_mod.StopSignal()
    use_tui = not args.no_tui and sys.stdout.isatty()
    monitor = None
    if use_tui:
        try:
            from fedhub import monitor
        except ImportError:
            monitor = None
        use_tui = monitor is not None and hasattr(monitor, "live_session")

    live = {}  # the monitor session, once it runs: Ctrl-C must show up on its screen too

    def on_signal(signum, frame):
        stop.request()
        what = "abandoning the round" if stop.count() > 1 else \
            "finishing the round, then checkpointing (Ctrl-C again to abandon it)"
        msg = f"{signal.Signals(signum).name}: {what}"
        if live.get("session") is not None:
            live["session"].mark_stopping(msg)
        elif not use_tui:
            print(f"fedhub up: {msg}", file=sys.stderr, flush=True)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"fedhub up: run dir {run_dir} ({cfg.runtime.mode} mode, {cfg.run.rounds} rounds)",
          flush=True)
    try:
        if use_tui:
            with monitor.live_session(run_dir) as session:
                live["session"] = session
                stop.events.append(session.stop_requested)
                summary = run_mod.train(cfg, run_dir, resume=bool(args.resume), stop=stop,
                                        log=getattr(session, "log", None))
        else:
            summary = run_mod.train(
                cfg, run_dir, resume=bool(args.resume), stop=stop,
                on_round=lambda rep: print(progress_line(rep), flush=True),
                log=lambda msg: print(f"fedhub up: {msg}", file=sys.stderr, flush=True))
    except Exception as exc:  # the job failed: the run dir says why, and it can be resumed
        print(f"fedhub up: run failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        print(f"fedhub up: the last checkpoint is kept; continue with: fedhub up --resume {run_dir}",
              file=sys.stderr)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    sr, best, base = (summary.get(k) for k in ("final_success_rate", "best_success_rate",
                                                "random_baseline"))

    def pct(x):
        return "-" if x is None else f"{x:.1%}"

    state = "stopped" if summary.get("stopped") else "finished"
    print(f"fedhub up: {state} after {summary['rounds']} rounds in {summary['wall_time_s']:.1f} s: "
          f"final success {pct(sr)}, best {pct(best)}, random baseline {pct(base)}, energy "
          f"{summary['energy_total']['total'] / 1e3:,.1f} kJ; {run_dir}/summary.json", flush=True)
    return 0
