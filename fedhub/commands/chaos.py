"""`fedhub chaos RUN_DIR kill|stop ROLE|NAME [--every S] [--count N]`: faults against a live run.

`fedhub chaos RUN_DIR byzantine MODE[:FACTOR],who=WHO` puts Byzantine updates in force from
the next round on (the grammar of `fedhub.job.chaos`, without the leading `byzantine=`, e.g.
`scale:50,who=learner:c0:1`); `fedhub chaos RUN_DIR byzantine off` lifts them.

Targets come from the run's `actors.json` (alive actors of the live supervisor); every fault
injected is appended to the run's `events.jsonl` as `fault_injected`. ROLE is one of explorer,
learner, cluster_head, global_server or `all`; anything else is an actor name.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = ("kill (SIGKILL) or freeze (SIGSTOP) actors of a live run, once or on a schedule; or "
        "make a learner or cluster send Byzantine updates")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="the run directory of a live `fedhub up`")
    parser.add_argument("action", choices=("kill", "stop", "byzantine"))
    parser.add_argument("target", help="a role (explorer, learner, cluster_head, global_server, "
                                       "all) or an actor name; for byzantine MODE[:FACTOR],"
                                       "who=WHO (e.g. scale:50,who=learner:c0:1) or off")
    parser.add_argument("--every", type=float, default=None, metavar="S",
                        help="repeat every S seconds (default: once)")
    parser.add_argument("--count", type=int, default=None, metavar="N",
                        help="stop after N faults (default: 1, or unlimited with --every)")
    parser.add_argument("--seed", type=int, default=0, help="which matching actor is picked")


def run(args: argparse.Namespace) -> int:
    from fedhub.job import chaos
    from fedhub.journal import rundir

    d = Path(args.run_dir)
    try:
        rundir.RunDir(d).require()
    except rundir.RunDirError as exc:
        print(f"fedhub chaos: {exc}", file=sys.stderr)
        return 2
    if args.action == "byzantine":
        return _byzantine(d, args.target)
    if args.every is not None and not args.every > 0:
        print("fedhub chaos: --every must be > 0 seconds", file=sys.stderr)
        return 2
    if args.count is not None and args.count < 1:
        print("fedhub chaos: --count must be >= 1", file=sys.stderr)
        return 2
    from fedhub.tools.policies import PolicyError, check_seed

    try:
        check_seed(args.seed)
    except PolicyError as exc:
        print(f"fedhub chaos: {exc}", file=sys.stderr)
        return 2
    known = _names(d)
    if known and args.target not in (*chaos.ROLES, "all", *known):
        # A name the run never had is a mistake in the command (exit 2), found before looking
        # for live actors: "no live actor" (exit 1) is the state of a run, not of the command.
        print(f"fedhub chaos: {_no_such_actor(args.target, known)}", file=sys.stderr)
        return 2
    who = "roles=all" if args.target == "all" else (
        f"roles={args.target}" if args.target in chaos.ROLES else f"names={args.target}")
    count = args.count if args.count is not None else (None if args.every else 1)
    spec = chaos.parse_spec(f"{args.action}={1.0 / (args.every or 1.0)}/s,{who},seed={args.seed}"
                            + (f",count={count}" if count else ""))
    events = rundir.JsonlWriter(d / rundir.EVENTS)

    def targets():
        try:
            rows, _, sup_alive = rundir.read_actors(d)
        except rundir.RunDirError:
            return []
        if not sup_alive:
            return []  # a dead supervisor's table: its actors are gone too
        return [chaos.Target(r["name"], rundir.actor_role(r)[0], int(r["pid"])) for r in rows
                if r.get("state") == "alive" and r.get("pid")]

    def emit(kind, **fields):
        events.write({"t": time.time(), "kind": kind, "source": "fedhub chaos", **fields})
        print(f"fedhub chaos: {fields['action']} {fields['actor']} (pid {fields['pid']})", flush=True)

    inj = chaos.Injector(spec, targets, emit)
    try:
        while not inj.done():
            if inj.step() is None:
                live = targets()
                if not live:
                    print("fedhub chaos: the run has no live actor (is it running?)",
                          file=sys.stderr)
                    return 1
                known = _names(d)
                if args.target not in (*chaos.ROLES, "all", *known):  # (its table came late)
                    print(f"fedhub chaos: {_no_such_actor(args.target, known)}",
                          file=sys.stderr)
                    return 2
                if args.every is None:
                    # Said, not ignored: nothing live to hit now (with --every, a named actor
                    # in its restart is waited for).
                    print(f"fedhub chaos: {args.target!r}: no live actor matches now; "
                          f"{_actors_and_roles(known)}", file=sys.stderr)
                    return 1
            if inj.done() or args.every is None:
                break
            time.sleep(args.every)
    except KeyboardInterrupt:
        pass
    finally:
        events.close()
    return 0


def _actors_and_roles(known: list[str]) -> str:
    from fedhub.job import chaos

    names = ", ".join(sorted(known)[:12]) + (", ..." if len(known) > 12 else "")
    return f"its actors: {names or 'none yet'} (or a role: {', '.join(chaos.ROLES)}, all)"


def _no_such_actor(target: str, known: list[str]) -> str:
    import difflib

    from fedhub.job import chaos

    near = difflib.get_close_matches(target, [*chaos.ROLES, "all", *known], n=1)
    return (f"{target!r}: the run has no actor of that name"
            + (f" (did you mean {near[0]}?)" if near else "") + f"; {_actors_and_roles(known)}")


def _names(d: Path) -> list[str]:
    """Every actor name of the run's table, whatever its state."""
    from fedhub.journal import rundir

    try:
        rows, _, _ = rundir.read_actors(d)
    except rundir.RunDirError:
        return []
    return [str(r["name"]) for r in rows if r.get("name")]


def _byzantine(d: Path, text: str) -> int:
    """Write (or with `off` remove) the run's Byzantine faults; each is an event."""
    from fedhub import config
    from fedhub.job import chaos
    from fedhub.journal import rundir

    events = rundir.JsonlWriter(d / rundir.EVENTS)
    try:
        if text == "off":
            rundir.write_faults(d, None)
            events.write({"t": time.time(), "kind": "fault_lifted", "action": "byzantine",
                          "source": "fedhub chaos"})
            print("fedhub chaos: Byzantine faults lifted", flush=True)
            return 0
        try:
            faults = chaos.parse_byzantine(f"byzantine={text}")
            clusters = config.load(d / rundir.CONFIG).topology.clusters
            for f in faults:
                if f["cluster"] >= clusters:
                    raise chaos.ChaosError(f"cluster c{f['cluster']}: the run has clusters "
                                           f"c0..c{clusters - 1}")
        except (chaos.ChaosError, config.ConfigError) as exc:
            print(f"fedhub chaos: {exc}", file=sys.stderr)
            return 2
        rundir.write_faults(d, faults)
        for f in faults:
            events.write({"t": time.time(), "kind": "fault_armed", "action": "byzantine",
                          "source": "fedhub chaos", **f})
        print(f"fedhub chaos: {len(faults)} Byzantine fault(s) in force from the next round",
              flush=True)
        return 0
    finally:
        events.close()
