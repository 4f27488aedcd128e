"""The run directory as code: its file names, row and event types, one writer, one reader.

Every file of `runs/<name>/` is named here, and every reader and writer of the rows goes
through this package (the driver `fedhub.job.driver`, the monitor, `fedhub plot`, `fedhub ps`, the
sweep), so the format lives in one place. Layout (rounds in files are 0-based; everything
shown to people counts from 1):

    config.yaml                resolved config
    metrics.jsonl              per round one `ClusterRow` per cluster, then one `GlobalRow`
    diagnostics.jsonl          `DiagnosticsRow`: KER/KTC per cluster at diagnostic rounds
    events.jsonl, actors.json  the runtime's events and actor table (plus our event kinds)
    state/g-<seq>/             the global server's per-round commits (two generations kept):
                               global.npz, global.json, manifest.json
    checkpoints/round-<t>/     global.npz, global.json, driver.json, manifest.json
    checkpoints/latest.json    {round, dir} of the checkpoint written last
    replay/c<c>/               experience.log (fedhub.journal.explog) and snapshot-<t>/
    summary.json               `Summary`, at the end, on a graceful stop and on failure
    faults.json                Byzantine faults in force (fault injection only)
    .lock                      flock of the job that holds the run dir (its pid inside)

Every durable thing is committed as a generation (`fedhub.journal.generations`: written aside,
fsynced, made current by one rename); a folder is complete when its files match its
`manifest.json` (sizes and sha256): resume and a restarted server only ever continue from a
complete one.

JSON-lines files are append-only, one flushed line per row, `null` for anything not measured
(JSON has no NaN). Readers tolerate a torn last line (a writer mid-line or a crash). Every other
file is committed as a one-file generation (a temporary name, fsync, `os.replace`, fsync of the
folder): a reader never sees half.

The package's modules: `rows` (every file name, row and event types, the summary), `files`
(writing and reading the files, atomic writes, the actor table), `checkpoints` (checkpoint
folders, manifests, the global model's files, the driver's state), `lock` (one job per run
dir), `reader` (`RunDir`: a whole run dir read through all of these, the one way tools read
a run). Import every name from `fedhub.journal.rundir`.
"""

from __future__ import annotations

from fedhub.journal.rundir.checkpoints import (
    FAULTS,
    check_manifest,
    checkpoint_dir,
    checkpoint_round,
    checkpoints_dir,
    commit_state,
    damaged_globals,
    global_folders,
    global_round,
    latest_checkpoint,
    list_checkpoints,
    mark_latest,
    newest_global,
    numbered_in,
    read_driver_state,
    read_faults,
    read_global,
    read_moments,
    read_strategy_state,
    read_theta,
    replay_dir,
    resume_check,
    state_dir,
    state_series,
    stored_identity,
    stray_checkpoints,
    write_checkpoint,
    write_driver_state,
    write_faults,
    write_global,
    write_manifest,
)
from fedhub.journal.rundir.files import (
    JsonFile,
    JsonlTailer,
    JsonlWriter,
    actor_role,
    actor_state,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    damaged_lines,
    dumps,
    finite,
    last_row,
    metrics_rows,
    pid_alive,
    read_actors,
    read_json,
    read_jsonl,
    read_summary,
    savez_atomic,
    summary_from_metrics,
    supervisor_pid_of,
    truncate_rows,
)
from fedhub.journal.rundir.fsrules import (
    DIR_MODE,
    FILE_MODE,
    RESERVE,
    make_private_dir,
    naming_errors,
    private_opener,
    private_umask,
    release_space,
    reserve_space,
)
from fedhub.journal.rundir.identity import (
    RUN_ID,
    ensure_run_id,
    identity,
    lost_id,
    run_id,
)
from fedhub.journal.rundir.lock import (
    RunDirLock,
    RunDirLocked,
    holder,
)
from fedhub.journal.rundir.reader import RunDir
from fedhub.journal.rundir.rows import (
    ACTORS,
    CHECKPOINTS,
    CONFIG,
    DIAGNOSTICS,
    DRIVER,
    ENERGY_TERMS,
    EVENTS,
    EXPERIENCE_LOG,
    GLOBAL_NPZ,
    GLOBAL_STATE,
    LATEST,
    LEARNING_TERMS,
    LIVE_STATES,
    LOCK,
    MANIFEST,
    METRICS,
    REPLAY,
    SNAPSHOT_NPZ,
    SNAPSHOT_PREFIX,
    STALE,
    STATE,
    SUMMARY,
    ClusterRow,
    DiagnosticsRow,
    Energy,
    Event,
    GlobalRow,
    PathLike,
    RunDirError,
    Summary,
    energy,
    int_or,
    num,
    numbered,
    snapshot_name,
    summarise,
)

__all__ = [
    "RUN_ID",
    "ensure_run_id",
    "identity",
    "lost_id",
    "run_id",
    "DIR_MODE",
    "FILE_MODE",
    "RESERVE",
    "make_private_dir",
    "naming_errors",
    "private_opener",
    "private_umask",
    "release_space",
    "reserve_space",
    "ACTORS",
    "CHECKPOINTS",
    "CONFIG",
    "ClusterRow",
    "DIAGNOSTICS",
    "DRIVER",
    "DiagnosticsRow",
    "ENERGY_TERMS",
    "EVENTS",
    "EXPERIENCE_LOG",
    "Energy",
    "FAULTS",
    "Event",
    "GLOBAL_NPZ",
    "GLOBAL_STATE",
    "GlobalRow",
    "JsonFile",
    "JsonlTailer",
    "JsonlWriter",
    "LATEST",
    "LEARNING_TERMS",
    "LIVE_STATES",
    "LOCK",
    "MANIFEST",
    "METRICS",
    "PathLike",
    "REPLAY",
    "RunDir",
    "RunDirError",
    "RunDirLock",
    "RunDirLocked",
    "SNAPSHOT_PREFIX",
    "SNAPSHOT_NPZ",
    "STALE",
    "STATE",
    "SUMMARY",
    "Summary",
    "actor_role",
    "actor_state",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_manifest",
    "checkpoint_dir",
    "checkpoint_round",
    "checkpoints_dir",
    "commit_state",
    "damaged_globals",
    "dumps",
    "energy",
    "finite",
    "global_folders",
    "global_round",
    "holder",
    "int_or",
    "last_row",
    "latest_checkpoint",
    "list_checkpoints",
    "stray_checkpoints",
    "stored_identity",
    "mark_latest",
    "metrics_rows",
    "newest_global",
    "num",
    "pid_alive",
    "read_actors",
    "read_driver_state",
    "read_faults",
    "read_global",
    "read_json",
    "read_jsonl",
    "read_moments",
    "read_strategy_state",
    "read_summary",
    "read_theta",
    "replay_dir",
    "resume_check",
    "savez_atomic",
    "snapshot_name",
    "numbered",
    "numbered_in",
    "state_dir",
    "state_series",
    "summarise",
    "summary_from_metrics",
    "supervisor_pid_of",
    "truncate_rows",
    "damaged_lines",
    "write_checkpoint",
    "write_driver_state",
    "write_faults",
    "write_global",
    "write_manifest",
]
