"""``formation-marl train rllib``: PPO with one shared policy on Ray RLlib, locally or on a Ray cluster.

    formation-marl train rllib --task paper-1-v1 --iterations 20 --num-env-runners 2 --seed 0 --out runs/rllib-paper-1
    formation-marl train rllib --family small --iterations 50 --num-env-runners 8 --seed 0 --out runs/rllib-small \\
        --address 10.0.0.1:6379
    formation-marl train --resume runs/rllib-paper-1

RLlib's current API stack: an ``RLModule`` trained by a ``Learner`` in this process, and
``R`` env-runner processes (actors) that sample episodes. Every agent maps to one policy,
``shared``, so the learned network is one MLP ``observation -> Frenet-frame acceleration``,
as the other trainers learn. The environment is one of:

* ``batched`` (default): :class:`BatchedFormationEnv`, a ``MultiAgentEnv`` over the batched
  simulator, ``batch_formations`` formations of ``N`` agents stepped as one array (agent
  ids ``f{b}/agent_{i}``);
* ``pettingzoo``: :func:`formation_marl.parallel_env` through RLlib's ``ParallelPettingZooEnv``,
  as :class:`FormationPettingZooEnv`, which seeds the construction-time reset and renders
  with PettingZoo's signature.

Observations reach the network normalised by a fixed mean and standard deviation measured
from expert rollouts on the training formations before training (seeded by the run's seed,
never from the evaluation suite's starts); the statistics are saved with every checkpoint.
The policy acts deterministically (the Gaussian's mean) when exported or evaluated.

The output folder ``--out DIR`` is a :mod:`train.common.shell` run folder (``config.json``,
``run.json``, and ``log.csv`` with ``tensorboard/`` of :mod:`train.common.run_logger`: one row per
iteration, ``step`` and ``agent_steps`` the agent-steps sampled so far, each also trained
on, ``charts/episode_return_mean`` (summed over an episode's agents), the seconds of the
iteration, its sampling and its learner update, the healthy and restarted env runners). It
also holds:

| file | what |
|---|---|
| ``normaliser.json`` | the observation normaliser measured before training, with the run's config |
| ``checkpoint/`` | RLlib's checkpoint (``Algorithm.save_to_path``), replaced atomically every ``checkpoint_every`` iterations, with ``formation_marl_policy.json`` (normaliser, spaces) inside |
| ``policy.pt`` | the policy in the :mod:`baselines.checkpoints` MLP format (read by ``formation-marl eval --policy DIR`` without Ray) |
| ``snapshots/step_K.pt`` | the policy after ``K`` sampled agent-steps, for learning curves (``snapshots.json`` lists step and wall clock) |
| ``env_runner_pids.json`` | the process id of each env runner (refreshed every iteration) |

Faults: a lost env runner is restarted (``restart_failed_env_runners``) and the run goes on;
a run killed whole continues from its last checkpoint with ``formation-marl train --resume
DIR``. Exit codes: 0
on success, 2 for a usage error (bad flag or value, unknown task or family, unreachable
cluster address, an existing output, Ray not installed).

Ray is imported when a run starts (:mod:`train.rllib.envs` and the RLlib calls below), so the
rest of the project, and this module's config and flags, work without it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from baselines.checkpoints import RLLIB_POLICY_METADATA, TRAINING_CHECKPOINT
from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger, read_log
from train.common.shell import LOG_FILE, TENSORBOARD_FOLDER, ConfigError, RunFolder, Trainer
from train.data.family import training_task_scenario
from train.rllib.config import ENV_KINDS, RLlibConfig, measure_normalizer

__all__ = [
    "RLlibConfig",
    "RLLIB_TRAINER",
    "ENV_KINDS",
    "CHECKPOINT_FOLDER",
    "NORMALISER_FILE",
    "POLICY_METADATA_FILE",
    "POLICY_ID",
    "train_rllib",
    "export_policy",
    "measure_normalizer",
    "training_task_scenario",
    "build_algorithm_config",
    "check_address",
    "count_absent_agents_as_zero",
]

POLICY_ID = "shared"
CHECKPOINT_FOLDER = "checkpoint"
NORMALISER_FILE = "normaliser.json"
PIDS_FILE = "env_runner_pids.json"
SNAPSHOT_FOLDER = "snapshots"
SNAPSHOT_INDEX = "snapshots.json"
# Written into RLlib's checkpoint folder, so that the checkpoint alone can be evaluated.
POLICY_METADATA_FILE = RLLIB_POLICY_METADATA
# An unreachable cluster address is refused after this long instead of Ray's minute of retries.
ADDRESS_TIMEOUT_S = 3.0
RAY_MISSING_MESSAGE = (
    "Ray RLlib is not installed; install the extra in a venv of its own: "
    "pip install torch==2.13.0 && pip install -e '.[rllib]'"
)


# ---------------------------------------------------------------------------- RLlib config
def _map_to_shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    return POLICY_ID


def build_algorithm_config(config: RLlibConfig, normaliser: ObservationNormaliser):
    """RLlib's ``PPOConfig`` for this run (new API stack, one shared module)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from train.rllib.envs import ENV_NAME

    env_config = {"run": dataclasses.asdict(config), **normaliser.checkpoint_fields()}
    model_config = {"fcnet_hiddens": list(config.hidden_sizes), "fcnet_activation": config.activation,
                    "head_fcnet_hiddens": [], "vf_share_layers": False}
    return (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        # Actions are accelerations clipped by the env itself (a documented clip); RLlib's own
        # squashing would make the exported network's output differ from the env's input.
        .environment(ENV_NAME, env_config=env_config, normalize_actions=False, clip_actions=False)
        .framework("torch")
        .env_runners(num_env_runners=config.num_env_runners, num_envs_per_env_runner=config.num_envs_per_env_runner,
                     num_cpus_per_env_runner=1, rollout_fragment_length="auto")
        .learners(num_learners=0)
        # Batches and minibatches in agent-steps, as the SB3 trainer counts them.
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=_map_to_shared_policy, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec(model_config=model_config)}))
        .training(lr=config.learning_rate, gamma=config.gamma, lambda_=config.gae_lambda,
                  train_batch_size_per_learner=config.train_batch_size, minibatch_size=config.minibatch_size,
                  num_epochs=config.n_epochs, clip_param=config.clip_range, entropy_coeff=config.ent_coef,
                  vf_clip_param=config.vf_clip_param)
        .fault_tolerance(restart_failed_env_runners=True, max_num_env_runner_restarts=100,
                         delay_between_env_runner_restarts_s=1.0)
        .debugging(seed=config.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=20)
        # Agents absent from a whole sample() count 0 steps, not NaN (ray-project/ray issue 62635).
        .callbacks(on_sample_end=count_absent_agents_as_zero)
    )


