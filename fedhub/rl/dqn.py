"""Double DQN with K logical learners updated in one batched computation (paper §IV-A).

Each round, K learners of a cluster start from the same parameters θ_t, each takes
``local_steps`` gradient steps on its own PER minibatch of size b, and the cluster head averages
the K results (FedAvg). `BatchedLearner.update` computes all K local updates at once: the K
parameter sets are stacked on a leading axis and pushed through batched matmuls (``bmm``), or
through ``torch.func.vmap(grad(...))`` (``vmap``). `loop_update` is the plain reference: K
separate ``nn.Module`` learners with torch's own optimizers, one after another.

Parameters cross process boundaries as `Params`: flat dicts of float32 numpy arrays
``l{i}.weight`` [out, in] / ``l{i}.bias`` [out], layers Linear -> ReLU -> ... -> Linear; a
dueling network adds the value head ``v.weight`` / ``v.bias`` (`fedhub.rl.policy`).

Targets: y = r + γ (1 - done) Q_target(s', a*) with a* from the online network (double DQN), or,
when the data carry a ``discount`` column (n-step returns, `fedhub.rl.nstep`), y = R_n +
discount (1 - done_n) Q_target(s_n, a*).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from fedhub.rl import optstate, policy
from fedhub.rl.dqn_config import BACKENDS, OPTIMIZERS, DQNConfig  # noqa: F401 (re-exported)
from fedhub.rl.policy import init_params, layer_sizes, n_params, td_abs  # noqa: F401 (re-exported)

Params = dict[str, np.ndarray]


class UpdateResult(NamedTuple):
    """The K local updates of one round."""

    params: Params  # stacked: every array has a leading axis K
    td_abs: np.ndarray  # float32 [K, b]: |δ| of each sampled transition under θ (before any step)
    loss: np.ndarray  # float32 [K]: each learner's IS-weighted TD loss under θ (before any step)
    moments: Params | None = None  # stacked [K, ...] `m/<name>`, `v/<name>` after the last step


# ---- torch plumbing -----------------------------------------------------------------------------


class QNet(nn.Module):
    """The Q-network as a module whose parameter names are exactly the `Params` keys."""

    def __init__(self, sizes: list[int], dueling: bool = False):
        super().__init__()
        self.n = len(sizes) - 1
        self.dueling = bool(dueling)
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            setattr(self, f"l{i}", nn.Linear(a, b))
        if self.dueling:
            self.v = nn.Linear(sizes[-2], 1)

    def forward(self, x):
        for i in range(self.n - 1):
            x = torch.relu(getattr(self, f"l{i}")(x))
        adv = getattr(self, f"l{self.n - 1}")(x)
        if not self.dueling:
            return adv
        return _combine(self.v(x), adv)


def _combine(value: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
    """Dueling aggregation Q = V + A - mean_a A (the same as `policy.q_values`)."""
    return value + (adv - adv.mean(dim=-1, keepdim=True))


def _t(x, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x)).to(dtype)


def _batch_tensors(data: dict[str, np.ndarray], weights) -> dict[str, torch.Tensor]:
    return {
        "obs": _t(data["obs"]),
        "action": _t(data["action"], torch.int64),
        "reward": _t(data["reward"]),
        "next_obs": _t(data["next_obs"]),
        # `done` must mean *terminated*: a truncated episode still bootstraps from next_obs.
        "not_done": 1.0 - _t(data["done"]),
        "weights": _t(weights),
        # n-step data carry their own γ^m per transition; 1-step data use the config's γ.
        "discount": _t(data["discount"]) if "discount" in data else None,
    }


def _huber(delta: torch.Tensor, kappa: float) -> torch.Tensor:
    a = delta.abs()
    return torch.where(a < kappa, 0.5 * delta * delta, kappa * (a - 0.5 * kappa))


def td_loss(delta: torch.Tensor, cfg: DQNConfig) -> torch.Tensor:
    """Per-transition TD loss of the config: Huber(δ; huber_delta) or ½ δ²."""
    if cfg.loss == "mse":
        return 0.5 * delta * delta
    return _huber(delta, cfg.huber_delta)


def forward_shared(params: Params | dict[str, torch.Tensor], x: torch.Tensor, n: int) -> torch.Tensor:
    """One network (unstacked params) applied to x [..., in]."""
    for i in range(n - 1):
        x = torch.relu(torch.matmul(x, params[f"l{i}.weight"].T) + params[f"l{i}.bias"])
    adv = torch.matmul(x, params[f"l{n - 1}.weight"].T) + params[f"l{n - 1}.bias"]
    if "v.weight" not in params:
        return adv
    return _combine(torch.matmul(x, params["v.weight"].T) + params["v.bias"], adv)


def forward_stacked(params: dict[str, torch.Tensor], x: torch.Tensor, n: int) -> torch.Tensor:
    """K networks (params [K, ...]) applied to their own inputs x [K, b, in] by batched matmuls."""
    def lin(name: str, h: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(params[f"{name}.bias"].unsqueeze(1), h, params[f"{name}.weight"].transpose(1, 2))

    for i in range(n - 1):
        x = torch.relu(lin(f"l{i}", x))
    adv = lin(f"l{n - 1}", x)
    if "v.weight" not in params:
        return adv
    return _combine(lin("v", x), adv)


class _Optimizer:
    """Adam / SGD over stacked tensors. Elementwise, so the K learners stay independent; the
    arithmetic mirrors torch.optim.Adam's single-tensor path so `loop_update` agrees to rounding.
    State starts fresh every round (a local update is a short run from θ_t), or from the round's
    federated state (`fedhub.rl.optstate`), the same for all K. (Easy to overlook: with
    local_steps=1, fresh Adam's first step is lr·sign(g) per coordinate.)"""

    def __init__(self, cfg: DQNConfig, params: list[torch.Tensor], lr: float | None = None,
                 state: tuple[list, list, int] | None = None):
        self.cfg = cfg
        self.lr = float(cfg.lr if lr is None else lr)
        self.t = 0
        if cfg.optimizer == "adam":
            if state is None:
                self.m = [torch.zeros_like(p) for p in params]
                self.v = [torch.zeros_like(p) for p in params]
            else:
                m, v, self.t = state
                self.m = [_t(a).expand_as(p).clone() for a, p in zip(m, params, strict=True)]
                self.v = [_t(a).expand_as(p).clone() for a, p in zip(v, params, strict=True)]

    @torch.no_grad()
    def step(self, params: list[torch.Tensor], grads: list[torch.Tensor]) -> None:
        cfg = self.cfg
        if cfg.grad_clip is not None:
            # Per learner global norm, as torch.nn.utils.clip_grad_norm_ computes it for one model.
            k = grads[0].shape[0]
            sq = sum(g.reshape(k, -1).pow(2).sum(1) for g in grads)
            coef = torch.clamp(cfg.grad_clip / (sq.sqrt() + 1e-6), max=1.0)
            grads = [g * coef.view(-1, *([1] * (g.dim() - 1))) for g in grads]
        self.t += 1
        if cfg.optimizer == "sgd":
            for p, g in zip(params, grads, strict=True):
                p.add_(g, alpha=-self.lr)
            return
        b1, b2 = cfg.adam_betas
        bc1, bc2 = 1 - b1**self.t, 1 - b2**self.t
        for p, g, m, v in zip(params, grads, self.m, self.v, strict=True):
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v.sqrt() / math.sqrt(bc2)).add_(cfg.adam_eps)
            p.addcdiv_(m, denom, value=-self.lr / bc1)


