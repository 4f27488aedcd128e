"""Trained policies in and out: the one loader behind `fedhub export|eval|render` and
`fedhub.load_policy`.

Sources `load_policy` accepts:

- a run dir (has `config.yaml`): its latest checkpoint, or the one after round `round`;
- a checkpoint dir `checkpoints/round-<t>/` or its `global.npz` (θ is the `theta/…` arrays);
- an exported `policy.pt` (a torch `state_dict` of `fedhub.rl.dqn.QNet`, read with
  `torch.load(..., weights_only=True)`) with its `policy.json` sidecar beside it;
- a plain `.npz` of Params (`l{i}.weight`, `l{i}.bias`), world unknown.

Round numbers given by people (`--round N`, `round=N`) are 1-based, "after N rounds", as the
monitor and progress lines count; checkpoint folders are 0-based: `round=N` is
`checkpoints/round-<N-1>`. The sidecar's `round` is the folder's (0-based) index.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fedhub.journal import rundir
from fedhub.rl import policy as rl_policy

FORMAT = "fedhub.policy/1"
#: The file name ending of an exported policy (`export`): the loader reads any other name but
#: .npz as one, and a .npz as Params.
EXPORT_SUFFIX = ".pt"

Params = dict[str, np.ndarray]


class PolicyError(ValueError):
    """A policy source that cannot be loaded or used as asked; the message says why."""


class Policy:
    """A greedy policy of a trained Q-network (numpy forward, no torch needed to act).

    `policy(obs)` takes what the env gives: a PettingZoo obs dict {agent: obs} -> {agent: action},
    one observation [obs_dim] -> int, or the batched API's [n, obs_dim] -> int64 [n].
    `meta` is the sidecar (architecture, spaces, world, env params, config hash, round).
    """

    def __init__(self, params: Params, meta: dict[str, Any]):
        self.params = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in params.items()}
        try:
            n = rl_policy.n_layers(self.params)
        except KeyError as exc:
            raise PolicyError(str(exc.args[0])) from None
        self.layer_sizes = [int(self.params["l0.weight"].shape[1])] + [
            int(self.params[f"l{i}.weight"].shape[0]) for i in range(n)]
        self.meta = dict(meta)

    obs_dim = property(lambda self: self.layer_sizes[0], doc="observation length the network takes")
    n_actions = property(lambda self: self.layer_sizes[-1], doc="number of discrete actions")
    world = property(lambda self: self.meta.get("world"), doc="env name it was trained in, or None")
    env_params = property(lambda self: dict(self.meta.get("env_params") or {}),
                          doc="env parameter overrides of the training run")
    world_options = property(lambda self: dict(self.meta.get("world_options") or {}),
                             doc="a third-party world's success/kappa/energy options of the run")

    def __repr__(self) -> str:
        return (f"Policy(world={self.world!r}, layers={self.layer_sizes}, "
                f"round={self.meta.get('round')!r}, source={self.meta.get('source')!r})")

    def q_values(self, obs) -> np.ndarray:
        """Q(s, ·) for [..., obs_dim] -> float32 [..., n_actions]."""
        return rl_policy.q_values(self.params, self._check(np.asarray(obs, dtype=np.float32)))

    def act(self, obs) -> np.ndarray:
        """Greedy actions for [..., obs_dim] -> int64 [...]."""
        return rl_policy.greedy(self.params, self._check(np.asarray(obs, dtype=np.float32)))

    def __call__(self, obs):
        if isinstance(obs, dict):  # PettingZoo ParallelEnv: {agent: obs}
            if not obs:
                return {}
            agents = list(obs)
            actions = self.act(np.stack([np.asarray(obs[a], dtype=np.float32) for a in agents]))
            return {a: int(x) for a, x in zip(agents, actions, strict=True)}
        actions = self.act(obs)
        return int(actions) if actions.ndim == 0 else actions

    def _check(self, obs: np.ndarray) -> np.ndarray:
        if obs.shape[-1:] != (self.obs_dim,):
            raise PolicyError(f"observation shape {obs.shape}: this policy takes [..., {self.obs_dim}]"
                              + (f" ({self.world})" if self.world else ""))
        return obs

    def check_world(self, name: str, params: dict | None = None) -> None:
        """Raise PolicyError unless the network fits the spaces of world `name` built with env
        `params` (default: the run's env.params when `name` is the run's world — e.g. SD-Fire's
        `obs_kinematics` changes obs_dim). The world is built through the registry, not looked
        up, so the check holds for any world (a third-party one too) and any parameters."""
        from fedhub.envs import registry

        if params is None:
            params = self.env_params if name == self.world else {}
        params = dict(params)
        try:
            sp = registry.spec(name, params, self.world_options if name == self.world else None)
        except registry.WorldError as exc:
            raise PolicyError(f"world {name!r}: {exc}") from None
        if (sp.obs_dim, sp.n_actions) != (self.obs_dim, self.n_actions):
            shown = ", ".join(f"{k}={v!r}" for k, v in sorted(params.items()))
            raise PolicyError(f"policy takes obs_dim {self.obs_dim} with {self.n_actions} actions; "
                              f"{name}{f' ({shown})' if shown else ''} has obs_dim {sp.obs_dim} "
                              f"with {sp.n_actions} actions")

    def make_env(self, n_uavs: int = 4, seed: int | None = None, **overrides):
        """The training world's env with its env params (plus `overrides`): a PettingZoo
        ParallelEnv of `n_uavs` for a built-in world; a third-party world's own env from its
        factory (a Gymnasium Env, or a PettingZoo ParallelEnv; `n_uavs` and `seed` unused)."""
        from fedhub import envs

        if self.world is None:
            raise PolicyError("this policy does not say its world; use fedhub.envs.make(NAME, ...)")
        return envs.make(self.world, n_uavs=n_uavs, seed=seed, **{**self.env_params, **overrides})

    def make_vec(self, n_envs: int = 1, n_uavs: int = 4, seed: int | None = None, **overrides):
        """The batched env of the training world (see `make_env`)."""
        from fedhub import envs

        if self.world is None:
            raise PolicyError("this policy does not say its world; use fedhub.envs.make_vec(NAME, ...)")
        return envs.make_vec(self.world, n_envs, n_uavs, seed, world=self.world_options or None,
                             **{**self.env_params, **overrides})

    def state_dict(self) -> dict:
        """θ as a torch `state_dict` of `fedhub.rl.dqn.QNet(layer_sizes)`."""
        import torch

        return {k: torch.from_numpy(v.copy()) for k, v in self.params.items()}

    def to_torch(self):
        """A `fedhub.rl.dqn.QNet` module holding θ (eval mode)."""
        from fedhub.rl import dqn

        net = dqn.QNet(self.layer_sizes)
        net.load_state_dict(self.state_dict())
        return net.eval()


# ---------------------------------------------------------------------------------------------
# Finding checkpoints
# ---------------------------------------------------------------------------------------------


def is_run_dir(path: str | os.PathLike) -> bool:
    return rundir.RunDir(path).is_run_dir()


def checkpoint_dir(run_dir: str | os.PathLike, round: int | None = None) -> Path:
    """The checkpoint folder of a run: the latest, or the one after `round` rounds (1-based)."""
    run_dir = Path(run_dir)
    kept = [p for p in rundir.list_checkpoints(run_dir) if not rundir.check_manifest(p)]
    if round is None:
        if kept:
            return kept[-1]
        raise PolicyError(f"{run_dir} has no complete checkpoint yet")
    want = rundir.checkpoint_dir(run_dir, int(round) - 1)
    if want not in kept:
        have = ", ".join(str(rundir.checkpoint_round(p) + 1) for p in kept) or "none"
        raise PolicyError(f"{run_dir}: no checkpoint after round {round} (kept: {have}; "
                          f"a run keeps its last few, every run.checkpoint_every rounds)")
    return want


def config_hash(run_dir: str | os.PathLike) -> str:
    """sha256 of a run's resolved config.yaml, canonicalised (key order and layout ignored)."""
    import yaml

    data = yaml.safe_load(rundir.RunDir(run_dir).config_path.read_text()) or {}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


