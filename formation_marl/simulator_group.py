"""Several formations of one agent count stepped as one batch.

A :class:`SimulatorGroup` holds one :class:`~formation_marl.simulator.FormationSimulator` per
:class:`~formation_marl.config.EnvConfig` (each its own formation, target and start
distribution, all with the same ``N``, observation layout and acceleration bound) and
presents their rows as one batch: the rows are split over the configs in order, as evenly as
``numpy.array_split`` splits them (with fewer rows than configs, the first ``num_envs``
configs get one row each and the others none). It has the simulator's methods that batched adapters use
(:meth:`reset`, :meth:`reset_envs`, :meth:`step_validated`, :meth:`global_state`,
``observations``), so a policy shared by every agent trains on a family of formations in one
env (:class:`formation_marl.torchrl.FormationTorchRLEnv` takes a list of configs).

    group = SimulatorGroup(60, [config_a, config_b, config_c], autoreset=False)
    observations, _ = group.reset(seed=0)      # (60, N, obs_dim); rows 0..19 are config_a's

Seeds: ``reset(seed=s)`` reseeds simulator ``k`` with a word drawn from
``SeedSequence([s, k])``, so one seed reproduces every member's starts and the members'
streams differ.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from formation_marl.config import EnvConfig
from formation_marl.simulator import FormationSimulator
from formation_marl.validation import is_integer

__all__ = ["SimulatorGroup", "member_seed"]


def member_seed(seed: int, member: int) -> int:
    """The reset seed of member ``member`` of a group reset with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(member)]).generate_state(1, dtype=np.uint32)[0])


class SimulatorGroup:
    """``num_envs`` rows split over the simulators of ``configs`` (see the module doc).

    Args:
        num_envs: the rows in all, at least 1.
        configs: :class:`EnvConfig` objects with the same number of agents, action frame and
            ``max_acceleration``.
        autoreset: passed to every simulator.

    Attributes:
        simulators: one per config that got rows, in order.
        config: the first config (the group's shared fields: agent count, bound, layout).
    """

    def __init__(self, num_envs: int, configs: Sequence[EnvConfig], autoreset: bool = True):
        configs = list(configs)
        if not configs:
            raise ValueError("configs must hold at least one EnvConfig, got an empty list")
        for index, config in enumerate(configs):
            if not isinstance(config, EnvConfig):
                raise TypeError(f"configs[{index}] must be an EnvConfig, got {config!r}")
        if not is_integer(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        first = configs[0]
        for index, config in enumerate(configs[1:], start=1):
            for name in ("num_agents", "action_frame"):
                if getattr(config, name) != getattr(first, name):
                    raise ValueError(f"configs[{index}].{name} must equal configs[0].{name} "
                                     f"({getattr(first, name)!r}), got {getattr(config, name)!r}")
            if not np.array_equal(config.acceleration_limits, first.acceleration_limits):
                raise ValueError(f"configs[{index}].max_acceleration must equal configs[0].max_acceleration "
                                 f"({first.max_acceleration!r}), got {config.max_acceleration!r}")
        rows = [len(part) for part in np.array_split(np.arange(int(num_envs)), len(configs))]
        self.simulators: List[FormationSimulator] = [FormationSimulator(count, config, autoreset)
                                                     for count, config in zip(rows, configs) if count]
        self._bounds = np.cumsum([0] + [count for count in rows if count])
        self.config = first
        self.num_envs = int(num_envs)
        self.num_agents = first.num_agents
        self.layout = self.simulators[0].layout

    @property
    def state_size(self) -> int:
        """The length of one row of :meth:`global_state`."""
        return self.simulators[0].state_size

    @property
    def observations(self) -> np.ndarray:
        """The current observations ``(num_envs, N, obs_dim)``."""
        return np.concatenate([simulator.observations for simulator in self.simulators])

    def _split(self, values: np.ndarray) -> List[np.ndarray]:
        return [values[start:stop] for start, stop in zip(self._bounds[:-1], self._bounds[1:])]

    def reset(self, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None) -> Tuple[np.ndarray, Dict[str, Any]]:
        """Reset every row; ``seed`` reseeds each member with :func:`member_seed`. Infos are left out (``{}``)."""
        if options is not None:
            raise ValueError("options are not supported by a SimulatorGroup (each member draws its own starts)")
        for member, simulator in enumerate(self.simulators):
            simulator.reset(seed=None if seed is None else member_seed(seed, member))
        return self.observations, {}

    def reset_envs(self, env_mask: np.ndarray) -> None:
        """Reset the rows where ``env_mask`` ``(num_envs,)`` is true."""
        mask = np.asarray(env_mask, dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},), got {mask.shape}")
        for simulator, part in zip(self.simulators, self._split(mask)):
            if part.any():
                simulator.reset_envs(part)

    def step_validated(self, actions: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Dict[str, Any]]:
        """Step every member with its rows of ``actions`` ``(num_envs, N, 2)`` (validated by the
        caller); observations, rewards, terminated and truncated concatenated; infos ``{}``."""
        outputs = [simulator.step_validated(part) for simulator, part in zip(self.simulators, self._split(actions))]
        observations, rewards, terminated, truncated = (np.concatenate([output[index] for output in outputs])
                                                        for index in range(4))
        return observations, rewards, terminated, truncated, {}

    def get_state(self) -> Dict[str, Any]:
        """Every member's :meth:`FormationSimulator.get_state`, in order (a training run's resume)."""
        return {"simulators": [simulator.get_state() for simulator in self.simulators]}

    def set_state(self, state: Dict[str, Any]) -> None:
        """Continue from a :meth:`get_state` of a group of the same configs."""
        members = state.get("simulators") if isinstance(state, dict) else None
        if not isinstance(members, list) or len(members) != len(self.simulators):
            raise ValueError(f"set_state: the state must hold one simulator state per member ({len(self.simulators)})")
        for simulator, member in zip(self.simulators, members):
            simulator.set_state(member)

    def global_state(self) -> np.ndarray:
        """The centralised state of every row ``(num_envs, state_size)``."""
        return np.concatenate([simulator.global_state() for simulator in self.simulators])
