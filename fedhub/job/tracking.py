"""Experiment tracking: per-round scalars to TensorBoard (or another backend) through one hook.

A backend is a `Tracker`: `log_round(report)` after every completed round (a
`fedhub.job.driver.RoundReport`) and `close()` at the end. `from_config(cfg, run_dir)` builds the ones
the config enables (`logging.tensorboard: true`, ...); `fedhub up` and `fedhub.train` pass them to
`fedhub.job.driver.train(..., trackers=...)` and close them afterwards. Adding a backend (MLflow, W&B) is
one class with those two methods, registered under the name of its `logging.<name>` switch: it
logs `round_scalars(report)`, the same tags as TensorBoard.

Tags (step = rounds completed, i.e. the 1-based round number people see):

    charts/success_rate   greedy test success (evaluation rounds only), charts/random_baseline
    charts/ucr            UCR, mean over clusters; charts/ucr/cluster_<c> per cluster
    charts/ker, charts/ktc  diagnostic rounds only; charts/epsilon, charts/budget_used
    charts/round_time_s   wall time of the round
    losses/td_loss        mean over clusters that learned; losses/td_loss/cluster_<c>
    energy/<term>_j       this round's energy over all clusters, per term fly/train/comm/agg/total
    energy/cumulative_total_j
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from fedhub.protocol import names

ENERGY_TERMS = (*names.ENERGY_TERMS, "total")


class TrackingError(RuntimeError):
    """A tracking backend cannot run (e.g. its package is missing); the message says the fix."""


class Tracker(Protocol):
    """What the driver calls: once per completed round, and once at the end."""

    def log_round(self, report: Any) -> None: ...

    def close(self) -> None: ...


#: Backend name (the `logging.<name>` switch) -> factory(cfg, run_dir) -> Tracker.
BACKENDS: dict[str, Callable[[Any, Path], Tracker]] = {}


def register(name: str):
    """Class decorator: make a backend available as `logging.<name>: true`."""

    def deco(factory):
        BACKENDS[name] = factory
        return factory

    return deco


def enabled(cfg) -> list[str]:
    """Names of the `logging.*` switches that are on."""
    section = getattr(cfg, "logging", None)
    if section is None:
        return []
    return [n for n in type(section).model_fields if getattr(section, n) is True]


def check(cfg) -> None:
    """Raise `TrackingError` if an enabled backend is unknown or its package is missing; call it
    before creating a run dir (nothing is written)."""
    for name in enabled(cfg):
        if name not in BACKENDS:
            raise TrackingError(f"logging.{name}: no {name} backend in this fedhub (available: "
                                f"{', '.join(sorted(BACKENDS))})")
        checker = getattr(BACKENDS[name], "check_available", None)
        if checker is not None:
            checker()


def from_config(cfg, run_dir: str | os.PathLike) -> list[Tracker]:
    """The trackers the config enables, for `run_dir` (they write nothing before the first round)."""
    check(cfg)
    return [BACKENDS[name](cfg, Path(run_dir)) for name in enabled(cfg)]


# ---------------------------------------------------------------------------------------------
# What every backend logs
# ---------------------------------------------------------------------------------------------


def _num(x) -> float | None:
    if x is None or isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _mean(xs) -> float | None:
    xs = [v for v in (_num(x) for x in xs) if v is not None]
    return sum(xs) / len(xs) if xs else None


def round_scalars(report) -> dict[str, float]:
    """The tagged scalars of one round (missing values, e.g. success outside evaluation rounds,
    are left out rather than logged as 0)."""
    g, rows = report.global_row, report.cluster_rows
    out: dict[str, float | None] = {
        "charts/success_rate": _num(g.get("success_rate")),
        "charts/random_baseline": _num(g.get("random_baseline")),
        "charts/ucr": _mean(r.get("ucr") for r in rows),
        "charts/ker": _num(g.get("ker")),
        "charts/ktc": _num(g.get("ktc")),
        "charts/epsilon": _num(g.get("epsilon")),
        "charts/budget_used": _num(sum(int(r.get("budget_used") or 0) for r in rows)),
        "charts/round_time_s": _num(g.get("round_time_s")),
        "losses/td_loss": _mean(r.get("td_loss") for r in rows),
    }
    for r in rows:
        c = r.get("cluster")
        out[f"charts/ucr/cluster_{c}"] = _num(r.get("ucr"))
        out[f"losses/td_loss/cluster_{c}"] = _num(r.get("td_loss"))
    for term in ENERGY_TERMS:
        out[f"energy/{term}_j"] = _num(sum(float((r.get("energy") or {}).get(term, 0.0)) for r in rows))
    out["energy/cumulative_total_j"] = _num((g.get("energy_total") or {}).get("total"))
    return {k: v for k, v in out.items() if v is not None}


def hparams(cfg) -> dict[str, int | float | str | bool]:
    """The config flattened to `section.field` scalars (lists as text), for the hparams view."""
    from fedhub import config as config_mod

    flat: dict[str, int | float | str | bool] = {}

    def walk(prefix: str, node) -> None:
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and k != "params":
                walk(key + ".", v)
            elif isinstance(v, bool | int | float | str):
                flat[key] = v
            else:
                flat[key] = str(v)

    walk("", config_mod.to_dict(cfg))
    for name in ("tensorboard", "mlflow", "wandb"):
        flat.pop(f"logging.{name}", None)
    return flat


# ---------------------------------------------------------------------------------------------
# TensorBoard
# ---------------------------------------------------------------------------------------------

_TB_MISSING = ("logging.tensorboard needs the tensorboard package: pip install 'fedhub[tensorboard]' "
               "(or pip install tensorboard), or turn it off with --set logging.tensorboard=false")


@register("tensorboard")
class TensorBoardTracker:
    """Event files in RUN_DIR/tensorboard/ (`tensorboard --logdir runs` shows every run)."""

    METRICS = ("charts/success_rate", "charts/ucr", "losses/td_loss", "energy/total_j")

    def __init__(self, cfg, run_dir: Path):
        self.check_available()
        self.cfg = cfg
        self.log_dir = Path(run_dir) / "tensorboard"
        self.writer = None

    @staticmethod
    def check_available() -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        except ImportError:
            raise TrackingError(_TB_MISSING) from None

    def _open(self, step: int) -> None:
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams as tb_hparams

        from fedhub import config as config_mod

        # purge_step: on --resume, events a crashed or stopped session wrote after the checkpoint
        # we resume from are hidden (the rounds are run again), as metrics.jsonl is truncated.
        self.writer = SummaryWriter(str(self.log_dir), purge_step=step)
        # hparams into this run's own event file (SummaryWriter.add_hparams would start a second
        # run in a sub-folder); the metric tags link the hparams table to the scalar charts.
        for summary in tb_hparams(hparams(self.cfg), dict.fromkeys(self.METRICS, 0.0)):
            self.writer.file_writer.add_summary(summary)
        self.writer.add_text("config", "```yaml\n" + config_mod.dump(self.cfg) + "```", step)

    def log_round(self, report) -> None:
        step = int(report.round) + 1
        if self.writer is None:
            self._open(step)
        for tag, value in round_scalars(report).items():
            self.writer.add_scalar(tag, value, step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


# ---------------------------------------------------------------------------------------------
# Weights & Biases
# ---------------------------------------------------------------------------------------------

_WANDB_MISSING = ("logging.wandb needs the wandb package: pip install 'fedhub[wandb]' (or pip "
                  "install wandb), or turn it off with --set logging.wandb=false")


_WANDB_NO_LOGIN = ("logging.wandb: no W&B login here (no WANDB_API_KEY, no netrc entry for its "
                   "host): run `wandb login`, or log offline with WANDB_MODE=offline (`wandb sync` "
                   "uploads it later), or turn it off with --set logging.wandb=false")


def wandb_can_log() -> bool:
    """Can wandb.init start without asking for a key? Offline or disabled modes need none; online
    needs WANDB_API_KEY or the netrc entry `wandb login` writes (checked before any actor starts:
    wandb itself says so only once the run has begun)."""
    import netrc
    from urllib.parse import urlparse

    if os.environ.get("WANDB_MODE", "").strip().lower() in ("offline", "disabled", "dryrun"):
        return True
    if os.environ.get("WANDB_API_KEY"):
        return True
    for settings in (Path.home() / ".config" / "wandb" / "settings", Path("wandb") / "settings"):
        try:
            text = settings.read_text()
        except OSError:
            continue
        if any(line.replace(" ", "").lower() in ("mode=offline", "mode=disabled")
               for line in text.splitlines()):
            return True  # `wandb offline` / `wandb disabled`
    host = urlparse(os.environ.get("WANDB_BASE_URL") or "https://api.wandb.ai").hostname
    try:
        return netrc.netrc(os.environ.get("NETRC")).authenticators(host or "") is not None
    except (OSError, netrc.NetrcParseError):
        return False


@register("wandb")
class WandbTracker:
    """A W&B run per session, files under RUN_DIR/wandb/ (project `fedhub`, the run's name, the
    flattened config). Online or offline as wandb is set up: `WANDB_MODE=offline` keeps it local
    (`wandb sync RUN_DIR/wandb/offline-run-*` uploads it later)."""

    def __init__(self, cfg, run_dir: Path):
        self.check_available()
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.run = None

    @staticmethod
    def check_available() -> None:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise TrackingError(_WANDB_MISSING) from None
        if not wandb_can_log():
            raise TrackingError(_WANDB_NO_LOGIN)

    def _open(self) -> None:
        import wandb

        # console="off": wandb must not wrap stdout (the live monitor and `fedhub up`'s lines
        # own it); silent: its banner would land on the monitor's screen.
        self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "fedhub"),
                              name=self.cfg.run.name or self.run_dir.name, group=self.run_dir.name,
                              dir=str(self.run_dir), config=hparams(self.cfg), reinit="create_new",
                              settings=wandb.Settings(console="off", silent=True))
        # Rounds, not wandb's own counter, are the x axis (a resumed session starts past 1).
        self.run.define_metric("round")
        self.run.define_metric("*", step_metric="round")

    def log_round(self, report) -> None:
        if self.run is None:
            self._open()
        self.run.log({"round": int(report.round) + 1, **round_scalars(report)})

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None
