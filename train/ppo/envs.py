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

from baselines.residual import correction_gate
from formation_marl import ObservationLayout
from formation_marl.controller import ExpertGains
from formation_marl.metrics import headline_error
from formation_marl.prediction import DEFAULT_LEAD, law_action
from formation_marl.vec_env import FormationVecEnv
from train.data.family import (
    FORMATION_BLOCKS,
    TrainingScenario,
    family_scenarios,
    reset_seed,
    scenario_starts,
    seed_stream,
    sized_scenarios,
    task_scenario,
)
from train.ppo.config import FORMATION_ERROR_REWARD, PPOConfig, env_overrides, residual_gains

__all__ = ["ScenarioVecEnv", "ResidualActions", "TaskVecEnv", "FamilyVecEnv", "training_vec_env", "reward_scale", "make_normalizer", "raw_env", "residual_wrapper", "wrap_rows", "NO_CLIP"]

# Observations are not clipped: the exported .pt network has no clip, and the two must agree.
NO_CLIP = 1e6


class ScenarioVecEnv(FormationVecEnv):
    """The formations of one training scenario as SB3 rows
    (:class:`formation_marl.vec_env.FormationVecEnv`), seeded from the training start stream.
    A near-ring scenario (large rings) starts every episode near its ring, from the start
    stream of :func:`train.data.family.scenario_starts` (episode ``k`` of the slot is its round ``k``);
    the others take the simulator's random starts."""

    def __init__(self, num_envs: int, scenario: TrainingScenario, config: PPOConfig, round_index: int = 0):
        super().__init__(num_envs, scenario.env_config(config.horizon, **env_overrides(config)))
        self.scenario = scenario
        self.run_seed = int(config.seed)
        self.episodes = 0
        self.episode_end_errors: List[float] = []
        self.formation_error_reward = config.reward == FORMATION_ERROR_REWARD
        self.seed(reset_seed(scenario, config.seed, round_index=round_index))

    def _formation_error_rewards(self) -> np.ndarray:
        """Minus each formation's headline error ``E`` after the step, every agent's row, from the
        error components the simulator reports for the step."""
        infos = self.last_infos
        error = headline_error(infos["radial_error"], infos["gap_error"], infos["rate_error"], infos["speed_error"],
                               self.config.spec)
        return -np.repeat(error, self.num_agents)

    def _restart_near_ring(self, ended: np.ndarray) -> None:
        starts = scenario_starts(self.scenario, self.config, self.run_seed, int(ended.sum()), self.episodes)
        self.episodes += 1
        self.simulator.reset_envs(ended, {"positions": starts[0], "velocities": starts[1]})

    def reset(self) -> np.ndarray:
        observations = super().reset()
        if self.scenario.start_spread is None:
            return observations
        self._restart_near_ring(np.ones(self.num_formations, dtype=bool))
        return self.simulator.observations.reshape(self.num_envs, -1)

    def step_wait(self) -> Any:
        observations, rewards, dones, infos = super().step_wait()
        if self.formation_error_reward:
            rewards = self._formation_error_rewards().astype(rewards.dtype)
        # A formation's episode ended when all of its rows are done (a failed agent's row is
        # done alone).
        ended = dones.reshape(self.num_formations, self.num_agents).all(axis=1)
        if ended.any():
            self.episode_end_errors.extend(np.abs(self.last_infos["radial_error"][ended]).mean(axis=1).tolist())
            if self.scenario.start_spread is not None:
                self._restart_near_ring(ended)
                observations = self.simulator.observations.reshape(self.num_envs, -1)
        return observations, rewards, dones, infos

    def take_episode_ends(self) -> List[float]:
        """The mean absolute radial error of each episode that ended since the last call, at its
        last step, one entry per episode (then forgotten)."""
        ends, self.episode_end_errors = self.episode_end_errors, []
        return ends

    def get_state(self) -> Dict[str, Any]:
        """The simulator's state (:meth:`FormationSimulator.get_state`) and the near-ring episode count."""
        return {"simulator": self.simulator.get_state(), "episodes": self.episodes}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.simulator.set_state(state["simulator"])
        self.episodes = int(state["episodes"])


class TaskVecEnv(ScenarioVecEnv):
    """One paper task's rows."""

    def __init__(self, config: PPOConfig):
        super().__init__(config.num_envs, task_scenario(config.task), config)


def training_vec_env(config: PPOConfig) -> VecEnv:
    """The rows PPO trains on: a task's, or a family's."""
    return TaskVecEnv(config) if config.task is not None else FamilyVecEnv(config.family, config)


