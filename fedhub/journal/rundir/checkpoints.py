"""Checkpoint folders of a run dir, the per-round `state/` generations, manifests, the global
model's files, the driver's state and `latest.json`: every one committed as a generation
(`fedhub.journal.generations`), never file by file."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from fedhub.journal import generations
from fedhub.journal.rundir.files import atomic_write_json, dumps, read_json
from fedhub.journal.rundir.rows import (
    CHECKPOINTS,
    CONFIG,
    DRIVER,
    GLOBAL_NPZ,
    GLOBAL_STATE,
    LATEST,
    MANIFEST,
    REPLAY,
    STATE,
    PathLike,
    RunDirError,
    numbered,
)

#: Generations of `state/` kept: the current one and the one before it.
STATE_KEPT = 2

# ---- checkpoints ----------------------------------------------------------------------------

#: A checkpoint folder is `checkpoints/round-<t>` (t 0-based, six digits or more).
CHECKPOINT_PREFIX = "round-"

#: The Byzantine faults in force (`fedhub up --chaos byzantine=...`, `fedhub chaos RUN_DIR
#: byzantine`): read by the cluster heads and the server at the start of every round.
FAULTS = "faults.json"


def checkpoints_dir(run_dir: PathLike) -> Path:
    return Path(run_dir) / CHECKPOINTS


def checkpoint_dir(run_dir: PathLike, t: int) -> Path:
    return checkpoints_dir(run_dir) / f"{CHECKPOINT_PREFIX}{int(t):06d}"


def checkpoint_round(d: PathLike) -> int:
    """The (0-based) round a checkpoint folder `round-<t>` holds (ValueError for another name)."""
    t = numbered(Path(d).name, CHECKPOINT_PREFIX)
    if t is None:
        raise ValueError(f"{d}: not a checkpoint folder name (round-<t>)")
    return t


def replay_dir(run_dir: PathLike, cluster: int) -> Path:
    """Cluster c's experience log and snapshots (`replay/c<c>/`)."""
    return Path(run_dir) / REPLAY / f"c{int(cluster)}"


def state_dir(run_dir: PathLike) -> Path:
    return Path(run_dir) / STATE


# ---- manifests: what "complete" means for a folder of files ----------------------------------


def write_manifest(d: PathLike, names: Iterable[str]) -> None:
    """Record the size and sha256 of each named file of `d` in `d/manifest.json` (atomic,
    fsynced). Only for folders built by hand (tests); durable folders are committed whole by
    `fedhub.journal.generations`, which writes their manifest itself."""
    d = Path(d)
    generations.commit_file(d / MANIFEST, generations.manifest_of(d, names), thing="manifest")


check_manifest = generations.check_manifest


# ---- the global model's files ---------------------------------------------------------------


def _npz_writer(arrays: dict, compressed: bool = False):
    import numpy as np

    def write(f) -> None:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    return write


def _global_files(theta: dict, target: dict, state: dict, strategy: dict | None = None,
                  moments: dict | None = None) -> dict:
    """θ and the target (`theta/<name>`, `target/<name>`; a stateful strategy's arrays as
    `strategy/<name>`, a federated optimiser state as `optim/<key>`) in `global.npz`, the
    server's state in `global.json`."""
    arrays = {**{f"theta/{k}": v for k, v in theta.items()},
              **{f"target/{k}": v for k, v in target.items()},
              **{f"strategy/{k}": v for k, v in (strategy or {}).items()},
              **{f"optim/{k}": v for k, v in (moments or {}).items()}}
    return {GLOBAL_NPZ: _npz_writer(arrays), GLOBAL_STATE: dumps(state, indent=None).encode()}


def state_series(run_dir: PathLike) -> generations.Series:
    """The global server's per-round commits: `state/g-<seq>/` (two kept)."""
    return generations.Series(state_dir(run_dir), "state", keep=STATE_KEPT)


def commit_state(run_dir: PathLike, theta: dict, target: dict, state: dict,
                 strategy: dict | None = None, moments: dict | None = None) -> Path:
    """The server's per-round commit as a new generation of `state/` (one atomic rename)."""
    return state_series(run_dir).commit(_global_files(theta, target, state, strategy, moments),
                                        extra={"round": int(state.get("completed", -1))})