def count_absent_agents_as_zero(*, metrics_logger: Any = None, env_runner: Any = None, **kwargs: Any) -> int:
    """RLlib ``on_sample_end`` callback: log 0 agent-steps for each agent this env runner has
    stepped before but that took no step in the ``sample()`` call just ended; returns how many.

    An env runner's ``MetricsLogger`` keeps a per-agent sum under ``num_agent_steps_sampled``
    for every agent id it ever stepped, and each ``get_metrics()`` empties them; an agent with
    no step since reduces to NaN, and PPO's ``synchronous_parallel_sample`` (which, with
    ``count_steps_by="agent_steps"``, adds the per-agent counts up with ``int()``) raises
    ``ValueError: cannot convert float NaN to integer`` (ray-project/ray issue 62635). The
    batched env drops a formation's agents once it ends, and a family's smaller formations
    leave the larger ones' agent ids unused, so whole ``sample()`` calls miss known agents.
    The callback runs inside ``sample()`` before ``get_metrics()``, so each count is a number.
    """
    from ray.rllib.utils.metrics import NUM_AGENT_STEPS_SAMPLED

    logger = metrics_logger if metrics_logger is not None else getattr(env_runner, "metrics", None)
    if logger is None:
        return 0
    absent = 0
    for agent_id, count in dict(logger.peek(NUM_AGENT_STEPS_SAMPLED, default={}) or {}).items():
        try:
            missing = math.isnan(float(count))
        except (TypeError, ValueError):
            continue
        if missing:
            logger.log_value((NUM_AGENT_STEPS_SAMPLED, agent_id), 0, reduce="sum")
            absent += 1
    return absent


# ---------------------------------------------------------------------------- export
def _module_linears(module: Any) -> List[Any]:
    """The policy's ``torch.nn.Linear`` layers in order: actor encoder, then the action head."""
    encoder = getattr(module.encoder, "actor_encoder", module.encoder)
    layers = [layer for layer in encoder.modules() if isinstance(layer, torch.nn.Linear)]
    layers += [layer for layer in module.pi.modules() if isinstance(layer, torch.nn.Linear)]
    return layers