class FamilyVecEnv(VecEnv):
    """Formations of a training family as one SB3 ``VecEnv`` of a fixed number of rows.

    One slot per agent count ``N`` of the family (3..12 for ``small``), each a
    :class:`ScenarioVecEnv` of ``envs_per_agent_count`` formations of ``N`` agents, and one per
    ring size of ``large_agent_counts`` (``large_envs_per_agent_count`` formations of
    :func:`train.data.family.sized_scenarios`, near-ring starts). Every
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
        for count in config.large_agent_counts:
            self.pools[count] = sized_scenarios(count, pool_size // 10, first=FORMATION_BLOCKS["ppo_pool"])
        self.agent_counts = sorted(self.pools)
        self.rng = seed_stream("family_order", config.seed)
        for count in self.agent_counts:
            self.rng.shuffle(self.pools[count])
        self.draws = {count: 0 for count in self.agent_counts}
        self.resets = 0
        self.slots: List[ScenarioVecEnv] = [self._new_slot(count) for count in self.agent_counts]
        self.rows = [slot.num_envs for slot in self.slots]
        self.layout = self.slots[0].layout
        self._resample_pending = False
        self._episode_ends: List[float] = []
        self._actions: Optional[np.ndarray] = None
        super().__init__(sum(self.rows), self.slots[0].observation_space, self.slots[0].action_space)

    def _new_slot(self, count: int) -> ScenarioVecEnv:
        pool = self.pools[count]
        scenario = pool[self.draws[count] % len(pool)]
        self.draws[count] += 1
        large = count in self.config.large_agent_counts
        envs = self.config.large_envs_per_agent_count if large else self.config.envs_per_agent_count
        return ScenarioVecEnv(envs, scenario, self.config, round_index=self.draws[count])

    def get_state(self) -> Dict[str, Any]:
        """What the rows continue from: the draw counts, the order generator, a pending
        redraw and each slot's simulator state (the slots' formations follow from the counts)."""
        return {"draws": dict(self.draws), "rng": self.rng.bit_generator.state, "resample": self._resample_pending,
                "slots": [slot.get_state() for slot in self.slots]}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._resample_pending = bool(state["resample"])
        for index, count in enumerate(self.agent_counts):
            self.draws[count] = int(state["draws"][count]) - 1
            self.slots[index] = self._new_slot(count)
            self.slots[index].set_state(state["slots"][index])

    def take_episode_ends(self) -> List[float]:
        """:meth:`ScenarioVecEnv.take_episode_ends` over every slot (episodes cut by a redraw
        are not counted: they did not end)."""
        ends, self._episode_ends = self._episode_ends, []
        return ends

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
            self._episode_ends.extend(slot.take_episode_ends())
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


def reward_scale(venv: VecEnv, config: PPOConfig) -> VecEnvWrapper:
    """``venv`` with its rewards times the configured scale (the env applies the transform)."""
    scale = float(config.reward_scale)

    class RewardScale(VecEnvWrapper):
        """The configured reward scale (not pickled with the normaliser: it lives in the config)."""

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            observations, rewards, dones, infos = self.venv.step_wait()
            return observations, (np.asarray(rewards, dtype=np.float64) * scale).astype(np.float32), dones, infos

    return RewardScale(venv)


class ResidualActions(VecEnvWrapper):
    """The residual policy's action: each row executes the expert's action for the row's
    observation (``law`` with ``gains``, :func:`formation_marl.prediction.law_action`) plus the
    learner's output times :func:`baselines.residual.correction_gate` (what
    :class:`baselines.residual.ResidualPolicy` computes at test time)."""

    def __init__(self, venv: VecEnv, gate_scale: float, gains: Optional[ExpertGains] = None, law: str = "expert",
                 dt: Optional[float] = None, lead: float = DEFAULT_LEAD):
        super().__init__(venv)
        self.layout = ObservationLayout.for_action_frame("frenet")
        self.gate_scale = float(gate_scale)
        self.gains = ExpertGains() if gains is None else gains
        self.law = law
        self.dt = dt
        self.lead = float(lead)
        self.last_observations: Optional[np.ndarray] = None

    def reset(self) -> np.ndarray:
        self.last_observations = self.venv.reset()
        return self.last_observations

    def step_async(self, actions: np.ndarray) -> None:
        observations = np.asarray(self.last_observations, dtype=np.float64)
        gate = correction_gate(observations, self.layout, self.gate_scale)
        corrections = np.asarray(actions, dtype=np.float64).reshape(observations.shape[0], 2)
        base = law_action(observations, self.layout, self.gains, self.law, self.dt, self.lead)
        self.venv.step_async(base + gate[:, None] * corrections)

    def step_wait(self) -> Any:
        observations, rewards, dones, infos = self.venv.step_wait()
        self.last_observations = observations
        return observations, rewards, dones, infos


def wrap_rows(venv: VecEnv, config: PPOConfig) -> VecEnvWrapper:
    """The rows as the normaliser sees them: the residual action (if any), then the reward scale."""
    if config.residual:
        venv = ResidualActions(venv, config.residual_gate_scale, residual_gains(config), config.law, config.dt,
                               config.law_lead)
    return reward_scale(venv, config)


def make_normalizer(venv: VecEnv, config: PPOConfig) -> VecNormalize:
    """The observation normaliser (and, from scratch, the return scale) around ``venv``:
    :mod:`baselines.normaliser`'s formula, with ``epsilon = obs_std_floor²``."""
    # Rewards are normalised by the running return scale only while the statistics learn
    # (from scratch); a warm start freezes BC's statistics and keeps the fixed scale alone.
    return VecNormalize(wrap_rows(venv, config), norm_obs=True, norm_reward=config.init is None,
                        clip_obs=NO_CLIP, gamma=config.gamma, epsilon=config.obs_std_floor ** 2)


def raw_env(normalizer: VecEnv) -> VecEnv:
    """The rows inside the normaliser and the wrappers."""
    while isinstance(normalizer, VecEnvWrapper):
        normalizer = normalizer.venv
    return normalizer


def residual_wrapper(normalizer: VecEnv) -> Optional[ResidualActions]:
    """The :class:`ResidualActions` wrapper inside ``normalizer``, if any."""
    while isinstance(normalizer, VecEnvWrapper):
        if isinstance(normalizer, ResidualActions):
            return normalizer
        normalizer = normalizer.venv
    return None