def write_global(d: PathLike, theta: dict, target: dict, state: dict,
                 strategy: dict | None = None, moments: dict | None = None) -> None:
    """θ and the target (`global.npz`, `theta/<name>`, `target/<name>`) and the server's state
    (`global.json`) as one folder generation `d` with its manifest (`fedhub.journal.generations`)."""
    d = Path(d)
    other = sorted(p.name for p in d.iterdir()) if d.is_dir() else []
    other = [n for n in other if n not in (GLOBAL_NPZ, GLOBAL_STATE, MANIFEST, DRIVER)]
    if other:  # the new generation replaces the folder whole: never one that holds more
        raise RunDirError(f"{d}: not a global-model folder (it holds {', '.join(other[:5])}); "
                          f"give an empty or new folder")
    generations.commit_dir(d, _global_files(theta, target, state, strategy, moments),
                           thing="global")


def write_checkpoint(run_dir: PathLike, t: int, theta: dict, target: dict, state: dict,
                     wall_time_s: float, keep: int, strategy: dict | None = None,
                     moments: dict | None = None) -> Path:
    """Checkpoint `round-<t>/` (the global files and `driver.json`) as one generation, then
    `latest.json`, then the oldest beyond `keep` (at least 1: the new one) removed: each step
    atomic."""
    keep = _keep(keep)
    files = _global_files(theta, target, state, strategy, moments)
    files[DRIVER] = dumps({"round": int(t), "wall_time_s": float(wall_time_s)}).encode()
    d = generations.commit_dir(checkpoint_dir(run_dir, t), files, thing="checkpoint",
                               extra={"round": int(t)})
    mark_latest(run_dir, d, t, keep)
    return d


def read_theta(path: PathLike) -> dict:
    """θ from a `global.npz` (its `theta/` arrays), or a plain .npz of Params."""
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        theta = {k[len("theta/"):]: z[k] for k in z.files if k.startswith("theta/")}
        return theta or {k: z[k] for k in z.files}


def global_round(d: PathLike) -> int | None:
    """The last completed round a complete global-model folder holds (None: incomplete)."""
    if check_manifest(d):
        return None
    state = read_json(Path(d) / GLOBAL_STATE)
    try:
        return int(state["completed"])
    except (TypeError, KeyError, ValueError):
        return None


def global_folders(run_dir: PathLike) -> list[Path]:
    """Every global-model folder of a run: the generations of `state/` (and a `state/` of the
    older one-folder layout), then the checkpoints."""
    sd = state_dir(run_dir)
    legacy = [sd] if (sd / MANIFEST).exists() else []
    return [*legacy, *(p for _s, p in state_series(run_dir).generations()),
            *list_checkpoints(run_dir)]


def stored_identity(d: PathLike) -> str | None:
    """The identity a global-model folder's server state carries (`rundir.identity`), or None
    (none kept, or its state cannot be read)."""
    state = read_json(Path(d) / GLOBAL_STATE)
    theirs = state.get("config_digest") if isinstance(state, dict) else None
    return theirs if isinstance(theirs, str) else None


def _foreign(d: Path, digest: str | None) -> str | None:
    """Why a complete global-model folder is not this run's (its server state names another
    identity, `rundir.identity`: the config digest and the run's id), or None. A folder without
    one (written before digests were kept) is taken as the run's."""
    if digest is None:
        return None
    theirs = stored_identity(d)
    if theirs is None or theirs == digest:
        return None
    return (f"made by another run or config (identity {theirs}; this run's is {digest}: its "
            f"{CONFIG}'s digest and its run-id): copied from another run, or {CONFIG} was edited")


