"""MAPPO on the paper-1 task with TorchRL's own building blocks, exported as a ``.pt`` checkpoint.

    pip install -e ".[torchrl]"
    python examples/torchrl_mappo.py --frames 1000000 --seed 0 --out runs/torchrl_mappo/policy.pt
    formation-marl eval --policy runs/torchrl_mappo/policy.pt --task paper-1-v1

The task is ``paper-1-v1``'s config (circle R = 1, Ω = -0.2, static target, six agents),
with training episodes of ``--train-horizon`` steps. The six agents form one TorchRL group
``"agent"``, so every per-agent tensor is ``(..., 6, ...)``. Two environments give the same
keys and shapes:

* ``--env-api batched`` (default): ``formation_marl.torchrl_env``, the batched simulator as a
  TorchRL ``EnvBase`` that steps ``--num-envs`` formations in one call;
* ``--env-api pettingzoo``: TorchRL's ``PettingZooWrapper`` around
  ``formation_marl.parallel_env``, one formation a call: the same training, about 40 times
  fewer environment steps a second on a CPU (the wrapper's per-agent Python loop).

Whichever trains, the script ends by running the trained actor on the ``PettingZooWrapper``
env and checking the exported checkpoint against it.

* Actor: decentralised, parameters shared by all agents. A ``MultiAgentMLP``
  (``centralised=False, share_params=True``) maps each agent's own normalised observation
  to the location of a ``TanhNormal`` over ``[-max_acceleration, max_acceleration]²``; the
  scale is one learned vector for all states (``AddStateIndependentNormalScale``).
* Critic: centralised and shared (MAPPO). One ``MultiAgentMLP``
  (``centralised=True, share_params=True``) reads every agent's observation and returns
  one value per agent. It is used in training only; the checkpoint holds the actor.
* Training: a ``Collector`` (TorchRL's synchronous single-process collector, formerly
  ``SyncDataCollector``) gathers ``--frames-per-batch`` environment
  steps with the stochastic actor; ``GAE`` computes advantages and value targets
  (bootstrapping through truncation, never through termination); ``ClipPPOLoss``
  optimises actor and critic over ``--epochs`` passes of minibatches.
* Observation normaliser: an ``ObservationNorm`` whose statistics come from rollouts of
  the zero action from random starts, computed once before training and saved in the
  checkpoint (``obs_mean``, ``obs_std``).

Export. The deterministic action is ``max_acceleration · tanh(loc(normalised obs))``, the
``TanhNormal``'s deterministic sample. The checkpoint's network (``build_mlp`` of
``baselines/checkpoints.py``) ends in a ``Linear`` layer, so the export appends the tanh
and the scaling as one more tanh layer of width 2: the checkpoint is
``build_mlp(obs_dim, hidden_sizes + [2], "tanh")`` whose layers are the actor's loc
network, a tanh, and a ``Linear(2, 2)`` with weight ``diag(max_acceleration)`` and zero
bias. The script checks that the loaded checkpoint reproduces the actor's deterministic
action (up to TorchRL's ``SafeTanh`` clamp at ``1 - eps``: about 1e-6).
"""

from __future__ import annotations

import argparse
import inspect
import time
from dataclasses import asdict, dataclass, field
from typing import List, Optional, Tuple

import numpy as np
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import formation_marl
from baselines.checkpoints import save_mlp_checkpoint
from baselines.learned import TorchMLPPolicy
from baselines.networks import build_mlp
from eval.suite import get_task

try:
    from torchrl.collectors import Collector
except ImportError:  # older torchrl names the same collector SyncDataCollector only
    from torchrl.collectors import SyncDataCollector as Collector

# The policy needs no env transforms: torchrl 0.15 warns unless told so, older ones lack the option.
COLLECTOR_OPTIONS = (
    {"auto_register_policy_transforms": False}
    if "auto_register_policy_transforms" in inspect.signature(Collector).parameters
    else {}
)

ENV_APIS = ("batched", "pettingzoo")
# The checkpoint recomputes the normaliser in float64, the actor in float32: their actions
# differ by the float32 rounding of the input times the network's gain.
CHECKPOINT_TOLERANCE = 1e-3
GROUP = "agent"
OBSERVATION = (GROUP, "observation")
ACTION = (GROUP, "action")


