"""The shared multi-UAV core: one vectorised numpy simulator that PD-Chem and SD-Fire specialise.

`VecUAVEnv` holds `n_agents = n_envs * n_uavs` UAV slots in env-major order. It owns everything
the two worlds have in common: the UAV state (position, velocity, residual energy, running flag),
workspace bounds, collisions, failure sampling from the hazard field Z through the probit F(Z),
reward, outcomes, the metadata columns that the key-experience indicator needs, the flight-energy
ledger entry and per-instance auto-reset with fresh hazard draws. A subclass supplies only the
world: how episodes are drawn, how actions move a UAV, what Z is, and extra observation features.
"""

from __future__ import annotations

import enum
import math
from typing import Annotated, NamedTuple

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, PositiveFloat, ValidationError

from fedhub.envs import power


def flight_bytes(instances: int, uavs: int, obs_dim: int, pairs: bool = True) -> int:
    """Bytes `instances` episodes of `uavs` UAVs each, flown side by side, hold (an estimate):
    ~64 float64 of state per UAV beside its observation (x2: a step's new arrays), and with
    `pairs` (a built-in world, `VecUAVEnv`) the collision pairs i < j of every instance as two
    int64 arrays plus the n x n temporaries `np.triu_indices` builds. The config's memory rule
    (`estimate_memory`, the evaluation) and the commands that fly episodes (`fedhub eval`,
    `fedhub render`) size a flight by this."""
    total = instances * uavs * (obs_dim + 64) * 8 * 2
    if pairs:
        total += 8 * instances * uavs * (uavs - 1) + 10 * uavs * uavs
    return int(total)


class Outcome(enum.IntEnum):
    """How a UAV slot stands after a step (stored as int8 in the `outcome` column)."""

    RUNNING = 0
    SUCCESS = 1
    HAZARD_FAILURE = 2
    OUT_OF_BOUNDS = 3
    TIMEOUT = 4
    COLLISION = 5


META_COLUMNS: dict[str, np.dtype] = {
    "episode_id": np.dtype(np.int64),
    "t": np.dtype(np.int32),
    "progress": np.dtype(np.float32),
    "exposure": np.dtype(np.float32),
    "exposure_change": np.dtype(np.float32),
    "closest": np.dtype(np.float32),
    "outcome": np.dtype(np.int8),
}
"""Per-transition metadata columns in `VecStep.info` (name -> dtype); see docs/internals.md."""

EPISODE_COLUMNS: dict[str, np.dtype] = {
    "ep_outcome": np.dtype(np.int8),
    "ep_closest": np.dtype(np.float32),
}
"""Episode-level columns the replay writes back when an episode ends."""


# 8 compass headings in the horizontal plane, then up, down; index 10 is "no command".
_S = math.sqrt(0.5)
DIRECTIONS = np.array(
    [[1, 0, 0], [_S, _S, 0], [0, 1, 0], [-_S, _S, 0], [-1, 0, 0], [-_S, -_S, 0], [0, -1, 0],
     [_S, -_S, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0]],
    dtype=np.float64,
)
ACTION_NAMES = ("E", "NE", "N", "NW", "W", "SW", "S", "SE", "up", "down", "none")


def std_normal_cdf(x: np.ndarray) -> np.ndarray:
    """Phi(x), vectorised; erfc by Abramowitz & Stegun 7.1.26 (absolute error < 1.5e-7)."""
    x = np.asarray(x, dtype=np.float64)
    z = np.abs(x) * _S
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027
                                                                       + t * 1.061405429))))
    half_erfc = 0.5 * poly * np.exp(-z * z)
    return np.where(x >= 0.0, 1.0 - half_erfc, half_erfc)


def rows_of(a: np.ndarray, idx) -> np.ndarray:
    """a[idx] along the first axis: a view for a slice, np.take for an index array (several
    times faster than fancy indexing on [n, k] arrays)."""
    return a[idx] if isinstance(idx, slice) else a.take(idx, 0)


def norm_rows(v: np.ndarray) -> np.ndarray:
    """sqrt((v * v).sum(1)) of [n, 3] rows, summed x + y + z in that order: the same bits as
    `.sum(1)`, which is several times slower on 3-wide rows. Overwrites nothing; returns a new array."""
    sq = v * v
    s = sq[:, 0] + sq[:, 1]
    s += sq[:, 2]
    return np.sqrt(s, out=s)