def module_to_mlp(module: Any, obs_dim: int, hidden_sizes: Sequence[int], activation: str) -> Any:
    """The deterministic policy of an RLlib PPO torch module as a :func:`baselines.networks.build_mlp`
    network: the actor's layers and the mean half of the Gaussian head.

    Raises:
        RuntimeError: the module's layers do not match ``hidden_sizes``, or the copy does not
            reproduce the module's action mean.
    """
    network = build_mlp(obs_dim, hidden_sizes, activation)
    targets = [layer for layer in network if isinstance(layer, torch.nn.Linear)]
    sources = _module_linears(module)
    if len(sources) != len(targets):
        raise RuntimeError(f"the RLlib module has {len(sources)} linear layers, the MLP {len(targets)}")
    with torch.no_grad():
        for source, target in zip(sources[:-1], targets[:-1]):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
        # The head's output is (mean, log_std) of a diagonal Gaussian: the first two rows are the mean.
        targets[-1].weight.copy_(sources[-1].weight[:2])
        targets[-1].bias.copy_(sources[-1].bias[:2])
        probe = torch.randn(64, obs_dim, generator=torch.Generator().manual_seed(0))
        expected = module.forward_inference({"obs": probe})["action_dist_inputs"][:, :2]
        error = float((network(probe) - expected).abs().max())
    if error > 1e-5:
        raise RuntimeError(f"the exported MLP differs from the RLlib module's action mean by {error:.3g}")
    return network


def export_policy(module: Any, path: str, run: Mapping[str, Any], extra: Optional[Dict[str, Any]] = None) -> str:
    """Write the RLlib module's deterministic policy as a ``.pt`` MLP checkpoint (normaliser included)."""
    config = RLlibConfig(**run["config"])
    obs_dim = len(run["obs_mean"])
    network = module_to_mlp(module, obs_dim, config.hidden_sizes, config.activation)
    metadata = policy_metadata("rllib", "rllib-ppo", config.name, run["config"], **(extra or {}))
    normaliser = ObservationNormaliser(np.asarray(run["obs_mean"], dtype=np.float64), np.asarray(run["obs_std"], dtype=np.float64))
    return write_policy(path, network, obs_dim, config.hidden_sizes, config.activation, metadata, normaliser)


def load_rllib_module(checkpoint: str):
    """The shared policy's RLModule from an RLlib algorithm checkpoint folder (no Ray cluster needed)."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    folder = os.path.join(checkpoint, "learner_group", "learner", "rl_module", POLICY_ID)
    return RLModule.from_checkpoint(folder)


# ---------------------------------------------------------------------------- run folder
def _save_checkpoint(algorithm: Any, folder: RunFolder, run: Mapping[str, Any], state: Mapping[str, Any]) -> str:
    """RLlib's checkpoint into ``checkpoint/``, replaced whole (:meth:`RunFolder.save_folder`)."""

    def write(path: str) -> None:
        algorithm.save_to_path(os.path.abspath(path))
        with open(os.path.join(path, POLICY_METADATA_FILE), "w", encoding="utf-8") as stream:
            json.dump({**run, **state, "policy_id": POLICY_ID}, stream)

    return folder.save_folder(CHECKPOINT_FOLDER, write)


def _env_runner_pids(algorithm: Any) -> Dict[str, int]:
    try:
        results = algorithm.env_runner_group.foreach_env_runner(
            lambda runner: (runner.worker_index, os.getpid()), local_env_runner=False)
    except Exception:  # an env runner lost at this moment: the next iteration refreshes the list
        return {}
    return {str(index): int(pid) for index, pid in results}


def _metric(result: Mapping[str, Any], *path: str, default: Any = "") -> Any:
    value: Any = result
    for key in path:
        if not isinstance(value, Mapping) or key not in value:
            return default
        value = value[key]
    return value