@dataclass
class Args:
    """Training settings; every field is a command-line flag (``--frames-per-batch`` etc.)."""

    frames: int = 1_000_000
    """Environment steps collected in total (each is one step of all six agents)."""
    seed: int = 0
    """Seeds torch, the environment's starts and the normaliser's rollouts."""
    out: str = "runs/torchrl_mappo/policy.pt"
    """Where the ``.pt`` checkpoint is written."""
    task: str = "paper-1-v1"
    """The evaluation task whose formation and target the training environment uses."""
    train_horizon: int = 200
    """Steps per training episode (``max_steps``); shorter than the task's evaluation
    horizon so that a batch holds many starts. Truncation is bootstrapped."""
    env_api: str = "batched"
    """``batched``: ``formation_marl.torchrl_env`` (``num_envs`` formations a call); ``pettingzoo``:
    TorchRL's ``PettingZooWrapper`` around ``parallel_env``, one formation a call (the same
    keys, about 40 times fewer steps a second on a CPU)."""
    num_envs: int = 64
    """Formations simulated together with ``env_api="batched"``."""
    frames_per_batch: int = 12_800
    """Environment steps per collection (a multiple of ``num_envs``)."""
    epochs: int = 6
    """Passes of PPO over each batch."""
    minibatch_size: int = 1_600
    """Environment steps per minibatch (times six agents)."""
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 1e-4
    max_grad_norm: float = 1.0
    hidden_sizes: List[int] = field(default_factory=lambda: [64, 64])
    """Widths of the actor's and the critic's hidden layers (tanh)."""
    initial_scale: float = 0.3
    """Initial standard deviation of the pre-tanh Gaussian: small, so that early
    exploration does not throw agents out of bounds."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this for GAE and the losses only (the early errors are large)."""
    normaliser_steps: int = 2_000
    """Environment steps of the zero action used for the observation statistics."""


def parse_args(argv: Optional[List[str]] = None) -> Args:
    defaults = Args()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name, value in asdict(defaults).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, list):
            parser.add_argument(flag, type=int, nargs="+", default=value)
        elif name == "env_api":
            parser.add_argument(flag, choices=ENV_APIS, default=value)
        else:
            parser.add_argument(flag, type=type(value), default=value)
    args = Args(**vars(parser.parse_args(argv)))
    steps_per_call = args.num_envs if args.env_api == "batched" else 1
    if args.frames_per_batch % steps_per_call or args.frames_per_batch % args.minibatch_size:
        parser.error(
            f"--frames-per-batch ({args.frames_per_batch}) must be a multiple of --minibatch-size "
            f"({args.minibatch_size}) and, with --env-api batched, of --num-envs ({args.num_envs})"
        )
    return args


def make_env(args: Args, normaliser: ObservationNorm, api: Optional[str] = None) -> TransformedEnv:
    """The training env (``api``: ``args.env_api`` by default) with its normaliser."""
    config = {**get_task(args.task).config, "max_steps": args.train_horizon}
    if (api or args.env_api) == "batched":
        # The numpy path: the numba kernel's worker threads and torch's would contend for
        # the same cores in one process (measured ten times slower on 2 cores).
        env = formation_marl.torchrl_env(args.num_envs, seed=args.seed, return_state=False, backend="numpy", **config)
        return TransformedEnv(env, normaliser.clone())
    base = PettingZooWrapper(
        env=formation_marl.parallel_env(**config), use_mask=False, categorical_actions=False, seed=args.seed
    )
    # The PettingZoo env hands out float32, as the networks and the losses run.
    return TransformedEnv(base, normaliser.clone())


