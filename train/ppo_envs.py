"""The environments of ``formation-marl train ppo``: a task's or a training family's rows as
one SB3 ``VecEnv``, the reward transform and the observation normaliser around them.

Both row sources offer ``get_state()`` / ``set_state()``: plain arrays and counters (the
simulators' :meth:`~formation_marl.FormationSimulator.get_state`, the family's draw counts
and generator), which is what a resumed run restores, so no simulator object is pickled.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from formation_marl.vec_env import FormationVecEnv
from train.family import FORMATION_BLOCKS, TrainingScenario, family_scenarios, reset_seed, seed_stream, task_scenario
from train.ppo_config import PPOConfig, env_overrides

__all__ = ["TaskVecEnv", "FamilyVecEnv", "training_vec_env", "reward_transform", "make_normalizer", "raw_env", "NO_CLIP"]

# Observations are not clipped: the exported .pt network has no clip, and the two must agree.
NO_CLIP = 1e6


class TaskVecEnv(FormationVecEnv):
    """One paper task as SB3 rows (:class:`formation_marl.vec_env.FormationVecEnv`), seeded
    from the training start stream, with the resume state of :class:`FamilyVecEnv`."""

    def __init__(self, config: PPOConfig):
        scenario = task_scenario(config.task)
        super().__init__(config.num_envs, scenario.env_config(config.horizon, **env_overrides(config)))
        self.seed(reset_seed(scenario, config.seed))

    def get_state(self) -> Dict[str, Any]:
        """The simulator's state (:meth:`FormationSimulator.get_state`)."""
        return {"simulator": self.simulator.get_state()}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.simulator.set_state(state["simulator"])


def training_vec_env(config: PPOConfig) -> VecEnv:
    """The rows PPO trains on: a task's, or a family's."""
    return TaskVecEnv(config) if config.task is not None else FamilyVecEnv(config.family, config)


