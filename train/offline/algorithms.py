"""BC, TD3+BC and IQL on minibatches of parameter-sharing transitions (torch, CPU).

Each algorithm holds its networks in ``modules`` and its optimisers in ``optimizers`` (what
``state.pt`` saves) and does one gradient step per :meth:`update`. The policy is
``actor``: a :func:`baselines.networks.build_mlp` network from the normalised observation
to the action divided by the data set's per-component action scale, with no output squashing
(TD3+BC's and IQL's reference implementations end in ``tanh``; the ``.pt`` format is a plain
MLP, and the BC term and the advantage-weighted regression keep the actions in the data's
range). Critics see the scaled action and use ReLU.

* **bc**: ``(π(s) - a)²`` on the executed actions ``a``.
* **td3+bc** (Fujimoto & Gu, NeurIPS 2021): twin critics on ``r + γ (1 - d) min Q'(s', π'(s') + ε)``,
  ``ε`` clipped Gaussian smoothing noise, target actions clipped to ``[-1, 1]``; every
  ``policy_delay`` steps the actor minimises ``-λ Q₁(s, π(s)) + (π(s) - a)²`` with
  ``λ = α / mean |Q₁|``, then the targets move by Polyak averaging.
* **iql** (Kostrikov, Nair & Levine, ICLR 2022): ``V`` fits the ``expectile`` of the target
  twin-critic minimum ``min Q'(s, a)`` over the data's actions; the critics regress
  ``r + γ (1 - d) V(s')``; the actor is advantage-weighted regression with a deterministic
  policy, ``mean(min(exp(β (Q'(s, a) - V(s))), max_weight) · (π(s) - a)²)``; the targets move
  by Polyak averaging.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, NamedTuple, Sequence

import torch

from baselines.networks import build_mlp

__all__ = ["Batch", "OfflineAlgorithm", "make_algorithm"]


class Batch(NamedTuple):
    """One minibatch, every tensor ``(B, ...)``: normalised observations, scaled actions,
    scaled rewards, normalised next observations, and ``not_done = 1 - terminal``."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    not_done: torch.Tensor


def _scalar_mlp(inputs: int, hidden_sizes: Sequence[int]) -> torch.nn.Module:
    layers = []
    width = inputs
    for size in hidden_sizes:
        layers += [torch.nn.Linear(width, int(size)), torch.nn.ReLU()]
        width = int(size)
    layers.append(torch.nn.Linear(width, 1))
    return torch.nn.Sequential(*layers)


def _polyak(target: torch.nn.Module, source: torch.nn.Module, rate: float) -> None:
    with torch.no_grad():
        for target_parameter, parameter in zip(target.parameters(), source.parameters()):
            target_parameter.mul_(1.0 - rate).add_(parameter, alpha=rate)


