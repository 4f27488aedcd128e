"""`DQNConfig`: the Q-network and its local update, the one class the learner and the config share.

It lives in the learning core (torch-free, so `fedhub validate` does not import torch) and is
re-exported as `fedhub.rl.dqn.DQNConfig`. The run config (`fedhub.config.Config.dqn`) *is* this
class: the core owns its hyper-parameters and the application schema is assembled from the
parts, never the other way round (rl/ never imports the application's config). pydantic is a
pure data library (no I/O, no processes), so the core stays pure.

Three fields are filled by the run config from their own section, not set under `dqn:` in a
file: `local_steps` (protocol.local_steps), `target_sync_rounds` (protocol.target_sync) and
`torch_threads` (runtime.torch_threads); see `fedhub.config.DQN_DERIVED`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, field_validator

from fedhub.rl import optstate

BACKENDS = ("bmm", "vmap")
OPTIMIZERS = ("adam", "sgd")
OPTIMIZER_STATES = optstate.KINDS



def _real(value):
    # PyYAML (YAML 1.1) reads 1e-4 (no dot) as a string: accept what float() reads; never a bool.
    if isinstance(value, bool):
        raise ValueError("expected a number, got a boolean")
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


Real = Annotated[float, BeforeValidator(_real)]
"""A float field that reads YAML 1.1's string exponents and refuses booleans."""
Width = Annotated[int, Field(strict=True, ge=1, le=65536)]


class DQNConfig(BaseModel):
    """The Q-network and its local update (double DQN, Huber loss weighted by IS weights)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)

    hidden: tuple[Width, ...] = Field(
        (128, 128), max_length=16,
        json_schema_extra={"allowed": "a list of at most 16 positive integers (each ≤ 65536), e.g. [128, 128]"})
    """hidden layer widths of the MLP Q-network (Linear-ReLU; [] is a linear Q-function)"""
    lr: Real = Field(1e-3, gt=0.0, le=1.0)
    """learning rate of each learner's local optimizer (> 0: a frozen θ is not a run)"""
    gamma: Real = Field(0.99, ge=0.0, le=1.0)
    """discount factor"""
    optimizer: Literal["adam", "sgd"] = "adam"
    """local optimizer (sgd is plain, no momentum)"""
    optimizer_state: Literal[OPTIMIZER_STATES] = "fresh"
    """Adam's state across rounds: fresh every local update (the paper's protocol), or
    federated: the moments travel with θ and are averaged with it at both levels
    (`fedhub.rl.optstate`; needs optimizer adam and averaging strategies)"""
    grad_clip: Real | None = Field(10.0, ge=0.0)
    """clip each learner's gradient to this global L2 norm; 0 or null disables"""
    huber_delta: Real = Field(1.0, gt=0.0)
    """Huber loss δ: quadratic for |δ| below it, linear above"""
    double_dqn: StrictBool = True
    """double DQN target: the online network picks the action, the target network values it"""
    backend: Literal["bmm", "vmap"] = "bmm"
    """batched K-learner computation: stacked batched matmuls or torch.func.vmap (equal results)"""
    adam_betas: tuple[Annotated[Real, Field(ge=0.0, lt=1.0)], Annotated[Real, Field(ge=0.0, lt=1.0)]] = (
        0.9, 0.999)
    """Adam's moment decay rates"""
    adam_eps: Real = Field(1e-8, gt=0.0)
    """Adam's denominator ε"""
    n_step: int = Field(1, strict=True, ge=1, le=32)
    """n of n-step returns (the explorers compute them; 1: one-step TD)"""
    dueling: StrictBool = False
    """dueling heads: Q = V(s) + A(s, a) - mean_a A(s, a) on the last hidden layer"""
    loss: Literal["huber", "mse"] = "huber"
    """TD loss: Huber (threshold huber_delta) or mse (½ δ², Huber's quadratic part everywhere)"""
    lr_schedule: Literal["constant", "linear", "cosine"] = "constant"
    """learning rate over the run: constant, or annealed from lr to lr_end by the last round"""
    lr_end: Real = Field(1e-4, gt=0.0, le=1.0)
    """learning rate at the last round when lr_schedule anneals"""
    local_steps: int = Field(1, strict=True, ge=1, le=1000)
    """gradient steps each learner takes per round, all on its own minibatch of b transitions"""
    target_sync_rounds: int = Field(1, strict=True, ge=1)
    """copy θ into the target network every this many rounds (done by the caller)"""
    torch_threads: int | None = Field(1, ge=1, le=64)
    """torch intra-op threads in this process; one per actor so processes do not oversubscribe"""

    @field_validator("grad_clip")
    @classmethod
    def _zero_disables(cls, v: float | None) -> float | None:
        return None if v == 0 else v