_read_theta = rundir.read_theta


def _checkpoint_meta(run_dir: Path, ckpt: Path, params: Params) -> dict:
    """The sidecar for a run's checkpoint: where it comes from and how the run evaluated it."""
    import yaml

    from fedhub import envs
    from fedhub.protocol import metrics

    cfg = yaml.safe_load((run_dir / rundir.CONFIG).read_text()) or {}
    env, run, proto = cfg.get("env", {}), cfg.get("run", {}), cfg.get("protocol", {})
    t = rundir.checkpoint_round(ckpt)
    success = None
    state = ckpt / rundir.GLOBAL_STATE
    if state.is_file():
        for r, sr in json.loads(state.read_text()).get("evals", []):
            if int(r) == t:
                success = float(sr)
    sizes = [int(params["l0.weight"].shape[1])] + [
        int(params[f"l{i}.weight"].shape[0]) for i in range(rl_policy.n_layers(params))]
    seed = int(run.get("seed", 0))
    return {
        "format": FORMAT,
        "architecture": {"class": "fedhub.rl.dqn.QNet", "layer_sizes": sizes, "activation": "relu",
                         "output": "Q-values; the policy is greedy (argmax)"},
        "observation_space": {"type": "Box", "shape": [sizes[0]], "dtype": "float32"},
        "action_space": {"type": "Discrete", "n": sizes[-1],
                         **({"names": list(envs.ACTION_NAMES[: sizes[-1]])
                             + (["brake"] if sizes[-1] > len(envs.ACTION_NAMES) else [])}
                            if envs.is_builtin(str(env.get("name", "pd_chem"))) else {})},
        "world": env.get("name"),
        "env_params": env.get("params") or {},
        "world_options": {k: env[k] for k in ("success", "kappa", "energy_per_step_j",
                                              "max_episode_steps") if env.get(k) is not None},
        "config_hash": config_hash(run_dir),
        "run": run.get("name"),
        "seed": seed,
        "round": t,
        "rounds_completed": t + 1,
        # The GlobalServer's test evaluation of this θ: `fedhub eval` flies these episodes by default.
        "evaluation": {"episodes": int(proto.get("eval_episodes", 8)),
                       "uavs": int(proto.get("eval_uavs", 8)),
                       "seed": metrics.eval_seed(seed, t), "success_rate": success},
        "source": str(ckpt),
    }