def _q(critic: torch.nn.Module, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    return critic(torch.cat([observations, actions], dim=-1)).squeeze(-1)


class OfflineAlgorithm:
    """The networks, optimisers and update rule of one algorithm.

    Args:
        config: the :class:`~train.offline.config.OfflineConfig`.
        obs_dim: the observation size.
        generator: the torch generator of the run (TD3+BC's smoothing noise draws from it).
    """

    def __init__(self, config: Any, obs_dim: int, generator: torch.Generator):
        self.config = config
        self.generator = generator
        sizes = config.hidden_sizes
        self.actor = build_mlp(obs_dim, sizes, config.activation)
        self.modules: Dict[str, torch.nn.Module] = {"actor": self.actor}
        if config.algorithm in ("td3+bc", "iql"):
            self.modules["critic_1"] = _scalar_mlp(obs_dim + 2, sizes)
            self.modules["critic_2"] = _scalar_mlp(obs_dim + 2, sizes)
            self.modules["target_critic_1"] = copy.deepcopy(self.modules["critic_1"])
            self.modules["target_critic_2"] = copy.deepcopy(self.modules["critic_2"])
        if config.algorithm == "td3+bc":
            self.modules["target_actor"] = copy.deepcopy(self.actor)
        if config.algorithm == "iql":
            self.modules["value"] = _scalar_mlp(obs_dim, sizes)
        rate = config.learning_rate
        self.optimizers: Dict[str, torch.optim.Optimizer] = {"actor": torch.optim.Adam(self.actor.parameters(), lr=rate)}
        if "critic_1" in self.modules:
            parameters = list(self.modules["critic_1"].parameters()) + list(self.modules["critic_2"].parameters())
            self.optimizers["critic"] = torch.optim.Adam(parameters, lr=rate)
        if "value" in self.modules:
            self.optimizers["value"] = torch.optim.Adam(self.modules["value"].parameters(), lr=rate)

    def update(self, batch: Batch, step: int) -> Dict[str, float]:
        """One gradient step (``step`` counts from 0); returns the losses, named as log columns."""
        if self.config.algorithm == "bc":
            loss = torch.mean((self.actor(batch.observations) - batch.actions) ** 2)
            self._step("actor", loss)
            return {"losses/actor_loss": float(loss.detach())}
        if self.config.algorithm == "td3+bc":
            return self._td3_bc(batch, step)
        return self._iql(batch)

    def _step(self, name: str, loss: torch.Tensor) -> None:
        optimizer = self.optimizers[name]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def _critic_loss(self, batch: Batch, targets: torch.Tensor) -> torch.Tensor:
        first = _q(self.modules["critic_1"], batch.observations, batch.actions)
        second = _q(self.modules["critic_2"], batch.observations, batch.actions)
        return torch.mean((first - targets) ** 2) + torch.mean((second - targets) ** 2)

    def _target_minimum(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.minimum(_q(self.modules["target_critic_1"], observations, actions),
                             _q(self.modules["target_critic_2"], observations, actions))

    def _td3_bc(self, batch: Batch, step: int) -> Dict[str, float]:
        config = self.config
        with torch.no_grad():
            noise = torch.randn(batch.actions.shape, generator=self.generator) * config.policy_noise
            noise = noise.clamp(-config.noise_clip, config.noise_clip)
            next_actions = (self.modules["target_actor"](batch.next_observations) + noise).clamp(-1.0, 1.0)
            targets = batch.rewards + config.discount * batch.not_done * self._target_minimum(
                batch.next_observations, next_actions)
        critic_loss = self._critic_loss(batch, targets)
        self._step("critic", critic_loss)
        losses = {"losses/critic_loss": float(critic_loss.detach())}
        if step % config.policy_delay == 0:
            actions = self.actor(batch.observations)
            value = _q(self.modules["critic_1"], batch.observations, actions)
            weight = config.bc_alpha / value.abs().mean().detach().clamp_min(1e-6)
            bc = torch.mean((actions - batch.actions) ** 2)
            actor_loss = -weight * value.mean() + bc
            self._step("actor", actor_loss)
            self._move_targets(("actor", "critic_1", "critic_2"))
            losses.update({"losses/actor_loss": float(actor_loss.detach()), "charts/q_mean": float(value.detach().mean())})
        return losses

    def _iql(self, batch: Batch) -> Dict[str, float]:
        config = self.config
        with torch.no_grad():
            target_q = self._target_minimum(batch.observations, batch.actions)
        value = self.modules["value"](batch.observations).squeeze(-1)
        difference = target_q - value
        weight = torch.abs(config.expectile - (difference < 0).float())
        value_loss = torch.mean(weight * difference ** 2)
        self._step("value", value_loss)
        with torch.no_grad():
            next_value = self.modules["value"](batch.next_observations).squeeze(-1)
            targets = batch.rewards + config.discount * batch.not_done * next_value
            advantage = target_q - self.modules["value"](batch.observations).squeeze(-1)
            weights = torch.exp(config.temperature * advantage).clamp(max=config.max_weight)
        critic_loss = self._critic_loss(batch, targets)
        self._step("critic", critic_loss)
        actor_loss = torch.mean(weights[:, None] * (self.actor(batch.observations) - batch.actions) ** 2)
        self._step("actor", actor_loss)
        self._move_targets(("critic_1", "critic_2"))
        return {"losses/actor_loss": float(actor_loss.detach()), "losses/critic_loss": float(critic_loss.detach()),
                "losses/value_loss": float(value_loss.detach()), "charts/q_mean": float(target_q.mean())}

    def _move_targets(self, names: Sequence[str]) -> None:
        for name in names:
            _polyak(self.modules[f"target_{name}"], self.modules[name], self.config.target_update_rate)


def make_algorithm(config: Any, obs_dim: int, generator: torch.Generator) -> OfflineAlgorithm:
    """The algorithm ``config.algorithm`` with fresh networks seeded by the global torch seed."""
    return OfflineAlgorithm(config, obs_dim, generator)