def newest_global(run_dir: PathLike, digest: str | None = None,
                  upto: int | None = None) -> Path | None:
    """Where a (re)started global server continues from: the complete folder, of the per-round
    commits in `state/` and the checkpoints, that holds the latest round (None: nothing);
    with `digest` (the run's `study_digest`), only a folder made with that config; with `upto`,
    the latest round <= upto."""
    best: tuple[int, Path] | None = None
    for d in global_folders(run_dir):
        r = global_round(d) if d.is_dir() else None
        if (r is not None and (upto is None or r <= upto) and (best is None or r > best[0])
                and _foreign(d, digest) is None):
            best = (r, d)
    return None if best is None else best[1]


def damaged_globals(run_dir: PathLike, digest: str | None = None) -> list[str]:
    """Problems of every global-model folder of a run that is not complete, or (with `digest`)
    not made with the run's config (for error messages and `fedhub verify`)."""
    out = []
    for d in global_folders(run_dir):
        if d.is_dir():
            problems = check_manifest(d)
            out += [f"{d}: {p}" for p in problems]
            why = None if problems else _foreign(d, digest)
            if why:
                out.append(f"{d}: {why}")
    return out


def read_global(d: PathLike, check: bool = True) -> tuple[dict, dict, dict]:
    """(θ, target, server state) written by `write_global`; `RunDirError` names a damaged file."""
    import numpy as np

    d = Path(d)
    if check:
        problems = check_manifest(d)
        if problems:
            raise RunDirError(f"{d}: incomplete or damaged: {'; '.join(problems)}")
    try:
        with np.load(d / GLOBAL_NPZ, allow_pickle=False) as z:
            theta = {k[6:]: z[k] for k in z.files if k.startswith("theta/")}
            target = {k[7:]: z[k] for k in z.files if k.startswith("target/")}
        state = json.loads((d / GLOBAL_STATE).read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"{d}: cannot read the global model: {exc}") from None
    return theta, target, state


def read_strategy_state(d: PathLike) -> dict:
    """The global strategy's arrays that `write_global` stored ({} if none)."""
    return _read_group(d, "strategy/")


def read_moments(d: PathLike) -> dict:
    """The federated optimiser state that `write_global` stored ({} if none)."""
    return _read_group(d, "optim/")


def _read_group(d: PathLike, prefix: str) -> dict:
    import numpy as np

    with np.load(Path(d) / GLOBAL_NPZ, allow_pickle=False) as z:
        return {k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)}


def list_checkpoints(run_dir: PathLike) -> list[Path]:
    """The checkpoint folders of a run, oldest first (only `round-<t>` names: a copy such as
    `round-000007.bak` is no checkpoint; `stray_checkpoints` names them)."""
    return [p for _t, p in numbered_in(checkpoints_dir(run_dir), CHECKPOINT_PREFIX)]


def numbered_in(directory: PathLike, prefix: str) -> list[tuple[int, Path]]:
    """(t, path) of the entries `<prefix><t>` of `directory` (`numbered`), by t: checkpoints,
    a cluster's snapshots."""
    found = [(numbered(p.name, prefix), p) for p in Path(directory).glob(f"{prefix}*")]
    return sorted((t, p) for t, p in found if t is not None)


def stray_checkpoints(run_dir: PathLike) -> list[Path]:
    """Entries of `checkpoints/` that are not checkpoint folders (ignored by every reader)."""
    try:
        entries = list(checkpoints_dir(run_dir).iterdir())
    except OSError:  # none, or it cannot be listed (`fedhub verify` names that itself)
        return []
    return sorted(p for p in entries if not p.name.startswith(".") and p.name != LATEST
                  and not (p.is_dir() and numbered(p.name, CHECKPOINT_PREFIX) is not None))


def latest_checkpoint(run_dir: PathLike) -> Path | None:
    """The folder of the newest complete checkpoint: the newest whose files match its manifest
    (`latest.json` only says which was written last), or None."""
    for d in reversed(list_checkpoints(run_dir)):
        if d.is_dir() and not check_manifest(d):
            return d
    return None


def write_driver_state(d: PathLike, t: int, wall_time_s: float) -> None:
    """`driver.json` of a hand-built folder (tests); checkpoints get it from `write_checkpoint`."""
    atomic_write_json(Path(d) / DRIVER, {"round": int(t), "wall_time_s": float(wall_time_s)},
                      fsync=True)