def failure_probability(z: np.ndarray, slope: float, z50: float) -> np.ndarray:
    """F(Z): per-step failure probability, a dose-response probit in the step's hazard Z.

    F(Z) = Phi(slope * ln(Z / z50)): the classic probit Y = a + b ln(dose) with the one-step
    dose proportional to Z; F(0) = 0, F(z50) = 1/2, strictly increasing in Z.
    """
    z = np.asarray(z, dtype=np.float64)
    out = np.zeros(z.shape)
    # Below z50 * exp(-9 / slope), F < Phi(-9) ~ 1e-19: skip the work (most UAVs sit in clean air).
    live = (z > z50 * math.exp(-9.0 / slope)).reshape(-1).nonzero()[0]
    if len(live):  # index arrays: cheaper than boolean-mask copies at a few thousand slots
        out.reshape(-1)[live] = std_normal_cdf(slope * np.log(z.take(live) * (1.0 / z50)))
    return out


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1]:
        raise ValueError(f"a range (lo, hi) needs lo <= hi, got {v!r}")
    return v


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]
"""A per-episode range (lo, hi), drawn uniformly; lo <= hi."""
Extent = tuple[PositiveFloat, PositiveFloat, PositiveFloat]
"""Three positive extents (x, y, z), m."""
Period = Annotated[float, Field(gt=0.0)]
"""A positive time, s."""
Steps = Annotated[int, Field(strict=True, ge=1)]
"""A positive number of steps."""


class CoreParams(BaseModel):
    """Parameters every world shares. Units are in the names; `(lo, hi)` tuples are per-episode ranges."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True,
                              allow_inf_nan=False)

    size_m: Extent = (800.0, 800.0, 150.0)
    """Workspace extent (x, y, z), m; the box [0, x] x [0, y] x [0, z]; leaving it (or z < 0) is OUT_OF_BOUNDS."""
    dt_s: Period = 2.0
    """Control period, s."""
    max_steps: Steps = 80
    """Episode horizon, steps; a UAV still flying then is truncated with outcome TIMEOUT."""
    goal_radius_m: float = 30.0
    """Success when the UAV is within this 3D distance of its goal (PD-Chem) or the fire head target (SD-Fire), m."""
    near_radius_m: float = 100.0
    """κ's approach (the key indicator): from the first time within this distance of the goal, m."""
    collision_radius_m: float = 1.0
    """Two running UAVs of one instance closer than this at the end of a step both fail (COLLISION), m; 0 disables."""
    sensor_noise: float = 0.02
    """Standard deviation of the additive Gaussian noise on the onboard hazard reading (reading units, [0, 1])."""
    probit_slope: float = 2.5
    """Slope b of the failure probit F(Z) = Phi(b ln(Z / z50)), dimensionless."""
    probit_z50: float = 0.6
    """Hazard Z at which a step's failure probability is 1/2, dimensionless."""
    progress_reward_per_m: float = 0.05
    """Reward per metre moved closer to the goal (negative when moving away), 1/m."""
    success_reward: float = 10.0
    """Reward on success."""
    failure_penalty: float = 10.0
    """Penalty (subtracted) on hazard failure, collision or leaving the workspace."""
    step_cost: float = 0.02
    """Reward subtracted every step a UAV flies."""
    goal_scale_m: float = 500.0
    """Goal-relative vector in the observation is divided by this, m (keeps it near unit scale)."""
    flight_profile: str = "default"
    """Name of the FlightProfile in fedhub/profiles/flight.yaml (or a path to such a YAML file)."""


class ParamsError(ValueError):
    """A bad env parameter: `key` names it (None: the whole mapping), `reason` says what is wrong."""

    def __init__(self, key: str | None, reason: str):
        self.key, self.reason = key, reason
        super().__init__(f"parameter {key!r}: {reason}" if key else reason)


def build_params(cls: type[CoreParams], overrides: dict) -> CoreParams:
    """`cls` validated from `overrides`; unknown names (with the allowed ones listed), wrong
    types and bad ranges raise `ParamsError` naming the parameter."""
    try:
        return cls.model_validate(dict(overrides))
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        key = str(err["loc"][0]) if err["loc"] else None
        if err["type"] == "extra_forbidden":
            raise ParamsError(key, f"unknown parameter of {cls.__name__}; allowed: "
                              f"{', '.join(cls.model_fields)}") from None
        value = overrides.get(key, err.get("input")) if key else overrides
        msg = err["msg"].removeprefix("Value error, ")
        raise ParamsError(key, f"got {value!r}: {msg}") from None


class VecStep(NamedTuple):
    """Result of `VecUAVEnv.step`; every array has a leading `n_agents` axis."""

    next_obs: np.ndarray
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    active: np.ndarray
    info: dict