class FamilyVecEnv(VecEnv):
    """Formations of a training family as one SB3 ``VecEnv`` of a fixed number of rows.

    One slot per agent count ``N`` of the family (3..12 for ``small``), each an
    ``sb3_vec_env`` of ``envs_per_agent_count`` formations of ``N`` agents. Every
    ``resample_every`` rollouts (:meth:`request_resample`) each slot's formation is replaced by
    the next formation of that ``N`` in the family, drawn in a seeded order; the episodes
    cut by a redraw end as time-limit truncations (their value is bootstrapped), so the
    number of rows never changes. Rows are the slots' rows in order of ``N``.

    Args:
        family: the family name; config: the run's :class:`PPOConfig`.
        pool_size: formations of the family to draw from.
    """

    def __init__(self, family: str, config: PPOConfig, pool_size: int = 2_000):
        self.config = config
        pool = family_scenarios(family, pool_size, first=FORMATION_BLOCKS["ppo_pool"])
        self.pools: Dict[int, List[TrainingScenario]] = {}
        for scenario in pool:
            if scenario.start_spread is None:
                self.pools.setdefault(scenario.formation.num_agents, []).append(scenario)
        self.agent_counts = sorted(self.pools)
        self.rng = seed_stream("family_order", config.seed)
        for count in self.agent_counts:
            self.rng.shuffle(self.pools[count])
        self.draws = {count: 0 for count in self.agent_counts}
        self.resets = 0
        self.slots: List[FormationVecEnv] = [self._new_slot(count) for count in self.agent_counts]
        self.rows = [slot.num_envs for slot in self.slots]
        self.layout = self.slots[0].layout
        self._resample_pending = False
        self._actions: Optional[np.ndarray] = None
        super().__init__(sum(self.rows), self.slots[0].observation_space, self.slots[0].action_space)

    def _new_slot(self, count: int) -> FormationVecEnv:
        pool = self.pools[count]
        scenario = pool[self.draws[count] % len(pool)]
        self.draws[count] += 1
        slot = FormationVecEnv(self.config.envs_per_agent_count,
                               scenario.env_config(self.config.horizon, **env_overrides(self.config)))
        slot.seed(reset_seed(scenario, self.config.seed, round_index=self.draws[count]))
        return slot

    def get_state(self) -> Dict[str, Any]:
        """What the rows continue from: the draw counts, the order generator, a pending
        redraw and each slot's simulator state (the slots' formations follow from the counts)."""
        return {"draws": dict(self.draws), "rng": self.rng.bit_generator.state, "resample": self._resample_pending,
                "slots": [slot.simulator.get_state() for slot in self.slots]}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._resample_pending = bool(state["resample"])
        for index, count in enumerate(self.agent_counts):
            self.draws[count] = int(state["draws"][count]) - 1
            self.slots[index] = self._new_slot(count)
            self.slots[index].simulator.set_state(state["slots"][index])

    def request_resample(self) -> None:
        """Redraw every slot's formation at the next step."""
        self._resample_pending = True

    def reset(self) -> np.ndarray:
        return np.concatenate([slot.reset() for slot in self.slots])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray, List[Dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        actions, self._actions = self._actions, None
        observations, rewards, dones, infos = [], [], [], []
        first = 0
        resample, self._resample_pending = self._resample_pending, False
        for index, slot in enumerate(self.slots):
            rows = self.rows[index]
            slot.step_async(actions[first:first + rows])
            obs, reward, done, info = slot.step_wait()
            if resample:
                for row in range(rows):
                    if not done[row]:
                        info[row] = {"terminal_observation": obs[row], "TimeLimit.truncated": True}
                done = np.ones(rows, dtype=bool)
                slot = self.slots[index] = self._new_slot(self.agent_counts[index])
                obs = slot.reset()
            observations.append(obs)
            rewards.append(reward)
            dones.append(done)
            infos.extend(info)
            first += rows
        return np.concatenate(observations), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: Any = None) -> List[Any]:
        return [getattr(self.slots[0], attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError("FamilyVecEnv rows belong to several simulators; set_attr is not supported")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> List[Any]:
        raise AttributeError("FamilyVecEnv rows belong to several simulators; env_method is not supported")

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> List[bool]:
        return [False for _ in self._get_indices(indices)]

    def seed(self, seed: Optional[int] = None) -> List[Optional[int]]:
        return [None for _ in range(self.num_envs)]

    def get_images(self) -> List[Any]:
        return [None for _ in range(self.num_envs)]


def reward_transform(venv: VecEnv, config: PPOConfig) -> VecEnvWrapper:
    """``venv`` with the configured reward transform and scale."""
    scale = float(config.reward_scale)
    floor_squared = float(config.reward_log_floor) ** 2
    log_transform = config.reward_transform == "log"

    class RewardTransform(VecEnvWrapper):
        """The configured reward transform and scale (not pickled with the normaliser: both
        live in the config)."""

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            observations, rewards, dones, infos = self.venv.step_wait()
            rewards = np.asarray(rewards, dtype=np.float64)
            if log_transform:
                rewards = -np.log1p(np.maximum(-rewards, 0.0) / floor_squared)
            return observations, (rewards * scale).astype(np.float32), dones, infos

    return RewardTransform(venv)


def make_normalizer(venv: VecEnv, config: PPOConfig) -> VecNormalize:
    """The observation normaliser (and, from scratch, the return scale) around ``venv``:
    :mod:`baselines.normaliser`'s formula, with ``epsilon = obs_std_floor²``."""
    # Rewards are normalised by the running return scale only while the statistics learn
    # (from scratch); a warm start freezes BC's statistics and keeps the fixed scale alone.
    return VecNormalize(reward_transform(venv, config), norm_obs=True, norm_reward=config.init is None,
                        clip_obs=NO_CLIP, gamma=config.gamma, epsilon=config.obs_std_floor ** 2)


def raw_env(normalizer: VecNormalize) -> VecEnv:
    """The rows inside the normaliser and the reward transform."""
    return normalizer.venv.venv