def observation_statistics(args: Args, obs_dim: int) -> ObservationNorm:
    """An ``ObservationNorm`` fitted to rollouts of the zero action from random starts."""
    identity = ObservationNorm(
        loc=torch.zeros(obs_dim), scale=torch.ones(obs_dim), in_keys=[OBSERVATION], standard_normal=True
    )
    env = make_env(args, identity)
    zero_action = env.full_action_spec[ACTION].zero()

    def zero_policy(tensordict):
        return tensordict.set(ACTION, zero_action)

    steps = max(1, args.normaliser_steps // env.batch_size.numel())
    rollout = env.rollout(steps, policy=zero_policy, break_when_any_done=False)
    observations = rollout[OBSERVATION].reshape(-1, obs_dim)
    mean = observations.mean(0)
    std = observations.std(0)
    # Features that never vary (R, d, Ω of a fixed formation) are only centred.
    std = torch.where(std > 1e-6, std, torch.ones_like(std))
    env.close()
    return ObservationNorm(loc=mean, scale=std, in_keys=[OBSERVATION], standard_normal=True)


def make_actor(env: TransformedEnv, args: Args) -> ProbabilisticActor:
    obs_dim = env.observation_spec[OBSERVATION].shape[-1]
    num_agents = env.observation_spec[OBSERVATION].shape[-2]
    action_spec = env.full_action_spec[ACTION]
    loc_network = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=action_spec.shape[-1],
        n_agents=num_agents,
        centralised=False,
        share_params=True,
        num_cells=args.hidden_sizes,
        activation_class=nn.Tanh,
    )
    # Start near the zero action: a random output layer pushes agents out of bounds. The
    # MLP's layers are numbered Linear, Tanh, Linear, ...: the output layer is 2 · depth.
    output_layer = loc_network.params[str(2 * len(args.hidden_sizes))]
    with torch.no_grad():
        for parameter in output_layer.values():
            parameter.mul_(0.01)
    scale = AddStateIndependentNormalScale(
        action_spec.shape[-1], scale_mapping="exp", init_value=float(np.log(args.initial_scale))
    )
    module = TensorDictModule(
        nn.Sequential(loc_network, scale), in_keys=[OBSERVATION], out_keys=[(GROUP, "loc"), (GROUP, "scale")]
    )
    limit = float(action_spec.space.high.max())
    return ProbabilisticActor(
        module,
        spec=action_spec,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[ACTION],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -limit, "high": limit},
        return_log_prob=True,
        log_prob_key=(GROUP, "action_log_prob"),
    )


def make_critic(env: TransformedEnv, args: Args) -> TensorDictModule:
    obs_dim = env.observation_spec[OBSERVATION].shape[-1]
    num_agents = env.observation_spec[OBSERVATION].shape[-2]
    network = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=1,
        n_agents=num_agents,
        centralised=True,
        share_params=True,
        num_cells=args.hidden_sizes,
        activation_class=nn.Tanh,
    )
    return TensorDictModule(network, in_keys=[OBSERVATION], out_keys=[(GROUP, "state_value")])


def export_checkpoint(
    actor: ProbabilisticActor, normaliser: ObservationNorm, limit: float, args: Args, extra: dict
) -> nn.Sequential:
    """Write the actor's deterministic action as a ``.pt`` checkpoint (see the module doc)."""
    loc_network = actor.module[0].module[0]
    obs_dim = loc_network.n_agent_inputs
    hidden_sizes = list(args.hidden_sizes) + [2]
    checkpoint_network = build_mlp(obs_dim, hidden_sizes, "tanh")
    # The shared MLP's layers are numbered as build_mlp numbers them (Linear, Tanh, ...).
    state = checkpoint_network.state_dict()
    for (layer, name), value in loc_network.params.items(include_nested=True, leaves_only=True):
        state[f"{layer}.{name}"] = value.detach().clone()
    last = f"{len(checkpoint_network) - 1}"
    state[f"{last}.weight"] = torch.eye(2) * limit
    state[f"{last}.bias"] = torch.zeros(2)
    checkpoint_network.load_state_dict(state)
    save_mlp_checkpoint(
        args.out,
        checkpoint_network,
        obs_dim,
        hidden_sizes,
        "tanh",
        obs_mean=normaliser.loc.double().numpy(),
        obs_std=normaliser.scale.double().numpy(),
        extra=extra,
    )
    return checkpoint_network