# ---------------------------------------------------------------------------- cluster
def check_address(address: str, timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """Refuse an address whose Ray head does not answer within ``timeout`` seconds.

    ``auto`` (a cluster started on this machine) is left to Ray; ``HOST:PORT`` and
    ``ray://HOST:PORT`` are probed with one TCP connection, because Ray itself retries an
    unreachable head for about a minute.
    """
    if address == "auto":
        return
    text = address[len("ray://"):] if address.startswith("ray://") else address
    host, separator, port_text = text.rpartition(":")
    if not separator or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ConfigError(f"address must be HOST:PORT, ray://HOST:PORT or auto, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout):
            pass
    except OSError as error:
        raise ConfigError(
            f"no Ray cluster answers at {address} within {timeout:g} s ({error.strerror or error}); "
            "start one with `ray start --head` there, or leave --address out to run on this machine"
        ) from None


def _init_ray(address: Optional[str], num_env_runners: int) -> None:
    import ray

    if ray.is_initialized():
        return
    if address is None:
        # Logical CPUs, one per env runner and one for this process, even on a smaller machine:
        # the processes share the cores, they never wait for a free one.
        # "local": a private instance, even where `ray start` runs a cluster on this machine
        # (a bare ray.init() would join that one).
        ray.init(address="local", num_cpus=num_env_runners + 1, include_dashboard=False, logging_level="ERROR",
                 log_to_driver=False, configure_logging=True)
        return
    try:
        ray.init(address=address, logging_level="ERROR", log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONWARNINGS": "ignore::DeprecationWarning"}})
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise ConfigError(f"cannot join the Ray cluster at {address}: {error}") from None


# ---------------------------------------------------------------------------- training
LOG_COLUMNS = ("iteration", "charts/episode_return_mean", "charts/iteration_seconds", "charts/sample_seconds",
               "charts/learn_seconds", "charts/healthy_env_runners", "charts/env_runner_restarts")


def _number(value: Any) -> Optional[float]:
    if isinstance(value, Mapping):
        return float(sum(value.values()))
    return float(value) if isinstance(value, (int, float)) else None


def _start(config: RLlibConfig, folder: RunFolder, resume: bool) -> Tuple[Any, Dict[str, Any], float]:
    """The algorithm (built, or restored from the last checkpoint), the run record and the
    seconds trained before."""
    checkpoint = folder.latest_folder(CHECKPOINT_FOLDER, POLICY_METADATA_FILE) if resume else None
    if checkpoint is None:
        if resume:
            print(f"no checkpoint in {folder.path} yet: starting the run again")
            folder.discard(LOG_FILE, TENSORBOARD_FOLDER, SNAPSHOT_FOLDER)
        normaliser = measure_normalizer(config)
        run = {"config": dataclasses.asdict(config), "seed": config.seed, **normaliser.checkpoint_fields()}
        folder.save_json(NORMALISER_FILE, run)
        return build_algorithm_config(config, normaliser).build_algo(), run, 0.0
    with open(folder.file(NORMALISER_FILE), encoding="utf-8") as handle:
        run = json.load(handle)
    with open(os.path.join(checkpoint, POLICY_METADATA_FILE), encoding="utf-8") as handle:
        state = json.load(handle)
    # Built from this code's config, then given the checkpoint's state (weights, optimiser,
    # connector states, metrics, iteration), rather than from the config pickled in the
    # checkpoint: a checkpoint written before a config fix is resumed with the fix.
    normaliser = ObservationNormaliser.from_checkpoint(run["obs_mean"], run["obs_std"])
    algorithm = build_algorithm_config(config, normaliser).build_algo()
    algorithm.restore_from_path(os.path.abspath(checkpoint))
    _prune_snapshots(folder, algorithm.iteration)
    print(f"resuming {folder.path} from iteration {algorithm.iteration} of {config.iterations}")
    return algorithm, run, float(state.get("total_seconds", 0.0))


def train_rllib(config: RLlibConfig, out: str, resume: bool = False) -> str:
    """Train (or continue) the validated ``config`` in ``out``; returns the path of ``policy.pt``."""
    folder = RunFolder(out, OUTPUTS)
    if not resume:
        folder.start("rllib", config, [])
    return _train(config, folder, resume)


def _train(config: RLlibConfig, folder: RunFolder, resume: bool) -> str:
    import ray

    from train.rllib.envs import register

    _init_ray(config.address, config.num_env_runners)
    try:
        register()
        algorithm, run, elapsed_before = _start(config, folder, resume)
        started = time.perf_counter()
        logger = RunLogger(folder, LOG_COLUMNS, resume_step=_last_step(folder, algorithm.iteration) if resume else None)
        folder.save_json(PIDS_FILE, _env_runner_pids(algorithm))
        policy_path = folder.file(TRAINING_CHECKPOINT)
        snapshots = _load_snapshot_index(folder)
        while algorithm.iteration < config.iterations:
            before = time.perf_counter()
            result = algorithm.train()
            iteration = int(algorithm.iteration)
            total = elapsed_before + time.perf_counter() - started
            steps = int(_number(_metric(result, "env_runners", "num_agent_steps_sampled_lifetime", default=0)) or 0)
            logger.log(step=steps, agent_steps=steps, wall_seconds=total, iteration=iteration, **{
                "charts/episode_return_mean": _number(_metric(result, "env_runners", "episode_return_mean")),
                "charts/iteration_seconds": time.perf_counter() - before,
                "charts/sample_seconds": _number(_metric(result, "timers", "env_runner_sampling_timer")),
                "charts/learn_seconds": _number(_metric(result, "timers", "learner_update_timer")),
                "charts/healthy_env_runners": _number(_metric(result, "fault_tolerance", "num_healthy_workers")),
                "charts/env_runner_restarts": _number(_metric(result, "fault_tolerance", "num_remote_worker_restarts")),
            })
            folder.save_json(PIDS_FILE, _env_runner_pids(algorithm))
            print(f"iteration {iteration}/{config.iterations}: {steps} agent-steps, {time.perf_counter() - before:.3g} s")
            if iteration % config.checkpoint_every_iterations == 0 or iteration >= config.iterations:
                module = algorithm.get_module(POLICY_ID)
                # ``step`` and ``train_seconds`` are what ``formation-marl curves`` reads from a snapshot.
                extra = {"iteration": iteration, "step": steps, "train_seconds": round(total, 3)}
                snapshot = folder.file(SNAPSHOT_FOLDER, f"step_{steps:010d}.pt")
                export_policy(module, snapshot, run, extra)
                snapshots = [entry for entry in snapshots if entry["iteration"] < iteration]
                snapshots.append({"iteration": iteration, "step": steps, "wall_seconds": round(total, 3),
                                  "path": os.path.relpath(snapshot, folder.path)})
                folder.save_json(os.path.join(SNAPSHOT_FOLDER, SNAPSHOT_INDEX), snapshots)
                export_policy(module, policy_path, run, extra)
                _save_checkpoint(algorithm, folder, run, {"iteration": iteration, "total_seconds": total})
        if not os.path.exists(policy_path):
            export_policy(algorithm.get_module(POLICY_ID), policy_path, run, {"iteration": int(algorithm.iteration)})
        logger.close()
        algorithm.stop()
        return policy_path
    finally:
        ray.shutdown()


def _last_step(folder: RunFolder, iteration: int) -> int:
    """The ``step`` logged at ``iteration`` (the checkpoint's), so later rows are dropped on resume."""
    path = folder.file(LOG_FILE)
    rows = [row for row in read_log(path) if int(row["iteration"]) <= iteration] if os.path.exists(path) else []
    return int(rows[-1]["step"]) if rows else 0


def _prune_snapshots(folder: RunFolder, iteration: int) -> None:
    """Remove the snapshots a killed run wrote after its last checkpoint (``iteration``), so a
    learning curve of the resumed run holds each iteration once."""
    snapshots = folder.file(SNAPSHOT_FOLDER)
    if not os.path.isdir(snapshots):
        return
    kept = [entry for entry in _load_snapshot_index(folder) if entry["iteration"] <= iteration]
    keep = {os.path.basename(entry["path"]) for entry in kept}
    for name in os.listdir(snapshots):
        if name.endswith(".pt") and name not in keep:
            os.remove(os.path.join(snapshots, name))
    folder.save_json(os.path.join(SNAPSHOT_FOLDER, SNAPSHOT_INDEX), kept)


def _load_snapshot_index(folder: RunFolder) -> List[Dict[str, Any]]:
    path = folder.file(SNAPSHOT_FOLDER, SNAPSHOT_INDEX)
    if not os.path.exists(path):
        return []
    with open(path, encoding="utf-8") as handle:
        return list(json.load(handle))


def _run(config: RLlibConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    torch.set_num_threads(config.threads)  # the driver's learner; env runners keep one thread each
    return _train(config, folder, resume)


def _preflight(config: RLlibConfig) -> None:
    """Ray must be installed, and a cluster's head must answer."""
    try:
        import ray.rllib  # noqa: F401
    except ImportError:
        raise ConfigError(RAY_MISSING_MESSAGE) from None
    if config.address is not None:
        check_address(config.address)


OUTPUTS = (NORMALISER_FILE, PIDS_FILE, TRAINING_CHECKPOINT, SNAPSHOT_FOLDER, CHECKPOINT_FOLDER + "*")
RLLIB_TRAINER = Trainer(
    "rllib", RLlibConfig,
    "PPO with one shared policy on Ray RLlib, on this machine or a Ray cluster (--address).",
    _run, OUTPUTS, preflight=_preflight,
)