# ---------------------------------------------------------------------------------------------
# Loading and exporting
# ---------------------------------------------------------------------------------------------


def load_policy(path: str | os.PathLike, round: int | None = None) -> Policy:
    """A greedy `Policy` from a run dir, checkpoint dir, global.npz, exported policy.pt or a
    plain .npz of Params; `round` (1-based) picks a run's checkpoint."""
    p = Path(path)
    if not p.exists():
        raise PolicyError(f"{p}: no such file or directory")
    if round is not None and not is_run_dir(p):
        raise PolicyError(f"{p}: round= / --round applies to a run dir only")
    if p.is_dir():
        if is_run_dir(p):
            ckpt = checkpoint_dir(p, round)
        elif (p / rundir.GLOBAL_NPZ).is_file():
            ckpt = p
        else:
            raise PolicyError(f"{p} is neither a run dir (config.yaml) nor a checkpoint dir "
                              "(global.npz)")
        return _from_checkpoint(ckpt)
    if p.suffix == ".npz":
        if p.name == rundir.GLOBAL_NPZ:
            return _from_checkpoint(p.parent)
        return Policy(_read_params(p), {"source": str(p)})
    return _from_export(p)


def _one_line(exc: BaseException, limit: int = 160) -> str:
    """An exception as one short line for an error message: its type and the first line of its
    text, cut at `limit` characters (a reader's error may quote kilobytes of the file)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if len(text) > limit:
        text = text[:limit] + f"... ({len(str(exc)):,} characters)"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read_params(path: Path) -> Params:
    """θ of a `.npz` (a checkpoint's global.npz or a plain .npz of Params), every value a numeric
    array; else PolicyError in one line (a torch file under a .npz name holds no arrays)."""
    import zipfile

    try:
        params = _read_theta(path)
        bad = next((k for k, v in params.items() if not isinstance(v, np.ndarray)
                    or v.dtype.kind not in "fiub"), None)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise PolicyError(f"{path}: not an .npz of Params: {_one_line(exc)}") from None
    if bad is not None or not params:
        what = f"its entry {bad!r} is no numeric array" if bad is not None else "it holds no arrays"
        raise PolicyError(f"{path}: not an .npz of Params ({what}); `fedhub export` writes a "
                          f"policy.pt, give that, a run dir or a checkpoint dir")
    return params


def _from_checkpoint(ckpt: Path) -> Policy:
    params = _read_params(ckpt / rundir.GLOBAL_NPZ)
    run_dir = ckpt.parent.parent
    if not is_run_dir(run_dir):
        return Policy(params, {"source": str(ckpt), "round": rundir.checkpoint_round(ckpt) if
                               ckpt.name.startswith("round-") else None})
    try:
        return Policy(params, _checkpoint_meta(run_dir, ckpt, params))
    except KeyError as exc:
        raise PolicyError(f"{ckpt}: {exc.args[0]}") from None


def sidecar_path(pt: str | os.PathLike) -> Path:
    """`policy.pt` -> `policy.json`."""
    return Path(pt).with_suffix(".json")


def _from_export(pt: Path) -> Policy:
    import torch

    try:
        state = torch.load(pt, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a state_dict
        raise PolicyError(f"{pt}: not a torch state_dict loadable with weights_only=True "
                          f"({_one_line(exc)}); give a policy.pt written by `fedhub export`, a "
                          f"run dir or a checkpoint dir") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PolicyError(f"{pt}: expected a state_dict (name -> tensor)")
    params = {k: v.detach().cpu().numpy() for k, v in state.items()}
    side = sidecar_path(pt)
    meta = json.loads(side.read_text()) if side.is_file() else {}
    meta["source"] = str(pt)
    pol = Policy(params, meta)
    arch = meta.get("architecture", {}).get("layer_sizes")
    if arch is not None and list(arch) != pol.layer_sizes:
        raise PolicyError(f"{pt}: layer sizes {pol.layer_sizes} differ from the sidecar's {arch}")
    return pol


def export(source: str | os.PathLike, out: str | os.PathLike, round: int | None = None) -> dict:
    """Write θ of `source` (see `load_policy`) as a torch state_dict to `out` (a file ending in
    `EXPORT_SUFFIX`, .pt) and the sidecar next to it (`out` with .json); returns the sidecar."""
    import torch

    out = Path(out)
    if out.is_dir():
        raise PolicyError(f"--out {out} is a directory; give a file, e.g. "
                          f"{out / ('policy' + EXPORT_SUFFIX)}")
    if out.suffix != EXPORT_SUFFIX:  # what the loader reads as a state_dict: .npz is Params
        raise PolicyError(f"--out {out}: an exported policy is a torch state_dict, a file ending "
                          f"in {EXPORT_SUFFIX} (e.g. policy{EXPORT_SUFFIX}; its sidecar gets "
                          f".json beside it)")
    pol = load_policy(source, round)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {k: v for k, v in pol.meta.items() if k != "source"}
    meta.setdefault("format", FORMAT)
    meta.setdefault("architecture", {"class": "fedhub.rl.dqn.QNet", "layer_sizes": pol.layer_sizes,
                                     "activation": "relu"})
    meta["exported_from"] = pol.meta.get("source")
    side = sidecar_path(out)
    for path, write in ((out, lambda f: torch.save(pol.state_dict(), f)),
                        (side, lambda f: f.write_text(json.dumps(meta, indent=2) + "\n"))):
        tmp = path.with_name(path.name + ".tmp")
        try:  # aside, then in place: a failure leaves the old file (or none) and no .tmp
            write(tmp)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return meta


# ---------------------------------------------------------------------------------------------
# Evaluation against the reference policies
# ---------------------------------------------------------------------------------------------

RATES = ("success_rate", "hazard_failure_rate", "collision_rate", "out_of_bounds_rate",
         "timeout_rate")

#: The flags of a command that flies episodes, by quantity; `check_flight(flags=...)` changes them
#: (`fedhub render` flies one episode, no flag, of `--n-uavs` UAVs).
FLIGHT_FLAGS: dict[str, str | None] = {"episodes": "--episodes", "uavs": "--uavs", "seed": "--seed"}


def flight_bytes(episodes: int, uavs: int, obs_dim: int, *, pairs: bool = True,
                 steps: int = 0) -> int:
    """Bytes `episodes` episodes of `uavs` UAVs flown side by side need (an estimate, as the
    config's `estimate_memory` makes one for `protocol.eval_episodes` x `protocol.eval_uavs`):
    the per-UAV state (its evaluation term), with `pairs` (a built-in world) the collision pairs
    of every episode (two int64 per pair i < j, and the n x n masks that find them), and
    `steps` recorded steps per UAV (`fedhub render`'s trajectories)."""
    from fedhub.envs import core

    flying = core.flight_bytes(episodes, uavs, obs_dim, pairs=pairs)
    return int(flying + 2 * episodes * uavs * steps * 33)  # position, exposure, active; stacked


def _largest(fits) -> int:
    """The largest n ≥ 1 with `fits(n)` (fits falls as n grows), or 0."""
    lo, hi = 0, 1
    while fits(hi):
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


def check_seed(seed: int, flag: str = "--seed") -> None:
    """PolicyError naming `flag` unless `seed` is one numpy takes (an integer ≥ 0): the one
    rule of every command's --seed that seeds a numpy generator (eval, render, chaos)."""
    if seed < 0:
        raise PolicyError(f"{flag} must be an integer ≥ 0 (a numpy seed), got {seed}")


def check_flight(episodes: int, uavs: int, seed: int, obs_dim: int = 0, *, pairs: bool = True,
                 steps: int = 0, ram: int = 0, share: float = 0.5,
                 flags: dict[str, str | None] | None = None) -> None:
    """PolicyError naming the flag (`FLIGHT_FLAGS`, or `flags`) unless `episodes` and `uavs` are
    ≥ 1, `seed` ≥ 0 and, given this machine's `ram` (bytes; 0: unknown, not checked), the
    episodes fit in `share` of it by `flight_bytes`. The callers pass the config's own memory
    rule (`fedhub.config.memory.machine_ram()`, `MEMORY_FRACTION`): this layer does not import it."""
    f = {**FLIGHT_FLAGS, **(flags or {})}
    for key, value in (("episodes", episodes), ("uavs", uavs)):
        if value < 1:
            raise PolicyError(f"{f[key] or key} must be ≥ 1, got {value}")
    check_seed(seed, f["seed"])
    need = flight_bytes(episodes, uavs, obs_dim, pairs=pairs, steps=steps)
    limit = share * ram
    if not ram or need <= limit:
        return

    def fits(n: int, m: int) -> bool:
        return flight_bytes(n, m, obs_dim, pairs=pairs, steps=steps) <= limit

    def gb(n: float) -> str:
        return f"{n / 2**30:,.1f} GB"

    over = f"more than {share:.0%} of this machine's {gb(ram)} RAM"
    if f["episodes"] is None:  # one episode, its size the only flag
        raise PolicyError(f"{f['uavs']} {uavs:,}: an episode of {uavs:,} UAVs needs about "
                          f"{gb(need)}, {over}; {f['uavs']} must be between 1 and "
                          f"{_largest(lambda m: fits(episodes, m)):,} here")
    head = (f"{f['episodes']} {episodes:,} x {f['uavs']} {uavs:,}: {episodes * uavs:,} UAVs "
            f"flown side by side need about {gb(need)}, {over}")
    most = _largest(lambda n: fits(n, uavs))
    if most >= 1:
        raise PolicyError(f"{head}; {f['episodes']} must be between 1 and {most:,} with "
                          f"{f['uavs']} {uavs:,}")
    raise PolicyError(f"{head}; even one episode is too big: {f['uavs']} must be between 1 and "
                      f"{_largest(lambda m: fits(1, m)):,}")


def evaluation_size(pol: Policy, episodes: int | None = None, uavs: int | None = None,
                    seed: int | None = None) -> tuple[int, int, int]:
    """(episodes, uavs, seed) of an evaluation of `pol`: those given, else the run's own test
    evaluation of this checkpoint (the sidecar's), else 100 episodes of 4 UAVs, seed 0."""
    ev = pol.meta.get("evaluation") or {}
    return (int(episodes if episodes is not None else ev.get("episodes", 100)),
            int(uavs if uavs is not None else ev.get("uavs", 4)),
            int(seed if seed is not None else ev.get("seed", 0)))


def evaluate(pol: Policy, episodes: int | None = None, seed: int | None = None,
             uavs: int | None = None, world: str | None = None, **overrides) -> dict:
    """The policy, random and the heuristic on the same episodes (`fedhub.envs.evaluate`).

    Defaults are the run's own test evaluation of this checkpoint (episodes, UAVs, seed from the
    sidecar), so the policy's `success_rate` equals the run's. Another `world` uses that world's
    defaults plus `overrides`; the network must fit its spaces.
    """
    from fedhub import envs

    ev = pol.meta.get("evaluation") or {}
    name = world or pol.world
    if name is None:
        raise PolicyError("this policy does not say its world: give --world")
    params = {**(pol.env_params if name == pol.world else {}), **overrides}
    pol.check_world(name, params)
    episodes, uavs, seed = evaluation_size(pol, episodes, uavs, seed)
    check_flight(episodes, uavs, seed)  # (memory: `fedhub eval` checks it, with the config's rule)
    world_opts = pol.world_options if name == pol.world else None
    # A third-party world has no hand-written heuristic: the policy stands beside random only.
    others = [w for w in ("random", "heuristic") if w in envs.baseline_names(name)]
    results = {who: envs.evaluate(name, fn, episodes, seed, uavs, world=world_opts, **params)
               for who, fn in (("policy", pol.act), *((w, w) for w in others))}
    # The run's own figure applies only to exactly the episodes it flew.
    same = (name == pol.world and not overrides
            and (episodes, uavs, seed) == (ev.get("episodes"), ev.get("uavs"), ev.get("seed")))
    return {**results["policy"], "world": name, "env_params": params, "episodes": episodes,
            "uavs": uavs, "seed": seed, "round": pol.meta.get("round"),
            "run_success_rate": ev.get("success_rate") if same else None,
            "source": pol.meta.get("source"), **results}