def train(args: Args) -> Tuple[ProbabilisticActor, ObservationNorm, int, float]:
    """Train with MAPPO; returns the actor, the normaliser, the frames and the wall clock (s)."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: more threads only contend with the env
    started = time.perf_counter()

    obs_dim = formation_marl.parallel_env(**get_task(args.task).config).layout.size
    normaliser = observation_statistics(args, obs_dim)
    env = make_env(args, normaliser)
    actor = make_actor(env, args)
    critic = make_critic(env, args)

    collector = Collector(
        env,
        actor,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.frames,
        **COLLECTOR_OPTIONS,
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(args.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=args.minibatch_size,
    )
    loss_module = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=args.clip_epsilon,
        entropy_coeff=args.entropy_coeff,
        normalize_advantage=True,
    )
    loss_module.set_keys(
        reward=(GROUP, "reward"),
        action=ACTION,
        sample_log_prob=(GROUP, "action_log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    advantage = GAE(gamma=args.gamma, lmbda=args.gae_lambda, value_network=critic, average_gae=False)
    advantage.set_keys(
        reward=(GROUP, "reward"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    optimiser = torch.optim.Adam(loss_module.parameters(), lr=args.learning_rate)
    scale = actor.module[0].module[1]

    frames = 0
    for iteration, batch in enumerate(collector):
        frames += batch.numel()
        reward = batch["next", GROUP, "reward"]
        batch["next", GROUP, "reward"] = reward * args.reward_scale
        with torch.no_grad():
            advantage(batch)
        buffer.extend(batch.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(args.frames_per_batch // args.minibatch_size):
                losses = loss_module(buffer.sample())
                total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                optimiser.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss_module.parameters(), args.max_grad_norm)
                optimiser.step()
        collector.update_policy_weights_()
        print(
            f"iter {iteration:3d}  frames {frames:8d}  mean reward {reward.mean():9.3f}  "
            f"episodes truncated {int(batch['next', 'truncated'].sum()):4d} "
            f"terminated {int(batch['next', 'terminated'].sum()):4d}  "
            f"std {scale.state_independent_scale.exp().mean():.3f}  {time.perf_counter() - started:5.0f} s",
            flush=True,
        )
    collector.shutdown()
    return actor, normaliser, frames, time.perf_counter() - started


def check_checkpoint(actor: ProbabilisticActor, normaliser: ObservationNorm, args: Args) -> float:
    """The largest difference between the checkpoint at ``args.out``, loaded as
    ``formation-marl eval`` loads it, and the actor's deterministic action, over 50 steps
    of the actor on the ``PettingZooWrapper`` env."""
    env = make_env(args, normaliser, api="pettingzoo")
    with torch.no_grad():
        rollout = env.rollout(50, policy=actor, break_when_any_done=False)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        actor_actions = actor(rollout.select(OBSERVATION).clone())[ACTION].double().numpy()
    raw_observations = (rollout[OBSERVATION] * normaliser.scale + normaliser.loc).double().numpy()
    obs_dim = raw_observations.shape[-1]
    checkpoint_actions = TorchMLPPolicy(args.out, obs_dim).act(raw_observations)
    env.close()
    return float(np.abs(actor_actions - checkpoint_actions).max())


def main(argv: Optional[List[str]] = None) -> None:
    args = parse_args(argv)
    actor, normaliser, frames, wall_clock = train(args)
    limit = float(formation_marl.parallel_env(**get_task(args.task).config).config.max_acceleration)
    extra = {
        "trainer": "examples/torchrl_mappo.py",
        "args": asdict(args),
        "frames": frames,
        "wall_clock_s": wall_clock,
        "formation_marl_version": formation_marl.__version__,
    }
    export_checkpoint(actor, normaliser, limit, args, extra)
    difference = check_checkpoint(actor, normaliser, args)
    print(f"checkpoint vs actor, deterministic action: max |difference| {difference:.2e}")
    if difference > CHECKPOINT_TOLERANCE:
        raise RuntimeError(f"the exported checkpoint does not reproduce the actor ({difference:.2e})")
    print(f"wrote {args.out} after {frames} frames in {wall_clock:.0f} s")


if __name__ == "__main__":
    main()
