"""Preparing a job, once for `fedhub up` and the Python API: the config from what was given (a
path, a built-in name, a dict or a `Config`), the session's overrides, every check that can fail
before any process starts (config, tracking backends, chaos spec, Ray), and the run dir (a new
one, or an existing one to resume, checked for a job holding it and for a state to continue).

Errors are the typed ones of the layers below (`PREPARE_ERRORS`); nothing is created before all
checks passed.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from fedhub import config as config_mod
from fedhub.job import chaos as chaos_mod
from fedhub.job import driver, tracking
from fedhub.journal import rundir


def _prepare_errors() -> tuple[type[BaseException], ...]:
    from fedhub.runtime import ray_backend

    return (config_mod.ConfigError, tracking.TrackingError, chaos_mod.ChaosError,
            ray_backend.RayMissing, rundir.RunDirLocked, rundir.RunDirError, driver.RunError,
            OSError)


#: What `prepare` raises for a job that cannot start; each message says why.
PREPARE_ERRORS = _prepare_errors()


@dataclasses.dataclass
class Job:
    """A job ready to run: its validated config and its run dir."""

    cfg: config_mod.Config
    run_dir: Path
    resume: bool = False
    #: a resumed run that has done all its rounds already (nothing to start)
    finished: bool = False


def new_run_dir(cfg: config_mod.Config, run_dir: str | os.PathLike | None = None) -> Path:
    """Create the run dir: `run_dir` if given (must be empty or absent), else
    `<runs_root>/<name>` with `-2`, `-3`, ... appended when taken."""
    if run_dir is not None:
        d = Path(run_dir)
        if d.exists() and any(d.iterdir()):
            raise driver.RunError(f"run dir {str(d)!r} exists and is not empty (use --resume to continue it)")
        return rundir.make_private_dir(d)  # the run's own: 0700
    root = Path(cfg.run.runs_root)
    root.mkdir(parents=True, exist_ok=True)
    base = cfg.run.name or "run"
    for i in range(1, 10_000):
        d = root / (base if i == 1 else f"{base}-{i}")
        try:
            d.mkdir(mode=rundir.DIR_MODE)
            return rundir.make_private_dir(d)
        except FileExistsError:
            continue
    raise driver.RunError(f"no free run dir name under {str(root)!r} for {base!r}")


def session_overrides(overrides: Sequence[str] = (), *, rounds: int | None = None,
                      seed: int | None = None, mode: str | None = None,
                      tensorboard: bool | None = None, ray_address: str | None = None) -> list[str]:
    """`a.b=c` overrides of this session: the given ones, then the shortcuts (`--rounds`, ...)."""
    out = list(overrides)
    if rounds is not None:
        out.append(f"run.rounds={int(rounds)}")
    if seed is not None:
        out.append(f"run.seed={int(seed)}")
    if mode is not None:
        out.append(f"runtime.mode={mode}")
    if tensorboard is not None:
        out.append(f"logging.tensorboard={'true' if tensorboard else 'false'}")
    if ray_address is not None:
        out.append(f"runtime.ray_address={ray_address}")
    return out


def resolve_config(config: Any, overrides: Sequence[str] = ()) -> config_mod.Config:
    """A validated `Config` from a path, a built-in name, a dict or a Config (plus `a.b=c`)."""
    if isinstance(config, config_mod.Config):
        data = config_mod.to_dict(config)
        return config_mod.from_dict(config_mod.apply_overrides(data, list(overrides)))
    if isinstance(config, dict):
        cfg = config_mod.from_dict(config_mod.apply_overrides(config, list(overrides)))
        cfg.run.name = cfg.run.name or "run"
        return cfg
    if isinstance(config, str | os.PathLike):
        return config_mod.load(config_mod.resolve(config), list(overrides))
    raise TypeError(f"config must be a path, a built-in name, a dict or a fedhub.config.Config, "
                    f"got {type(config).__name__}")


def check_job(cfg: config_mod.Config, chaos: str | None = None) -> None:
    """Everything about the job that can be wrong before a process starts, besides the config."""
    tracking.check(cfg)
    if chaos:
        chaos_mod.parse(chaos, cfg.topology.clusters)
    if cfg.runtime.mode == "ray":
        from fedhub.runtime import ray_backend

        ray_backend.require_ray()
    if cfg.runtime.mode == "process" and cfg.runtime.curve_keys is not None:
        from fedhub.runtime import keys

        try:
            keys.load_keys(cfg.runtime.curve_keys)
        except FileNotFoundError as exc:  # before the run dir is made, not at the actors' start
            raise config_mod.ConfigError("runtime.curve_keys", str(exc)) from None


def prepare(config: Any = None, *, run_dir: str | os.PathLike | None = None, resume: bool = False,
            overrides: Sequence[str] = (), chaos: str | None = None,
            check: Callable[[config_mod.Config], None] | None = None) -> Job:
    """The job for `config` (or, with `resume`, for the run in `run_dir`, whose config is used
    with `overrides` on top). `check(cfg)`: the caller's own check, run with the others before
    anything is created. Raises one of `PREPARE_ERRORS` (or what `check` raises)."""
    if resume:
        rd = rundir.RunDir(run_dir) if run_dir is not None else None
        if rd is None or not rd.is_run_dir():
            raise driver.RunError(f"{run_dir} is not a run dir (no {rundir.CONFIG})")
        cfg = resolve_config(rd.config_path, overrides)
    else:
        cfg = resolve_config(config, overrides)
    check_job(cfg, chaos)
    if check is not None:
        check(cfg)
    if resume:
        path = Path(run_dir)
        with rundir.RunDirLock(path):  # a job in this run dir: say so before anything
            point = driver.resume_point(cfg, path)
        return Job(cfg, path, resume=True, finished=bool(point["finished"]))
    return Job(cfg, new_run_dir(cfg, run_dir))