class BatchedLearner:
    """Computes the K learners' local updates of a round in one batched torch computation.

    Holds only torch-side configuration (no state across rounds): any Learner process of a pool
    can serve any round.
    """

    def __init__(self, obs_dim: int, n_actions: int, cfg: DQNConfig | None = None):
        self.cfg = cfg or DQNConfig()
        self.sizes = layer_sizes(obs_dim, n_actions, self.cfg.hidden)
        self.n = len(self.sizes) - 1
        if self.cfg.torch_threads:
            torch.set_num_threads(int(self.cfg.torch_threads))
        self.names = [f"l{i}.{part}" for i in range(self.n) for part in ("weight", "bias")]
        if self.cfg.dueling:
            self.names += list(policy.VALUE_HEAD)
        self.shapes = {name: tuple(v.shape) for name, v in
                       init_params(obs_dim, n_actions, self.cfg.hidden, dueling=self.cfg.dueling).items()}
        if self.cfg.backend == "vmap":
            from torch.func import functional_call, grad_and_value, vmap

            net = QNet(self.sizes, self.cfg.dueling)
            cfg_ = self.cfg

            def loss_fn(p, obs, action, reward, next_obs, not_done, weights, q_next_target, discount):
                q = functional_call(net, p, (obs,))
                q_sa = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
                if cfg_.double_dqn:
                    a_star = functional_call(net, p, (next_obs,)).argmax(-1)
                else:
                    a_star = q_next_target.argmax(-1)
                next_v = q_next_target.gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
                y = (reward + discount * not_done * next_v).detach()
                delta = q_sa - y
                loss = (weights * td_loss(delta, cfg_)).mean()
                return loss, delta.detach().abs()

            self._vgrad = vmap(grad_and_value(loss_fn, has_aux=True))

    def update(self, theta: Params, target: Params, data: dict[str, np.ndarray], weights: np.ndarray,
               lr: float | None = None, prox_mu: float = 0.0, batches: int = 1,
               moments: Params | None = None) -> UpdateResult:
        """K local updates from θ: ``data`` columns [K, b, ...] (obs, action, reward, next_obs,
        done = terminated, and for n-step data the per-transition ``discount``), ``weights``
        [K, b] IS weights, ``lr`` this round's learning rate (None: the config's). Returns
        stacked params [K, ...], |δ| [K, b] and loss [K], both measured under θ before the first
        local step (the standard PER choice: every learner starts from the same θ, so a
        transition drawn by several learners gets the same |δ| from each). ``prox_mu`` > 0 adds
        FedProx's proximal term μ/2 ‖w_k − θ‖² to every learner's loss (Li et al. 2020).

        ``batches`` = local_steps (`protocol.minibatches` = step): each learner's columns hold
        local_steps minibatches one after another ([K, local_steps·b, ...]), step s trains on the
        s-th; |δ| of each is measured under the local model before its step, the loss is their
        mean.

        ``moments`` (`dqn.optimizer_state: federated`): the round's optimiser state
        (`fedhub.rl.optstate`), every learner's Adam starts from it; the result then carries
        each learner's moments after its last step."""
        cfg = self.cfg
        self._check_inputs(theta, target, moments)
        d = _batch_tensors(data, weights)
        if d["obs"].dim() != 3 or d["weights"].shape != d["obs"].shape[:2]:
            raise ValueError(
                f"update: need obs [K, b, obs_dim] and weights [K, b], got {tuple(d['obs'].shape)} "
                f"and {tuple(d['weights'].shape)}"
            )
        k = d["obs"].shape[0]
        part = _minibatch_slicer(d["obs"].shape[1], batches, cfg.local_steps)
        discount = d["discount"] if d["discount"] is not None else torch.full_like(d["reward"], cfg.gamma)
        tgt = {name: _t(target[name]) for name in self.names}
        with torch.no_grad():
            q_next_target = forward_shared(tgt, d["next_obs"], self.n)  # [K, b, A], fixed all round
        plist = [_t(theta[name]).expand(k, *theta[name].shape).clone() for name in self.names]
        anchor = [p.clone() for p in plist] if prox_mu > 0 else None
        opt = _Optimizer(cfg, plist, lr, None if moments is None else
                         optstate.split(moments, self.names))
        full, full_qnt, full_disc = d, q_next_target, discount
        tds, losses = [], []
        for step in range(cfg.local_steps):
            if batches > 1:  # this step's own minibatch
                sl = part(step)
                d = {c: (v[:, sl] if v is not None else None) for c, v in full.items()}
                q_next_target, discount = full_qnt[:, sl], full_disc[:, sl]
            if cfg.backend == "vmap":
                grads_d, (loss, td) = self._vgrad(
                    dict(zip(self.names, plist, strict=True)), d["obs"], d["action"], d["reward"], d["next_obs"],
                    d["not_done"], d["weights"], q_next_target, discount,
                )
                grads = [grads_d[name] for name in self.names]
                loss = loss.detach()
            else:
                grads, td, loss = self._bmm_grads(plist, d, q_next_target, discount)
            if anchor is not None:
                # ∇ of μ/2 ‖w − θ‖² is μ (w − θ); added before clipping, as a loss term would be.
                grads = [g + prox_mu * (p - a) for g, p, a in zip(grads, plist, anchor, strict=True)]
            if step == 0 or batches > 1:
                tds.append(td)
                losses.append(loss)
            opt.step(plist, grads)
        out = {name: p.detach().numpy() for name, p in zip(self.names, plist, strict=True)}
        td0, loss0 = torch.cat(tds, dim=1), torch.stack(losses).mean(0)
        kept = None if moments is None else optstate.join(
            self.names, [m.numpy() for m in opt.m], [v.numpy() for v in opt.v])
        return UpdateResult(out, td0.numpy().astype(np.float32), loss0.numpy().astype(np.float32),
                            kept)


    def _bmm_grads(self, plist: list[torch.Tensor], d: dict, q_next_target: torch.Tensor,
                   discount: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """One local step's gradients of the K learners by batched matmuls, with |δ| [K, b] and
        the loss [K] under the parameters before the step."""
        cfg = self.cfg
        for p in plist:
            p.requires_grad_(True)
        stacked = dict(zip(self.names, plist, strict=True))
        q = forward_stacked(stacked, d["obs"], self.n)
        q_sa = q.gather(-1, d["action"].unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            if cfg.double_dqn:
                a_star = forward_stacked(stacked, d["next_obs"], self.n).argmax(-1)
            else:
                a_star = q_next_target.argmax(-1)
            next_v = q_next_target.gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
            y = d["reward"] + discount * d["not_done"] * next_v
        delta = q_sa - y
        loss_k = (d["weights"] * td_loss(delta, cfg)).mean(-1)  # [K]
        # The K losses are independent, so d(Σ_k loss_k)/dθ_k is exactly learner k's gradient.
        # Easy to overlook: the weight grads come back in the transposed layout of the W^T views
        # used by baddbmm; Adam's elementwise ops on mixed strides run several times slower than
        # one copy into the parameters' layout.
        grads = [g.contiguous() for g in torch.autograd.grad(loss_k.sum(), plist)]
        for p in plist:
            p.requires_grad_(False)
        return grads, delta.detach().abs(), loss_k.detach()

    def _check_inputs(self, theta: Params, target: Params, moments: Params | None) -> None:
        for name, params in (("theta", theta), ("target", target)):
            shapes = {key: tuple(v.shape) for key, v in params.items()}
            if shapes != self.shapes:
                raise ValueError(f"update: {name} has shapes {shapes}, this learner expects {self.shapes}")
        if moments is not None:
            if self.cfg.optimizer != "adam":
                raise ValueError(f"update: optimiser moments given, but the optimizer is "
                                 f"{self.cfg.optimizer}")
            optstate.check(moments, theta)


def _minibatch_slicer(n: int, batches: int, local_steps: int):
    """step -> the slice of its minibatch in a learner's n draws (`batches` of them)."""
    batches = int(batches)
    if batches != 1 and batches != int(local_steps):
        raise ValueError(f"update: {batches} minibatches per learner, expected 1 or local_steps = "
                         f"{local_steps}")
    if n % batches:
        raise ValueError(f"update: {n} draws per learner do not split into {batches} minibatches")
    b = n // batches
    return lambda step: slice(step * b, (step + 1) * b)


def loop_update(theta: Params, target: Params, data: dict[str, np.ndarray], weights: np.ndarray, cfg: DQNConfig,
                lr: float | None = None, prox_mu: float = 0.0, batches: int = 1,
                moments: Params | None = None) -> UpdateResult:
    """Reference for `BatchedLearner.update`: K separate nn.Module learners with torch.optim,
    updated one after another (given `moments`, each torch Adam starts from that state). Same
    inputs, same result up to float rounding; slower."""
    obs_dim, n_actions = theta["l0.weight"].shape[1], theta[f"l{policy.n_layers(theta) - 1}.bias"].shape[0]
    sizes = layer_sizes(obs_dim, n_actions, cfg.hidden)
    if cfg.torch_threads:
        torch.set_num_threads(int(cfg.torch_threads))
    d = _batch_tensors(data, weights)
    k = d["obs"].shape[0]
    part = _minibatch_slicer(d["obs"].shape[1], batches, cfg.local_steps)
    target_net = QNet(sizes, cfg.dueling)
    target_net.load_state_dict({name: _t(v) for name, v in target.items()})
    theta_t = {name: _t(v) for name, v in theta.items()}
    net = QNet(sizes, cfg.dueling)  # one module, reloaded with θ for each learner (construction is costly)
    outs, tds, losses, kept = [], [], [], []
    lr = float(cfg.lr if lr is None else lr)
    for i in range(k):
        net.load_state_dict(theta_t)
        if cfg.optimizer == "adam":
            opt = torch.optim.Adam(net.parameters(), lr=lr, betas=cfg.adam_betas, eps=cfg.adam_eps)
            if moments is not None:
                for name, p in net.named_parameters():
                    opt.state[p] = {"step": torch.tensor(float(moments["step"])),
                                    "exp_avg": _t(moments[f"m/{name}"]).clone(),
                                    "exp_avg_sq": _t(moments[f"v/{name}"]).clone()}
        else:
            opt = torch.optim.SGD(net.parameters(), lr=lr)
        td_i, loss_i = [], []
        for step in range(cfg.local_steps):
            sl = part(step) if batches > 1 else slice(None)
            obs, action, reward = d["obs"][i, sl], d["action"][i, sl], d["reward"][i, sl]
            next_obs, not_done, w = d["next_obs"][i, sl], d["not_done"][i, sl], d["weights"][i, sl]
            disc = d["discount"][i, sl] if d["discount"] is not None else cfg.gamma
            with torch.no_grad():
                q_next_target = target_net(next_obs)
            q_sa = net(obs).gather(-1, action.unsqueeze(-1)).squeeze(-1)
            with torch.no_grad():
                a_star = (net(next_obs) if cfg.double_dqn else q_next_target).argmax(-1)
                y = reward + disc * not_done * q_next_target.gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
            if cfg.loss == "mse":
                per = 0.5 * nn.functional.mse_loss(q_sa, y, reduction="none")
            else:
                per = nn.functional.huber_loss(q_sa, y, reduction="none", delta=cfg.huber_delta)
            loss = (w * per).mean()
            if prox_mu > 0:  # FedProx: μ/2 ‖w − θ_t‖² (zero at the first step)
                loss = loss + 0.5 * prox_mu * sum(((p - theta_t[name]) ** 2).sum()
                                                  for name, p in net.named_parameters())
            if step == 0 or batches > 1:
                td_i.append((q_sa - y).detach().abs().numpy())
                loss_i.append(float(loss.detach()))
            opt.zero_grad()
            loss.backward()
            if cfg.grad_clip is not None:
                nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
        tds.append(np.concatenate(td_i))
        losses.append(float(np.mean(loss_i)))
        outs.append({name: p.detach().numpy().copy() for name, p in net.named_parameters()})
        if moments is not None:
            kept.append({f"{part}/{name}": opt.state[p][key].numpy().copy()
                         for part, key in (("m", "exp_avg"), ("v", "exp_avg_sq"))
                         for name, p in net.named_parameters()})
    stacked = {name: np.stack([o[name] for o in outs]) for name in outs[0]}
    return UpdateResult(stacked, np.stack(tds).astype(np.float32), np.asarray(losses, dtype=np.float32),
                        {key: np.stack([m[key] for m in kept]) for key in kept[0]} if kept else None)
