"""`RunDir(path)`: a run directory read through its format, for every tool that reads one.

    rd = RunDir("runs/pd_chem")
    rd.is_run_dir()            # has a config.yaml
    cfg = rd.config()          # the resolved config, typed (fedhub.config.Config)
    rd.cluster_rows()          # [ClusterRow], rd.global_rows() [GlobalRow], rd.diagnostics()
    rd.events(), rd.actors(), rd.summary()
    rd.checkpoints(), rd.latest_checkpoint(), rd.newest_global(), rd.state_dir
    rd.replay_dir(c), rd.experience_log(c), rd.clusters()

The file names are those of `rows` (declared once); the readers are the package's own (torn
last lines tolerated, `null` for what was not measured). `RunDir` holds no cache: every call
reads the files as they are now, so it serves finished runs and live ones alike.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from fedhub.journal.rundir import checkpoints, files
from fedhub.journal.rundir import rows as names
from fedhub.journal.rundir.rows import PathLike, RunDirError


class RunDir:
    """One run directory (`runs/<name>/`), read through the run-dir format."""

    def __init__(self, path: PathLike):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __fspath__(self) -> str:
        return str(self.path)

    # -- what the folder holds ----------------------------------------------------------------
    def is_run_dir(self) -> bool:
        """A run dir is a folder with the run's resolved config in it."""
        return self.config_path.is_file()

    def require(self) -> RunDir:
        """This run dir, or `RunDirError` saying why the path is not one."""
        if not self.path.exists():
            raise RunDirError(f"{self.path}: no such run dir")
        if not self.is_run_dir():
            raise RunDirError(f"{self.path} is not a run dir (no {names.CONFIG})")
        return self

    @property
    def config_path(self) -> Path:
        return self.path / names.CONFIG

    @property
    def metrics_path(self) -> Path:
        return self.path / names.METRICS

    @property
    def diagnostics_path(self) -> Path:
        return self.path / names.DIAGNOSTICS

    @property
    def events_path(self) -> Path:
        return self.path / names.EVENTS

    @property
    def actors_path(self) -> Path:
        return self.path / names.ACTORS

    @property
    def summary_path(self) -> Path:
        return self.path / names.SUMMARY

    @property
    def state_dir(self) -> Path:
        return checkpoints.state_dir(self.path)

    @property
    def checkpoints_dir(self) -> Path:
        return checkpoints.checkpoints_dir(self.path)

    # -- the config -----------------------------------------------------------------------------
    def config(self, overrides: list[str] | tuple[str, ...] = ()):
        """The run's resolved config as a typed `fedhub.config.Config` (`ConfigError` if the
        file is not a valid config, `RunDirError` if there is none)."""
        from fedhub import config as config_mod

        self.require()
        return config_mod.load(self.config_path, list(overrides))

    # -- rows and events ------------------------------------------------------------------------
    def rows(self, kind: str | None = None) -> list[dict[str, Any]]:
        """The metrics rows as written (plain dicts), optionally of one kind."""
        return files.metrics_rows(self.path, kind)

    def cluster_rows(self) -> list[names.ClusterRow]:
        return [names.ClusterRow.from_row(r) for r in self.rows("cluster")]

    def global_rows(self) -> list[names.GlobalRow]:
        return [names.GlobalRow.from_row(r) for r in self.rows("global")]

    def diagnostics(self) -> list[names.DiagnosticsRow]:
        return [names.DiagnosticsRow.from_row(r) for r in files.read_jsonl(self.diagnostics_path)]

    def last_global_row(self) -> dict[str, Any] | None:
        """The newest global row, read from the file's end (cheap on long runs)."""
        return files.last_row(self.metrics_path, "global")

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        evs = files.read_jsonl(self.events_path)
        return evs if kind is None else [e for e in evs if e.get("kind") == kind]

    def actors(self, pid_alive: Callable[[int], bool] = files.pid_alive) -> list[dict[str, Any]]:
        return files.read_actors(self.path, pid_alive)

    def summary(self) -> dict[str, Any] | None:
        return files.read_summary(self.path)

    # -- durable state --------------------------------------------------------------------------
    def checkpoints(self) -> list[Path]:
        return checkpoints.list_checkpoints(self.path)

    def latest_checkpoint(self) -> Path | None:
        return checkpoints.latest_checkpoint(self.path)

    def newest_global(self) -> Path | None:
        """The newest complete global state (per-round commit or checkpoint), if any."""
        return checkpoints.newest_global(self.path)

    def replay_dir(self, cluster: int) -> Path:
        return checkpoints.replay_dir(self.path, cluster)

    def experience_log(self, cluster: int) -> Path:
        return self.replay_dir(cluster) / names.EXPERIENCE_LOG

    def snapshots(self, cluster: int) -> list[Path]:
        """Cluster `cluster`'s replay snapshots, oldest first."""
        return [p for _t, p in checkpoints.numbered_in(self.replay_dir(cluster),
                                                        names.SNAPSHOT_PREFIX)]

    def clusters(self) -> list[int]:
        """The clusters that have a replay folder, in numeric order."""
        root = self.path / names.REPLAY
        if not root.is_dir():
            return []
        return sorted(int(p.name[1:]) for p in root.iterdir()
                      if p.is_dir() and p.name[:1] == "c" and p.name[1:].isdigit())