def read_driver_state(d: PathLike) -> dict[str, Any]:
    rec = read_json(Path(d) / DRIVER)
    if not isinstance(rec, dict):
        raise RunDirError(f"checkpoint {d} has no readable {DRIVER}")
    return rec


def _keep(keep) -> int:
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"checkpoints to keep must be an integer >= 1, got {keep!r}")
    return keep


def mark_latest(run_dir: PathLike, d: PathLike, t: int, keep: int) -> None:
    """Name `d` the newest complete checkpoint (written last), then drop all but `keep` (>= 1)."""
    keep = _keep(keep)
    generations.commit_file(checkpoints_dir(run_dir) / LATEST,
                            dumps({"round": int(t), "dir": Path(d).name}).encode(), thing="latest")
    for old in list_checkpoints(run_dir)[:-keep]:
        generations.remove(old)
    generations.crash_point("checkpoint/prune")


# ---- can this run dir be continued? (the driver's resume and `fedhub verify` ask the same) ----


def resume_check(run_dir: PathLike, rounds_total: int, digest: str | None = None) -> dict[str, Any]:
    """Where a run continues: the newest complete global state (a `state/` generation or a
    checkpoint; with `digest`, one made with the run's config) and the rows already written.
    Raises `RunDirError` naming the damaged files when the run dir has progress that cannot be
    continued; `finished` says nothing is left to do."""
    from fedhub.journal.rundir.files import last_row
    from fedhub.journal.rundir.rows import METRICS

    run_dir = Path(run_dir)
    src = newest_global(run_dir, digest)
    completed = global_round(src) if src is not None else -1
    last = last_row(run_dir / METRICS, "global")
    rows_done = int(last["round"]) if last else -1
    damaged = damaged_globals(run_dir, digest)
    if src is None and (rows_done >= 0 or damaged):
        why = damaged or ["no global state was ever committed"]
        raise RunDirError(f"cannot resume {str(run_dir)!r}: it has {rows_done + 1} rounds of rows "
                          f"but no complete global state to continue from: {'; '.join(why)}")
    if rows_done < completed - 1:
        # A crash leaves at most the round in flight without rows: this is damage, or a state
        # copied in. Say which folders, and the newest one the rows do reach.
        rounds = {d: global_round(d) for d in global_folders(run_dir) if d.is_dir()}
        ahead = [d for d, r in rounds.items() if r is not None and r > rows_done + 1]
        fits = newest_global(run_dir, digest, upto=rows_done + 1)
        names = ", ".join(str(d.relative_to(run_dir)) for d in ahead)
        hint = (f"; if those rows are what happened, move {names} out of the run dir and the "
                f"resume continues from {fits.relative_to(run_dir)} (round {global_round(fits) + 1})"
                if fits and ahead else "")
        raise RunDirError(f"cannot resume {str(run_dir)!r}: {METRICS} ends at round "
                          f"{rows_done + 1} but the state ({src.relative_to(run_dir)}) is at "
                          f"round {completed + 1}: rows are missing that cannot be regenerated "
                          f"({METRICS} damaged or cut), or that state is not this run's{hint}")
    return {"source": src, "completed": completed, "rows_done": rows_done,
            "finished": completed >= rounds_total - 1 and rows_done >= completed,
            "damaged": damaged}


def write_faults(run_dir: PathLike, faults: list[dict] | None) -> None:
    """Put Byzantine faults in force (a list of `fedhub.rl.strategies.Byzantine` dicts,
    atomic), or lift them all (None or an empty list)."""
    path = Path(run_dir) / FAULTS
    if not faults:
        path.unlink(missing_ok=True)
        return
    generations.commit_file(path, dumps({"byzantine": list(faults)}).encode(), thing="faults")


def read_faults(run_dir: PathLike | None) -> list[dict]:
    """The Byzantine faults in force ([] without the file, or when it cannot be read)."""
    if run_dir is None:
        return []
    try:
        data = json.loads((Path(run_dir) / FAULTS).read_text())
        return [dict(f) for f in data.get("byzantine", [])]
    except (OSError, ValueError, AttributeError, TypeError):
        return []