class VecUAVEnv:
    """Batched multi-UAV world: arrays in, arrays out, `n_envs` instances of `n_uavs` UAVs each."""

    name = "core"
    n_actions = len(DIRECTIONS)
    n_extra_obs = 0
    kinetic_energy = False  # whether E_fly includes the kinetic-energy change (second-order dynamics)

    def __init__(self, params: CoreParams, n_envs: int = 1, n_uavs: int = 1, seed: int | None = None,
                 auto_reset: bool = True):
        if n_envs < 1 or n_uavs < 1:
            raise ValueError(f"n_envs and n_uavs must be >= 1, got {n_envs}, {n_uavs}")
        self.params = params
        self.n_envs, self.n_uavs = int(n_envs), int(n_uavs)
        self.n_agents = self.n_envs * self.n_uavs
        self.auto_reset = auto_reset
        self.obs_dim = 12 + self.n_extra_obs
        prof = params.flight_profile
        self.profile = (power.load_profile(prof) if prof.endswith((".yaml", ".yml"))
                        else power.load_profile(name=prof))
        self.size = np.asarray(params.size_m, dtype=np.float64)
        self.env_of = np.repeat(np.arange(self.n_envs), self.n_uavs)
        A, E = self.n_agents, self.n_envs
        self.pos = np.zeros((A, 3))
        self.vel = np.zeros((A, 3))
        self.goal = np.zeros((A, 3))
        self.energy = np.zeros(A)
        self.running = np.zeros(A, dtype=bool)
        self.outcome = np.zeros(A, dtype=np.int8)
        self.dist = np.zeros(A)
        self.closest = np.zeros(A)
        self.exposure = np.zeros(A)
        self.reading = np.zeros(A)
        self.t = np.zeros(E, dtype=np.int32)
        self.episode_id = np.zeros(E, dtype=np.int64)
        self._next_episode = 0
        self._obs = np.zeros((A, self.obs_dim), dtype=np.float32)
        # Rows of _obs as one void item each: writing a set of rows is then a 1-D scatter.
        self._obs_rows = self._obs.view(np.dtype((np.void, self._obs.itemsize * self.obs_dim))).reshape(A)
        self.rng = np.random.default_rng(seed)
        # Collision pairs i < j of every instance as flat slot indices (np.take beats fancy indexing).
        pi, pj = np.triu_indices(self.n_uavs, 1)
        base = (np.arange(self.n_envs) * self.n_uavs)[:, None]
        self._pair_i, self._pair_j = (base + pi).ravel(), (base + pj).ravel()
        self._uav_of = np.arange(self.n_uavs)
        self._upper = np.tile(self.size, (A, 1))  # size per slot: a same-shape compare is much faster
        self._init_world()

    # ----- what a world supplies -------------------------------------------------------------
    def _init_world(self) -> None:
        """Allocate world-specific per-slot arrays."""

    def _draw_episodes(self, inst: np.ndarray, slots: np.ndarray) -> None:
        """Draw hazard parameters, start positions (self.pos) and goals (self.goal) for instances `inst`."""
        raise NotImplementedError

    def _move(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Apply actions to the active slots: update self.pos, self.vel (and any world state, goals).

        Must assign a new array to self.vel rather than write into the old one: `step` keeps the
        old one as the start-of-step velocity for the flight energy.
        """
        raise NotImplementedError

    def _flight_energy(self, v_old: np.ndarray) -> np.ndarray:
        """E_fly of this step, J per slot (float64, a fresh array), from v_old and the new self.vel."""
        return power.flight_energy(v_old, self.vel, self.params.dt_s, self.profile, self.kinetic_energy)

    def _hazard(self, idx=slice(None)) -> np.ndarray:
        """Z in [0, 1] for slots `idx` at the current state (pure: no state change)."""
        raise NotImplementedError

    def _sensed(self, z: np.ndarray, idx=slice(None)) -> np.ndarray:
        """The noiseless quantity the onboard hazard sensor reads for slots `idx` (default: Z itself)."""
        return z

    def _extra_obs(self, idx) -> np.ndarray | None:
        """[len(idx), n_extra_obs] world-specific observation features of slots idx (or None)."""
        return None

    def heuristic_actions(self, obs: np.ndarray) -> np.ndarray:
        """Hazard-blind straight-to-goal actions computed from observations only."""
        raise NotImplementedError

    # ----- the shared machinery ----------------------------------------------------------------
    def _slots_of(self, inst: np.ndarray) -> np.ndarray:
        return (inst[:, None] * self.n_uavs + self._uav_of).ravel()

    def _start_episodes(self, inst: np.ndarray) -> np.ndarray:
        """Begin a fresh episode (new hazard draw) in instances `inst`; returns their slots."""
        slots = self._slots_of(inst)
        self.vel[slots] = 0.0
        self._draw_episodes(inst, slots)
        self.energy[slots] = self.profile.battery_j
        self.running[slots] = True
        self.outcome[slots] = Outcome.RUNNING
        self.t[inst] = 0
        self.episode_id[inst] = self._next_episode + np.arange(len(inst))
        self._next_episode += len(inst)
        d = norm_rows(self.goal.take(slots, 0) - self.pos.take(slots, 0))
        self.dist[slots] = d
        self.closest[slots] = d
        z = self._hazard(slots)
        self.exposure[slots] = z
        reading = self.rng.normal(0.0, self.params.sensor_noise, len(slots))
        reading += self._sensed(z, slots)  # noise + sensed == sensed + noise, bit for bit
        self.reading[slots] = np.maximum(reading, 0.0, out=reading)
        return slots

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start a fresh episode in every instance; returns obs float32 [n_agents, obs_dim]."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._next_episode = 0
        self._start_episodes(np.arange(self.n_envs))
        self._obs_of(slice(None), self.reading, out=self._obs)
        return self._obs.copy()

    def _obs_of(self, idx, prev_reading: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Observation rows of slots `idx` (slice or index array); prev_reading matches idx.

        Written into `out` (float32 [n, obs_dim], allocated when None). Columns are computed in
        float64 as rows of a transposed scratch (long contiguous loops; 3-wide row blocks are
        slow in numpy) and rounded to float32 once, in the final copy.
        """
        p = self.params
        pos, reading = rows_of(self.pos, idx), rows_of(self.reading, idx)
        cols = np.empty((self.obs_dim, len(reading)))
        np.multiply(pos.T, (2.0 / self.size)[:, None], out=cols[0:3])
        cols[0:3] -= 1.0
        np.multiply(rows_of(self.vel, idx).T, 1.0 / self.speed_scale, out=cols[3:6])
        np.subtract(rows_of(self.goal, idx).T, pos.T, out=cols[6:9])
        cols[6:9] *= 1.0 / p.goal_scale_m
        cols[9] = reading
        np.subtract(reading, prev_reading, out=cols[10])
        np.multiply(rows_of(self.energy, idx), 1.0 / self.profile.battery_j, out=cols[11])
        extra = self._extra_obs(idx)
        if extra is not None:
            cols[12:] = extra.T
        if out is None:
            return cols.T.astype(np.float32, order="C")
        out[...] = cols.T
        return out

    @property
    def speed_scale(self) -> float:
        return 1.0

    def step(self, actions) -> VecStep:
        """Advance every instance by one control period; see docs/internals.md for the fields.

        Every array returned is new: the env never writes into it afterwards, so callers may keep
        them across steps (the explorer keeps `obs` until the next step has been taken).
        """
        p = self.params
        A, N = self.n_agents, self.n_uavs
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        if actions.shape[0] != A:
            raise ValueError(f"expected {A} actions, got {actions.shape[0]}")
        # One reduction checks both bounds: viewed as uint64, a negative action is huge.
        if actions.view(np.uint64).max() >= self.n_actions:
            raise ValueError(f"actions must be in [0, {self.n_actions}), got {actions.min()}..{actions.max()}")
        active = self.running.copy()
        v_old = self.vel  # _move assigns a new self.vel, so this stays the start-of-step velocity
        self._move(actions, active)
        self.t += 1
        e_fly = self._flight_energy(v_old)
        e_fly *= active
        np.subtract(self.energy, e_fly, out=self.energy)
        np.maximum(self.energy, 0.0, out=self.energy)

        # Hazard, sensing and failure only for the slots that fly (often half of them at random).
        fly = active.nonzero()[0]
        z_fly = self._hazard(fly)
        # Draws always cover every slot so the random stream does not depend on who is alive.
        u_fail = self.rng.random(A)
        noise = self.rng.normal(0.0, p.sensor_noise, A)
        z = self.exposure.copy()
        z[fly] = z_fly
        exposure_change = z - self.exposure  # exactly 0 where inactive (Z is finite)
        self.exposure = z
        prev_reading = self.reading
        reading = noise.take(fly)
        reading += self._sensed(z_fly, fly)  # noise + sensed == sensed + noise, bit for bit
        self.reading = prev_reading.copy()
        self.reading[fly] = np.maximum(reading, 0.0, out=reading)

        d = norm_rows(self.goal - self.pos)
        progress = np.where(active, self.dist - d, 0.0)
        self.dist = np.where(active, d, self.dist)
        np.minimum(self.closest, self.dist, out=self.closest)

        failed, collided, oob, success, timeout = self._resolve(active, fly, z_fly, u_fail, d)
        terminated = failed | collided | oob | success
        reward = p.progress_reward_per_m * progress
        reward -= p.step_cost
        reward += p.success_reward * success
        reward -= p.failure_penalty * (failed | collided | oob)
        reward = np.where(active, reward, 0.0).astype(np.float32)

        # Only the slots that flew get a new observation; the others keep their last one.
        self._obs_rows[fly] = self._obs_of(fly, prev_reading.take(fly)).view(self._obs_rows.dtype).reshape(-1)
        next_obs = self._obs.copy()
        info = {
            "episode_id": np.repeat(self.episode_id, N),
            "t": np.repeat(self.t, N).astype(np.int32, copy=False),
            "progress": progress.astype(np.float32),
            "exposure": z.astype(np.float32),
            "exposure_change": exposure_change.astype(np.float32),
            "closest": self.closest.astype(np.float32),
            "outcome": self.outcome.copy(),
            "energy_fly": e_fly.astype(np.float32),
        }
        obs = next_obs
        if self.auto_reset:
            done_env = ~self._any_running()
            if done_env.any():
                inst = done_env.nonzero()[0]
                slots = self._start_episodes(inst)
                self._obs[slots] = self._obs_of(slots, self.reading.take(slots))
                obs = self._obs.copy()
        return VecStep(next_obs, obs, reward, terminated, timeout, active, info)

    def _resolve(self, active, fly, z_fly, u_fail, d):
        """This step's outcomes in priority order (hazard failure, collision, out of bounds,
        success, timeout), recorded in `outcome`; `running` updated. Bool [A] each."""
        p, A, N = self.params, self.n_agents, self.n_uavs
        failed = np.zeros(A, dtype=bool)
        failed[fly] = u_fail.take(fly) < failure_probability(z_fly, p.probit_slope, p.probit_z50)
        alive = active & ~failed
        collided = alive & self._collisions(alive)
        alive &= ~collided
        outside = self.pos < 0.0
        outside |= self.pos > self._upper
        oob = outside[:, 0] | outside[:, 1]  # column ORs: .any(1) is slow on 3-wide rows
        oob |= outside[:, 2]
        oob &= alive
        alive &= ~oob
        success = alive & (d <= p.goal_radius_m)
        alive &= ~success
        timeout = alive & np.repeat(self.t >= p.max_steps, N)
        out = self.outcome
        out[failed] = Outcome.HAZARD_FAILURE
        out[collided] = Outcome.COLLISION
        out[oob] = Outcome.OUT_OF_BOUNDS
        out[success] = Outcome.SUCCESS
        out[timeout] = Outcome.TIMEOUT
        self.running = alive & ~timeout
        return failed, collided, oob, success, timeout

    def _any_running(self) -> np.ndarray:
        """bool [n_envs]: some UAV of the instance is still flying."""
        run = self.running.reshape(self.n_envs, self.n_uavs)
        if self.n_uavs > 16:
            return run.any(1)
        acc = run[:, 0].copy()  # column ORs: .any(1) is slow on narrow rows
        for k in range(1, self.n_uavs):
            acc |= run[:, k]
        return acc

    def _collisions(self, flying: np.ndarray) -> np.ndarray:
        """bool [n_agents]: flying UAVs closer than collision_radius_m to another flying UAV of their instance."""
        r = self.params.collision_radius_m
        hit = np.zeros(self.n_agents, dtype=bool)
        if self.n_uavs < 2 or r <= 0.0:
            return hit
        pairs = (flying.take(self._pair_i) & flying.take(self._pair_j)).nonzero()[0]
        if not len(pairs):
            return hit
        i, j = self._pair_i.take(pairs), self._pair_j.take(pairs)
        dv = self.pos.take(i, 0) - self.pos.take(j, 0)
        dv *= dv
        sq = dv[:, 0] + dv[:, 1]  # the bits of (dv * dv).sum(1)
        sq += dv[:, 2]
        close = sq < r * r
        if close.any():
            hit[i[close]] = True
            hit[j[close]] = True
        return hit

    # ----- helpers for the worlds ----------------------------------------------------------------
    def _uniform(self, rng_range: tuple, n: int) -> np.ndarray:
        lo, hi = rng_range
        return self.rng.uniform(lo, hi, n)

    def describe(self) -> dict:
        """Parameters as a plain dict (for logs and docs)."""
        return self.params.model_dump()
