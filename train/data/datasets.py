"""Data sets in quality tiers: collection, the native HDF5 format, a Minari export, and loaders.

``formation-marl dataset --quality expert|medium|mixed|random|replay`` records the episodes
of that tier's behaviour policy (:mod:`train.data.tiers`); every tier stores both what the
behaviour executed and the expert's label at every observation.

Native format (``--format native``, the default): one HDF5 file, ``DIR/dataset.hdf5``,
with OG-MARL's per-episode keys and shapes (``T`` steps, ``N`` agents):

| key | shape | what |
|---|---|---|
| ``episodes/<k>/observations`` | ``(T + 1, N, obs_dim)`` | each agent's observation, the start included |
| ``episodes/<k>/actions`` | ``(T, N, 2)`` | the expert's clean (clipped) Frenet-frame action at each observation: the label, in every tier |
| ``episodes/<k>/executed_actions`` | ``(T, N, 2)`` | what the behaviour policy sent to the environment (which clips it to the action box): what offline RL learns from |
| ``episodes/<k>/rewards`` | ``(T, N)`` | the environment's rewards |
| ``episodes/<k>/terminations``, ``truncations`` | ``(T, N)`` | the episode-end flags, per agent |
| ``episodes/<k>/state`` | ``(T + 1, 6N + 3)`` | the centralised state: ``p̄``, ``v̄``, ``a0``, ``R``, ``d``, ``Ω`` |

Each episode group has a ``scenario`` attribute (JSON: formation, target, start
distribution) and a ``behaviour`` attribute (JSON: ``policy``, the replay ``round``, and the
episode's behaviour ``score``). The file's ``metadata`` attribute (JSON) holds ``dataset_id``
(``formation/<task>/<quality>-v0``), ``format`` / ``format_version``, ``env_config``,
``scenarios``, ``seed``, ``noise``, ``episodes_per_scenario``, ``horizon``, ``expert_gains``,
``dt``, ``package_version``, ``quality``, ``behaviour_policy`` (in words),
``behaviour_score`` (the mean log-scale score of the stored episodes against the expert
and the zero policy from the same starts) and ``behaviour_score_by_part`` (per behaviour of
``mixed``, per round of ``replay``), ``ref_min_score`` and ``ref_max_score`` (the mean
episode return of the zero policy and of the expert on the same starts; a return is the sum
over steps of the agents' mean reward) and ``complete`` (written last: a file without it
does not load). A file written before the tiers has no ``quality``: it loads as ``expert``.

Minari format (``--format minari``, needs the ``[data]`` extra): the parameter-sharing
view, one Minari episode per agent and episode, under ``DIR`` as a Minari root:
``MINARI_DATASETS_PATH=DIR`` then ``minari.load_dataset("formation/<task>/<quality>-v0")``,
or :func:`load_minari` here. Its ``actions`` are the **executed** actions (the convention
of D4RL and Minari, what offline RL needs: the action that produced each next observation
and reward); the expert's label is ``infos["expert_action"]``, ``(T + 1, 2)`` like the
observations, NaN after the last step. The reference and behaviour scores are in its metadata.

Both are written to a temporary name beside the destination and moved into place, so an
interrupted write leaves nothing that loads.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from baselines import LimitCycleExpert
from formation_marl import FormationSimulator, __version__
from formation_marl.io import atomic_write
from train.data.collect import Episode, flat_rows
from train.data.family import TrainingScenario
from train.data.tiers import QUALITIES, collect_tier

__all__ = [
    "DATASET_FORMAT",
    "DATASET_FORMAT_VERSION",
    "NATIVE_FILE",
    "DatasetError",
    "ExpertDataset",
    "Transitions",
    "collect_dataset",
    "dataset_id",
    "write_native",
    "load_native",
    "write_minari",
    "load_minari",
    "load_dataset",
    "MINARI_EXTRA_MESSAGE",
]

DATASET_FORMAT = "formation-marl-expert-dataset"
DATASET_FORMAT_VERSION = 1
NATIVE_FILE = "dataset.hdf5"
BEHAVIOUR_KEYS = ("quality", "behaviour_policy", "behaviour_score")
EPISODE_KEYS = ("observations", "actions", "executed_actions", "rewards", "terminations", "truncations", "state")
MINARI_EXTRA_MESSAGE = (
    "the minari format needs the optional dependency minari (Python >= 3.11, numpy >= 2): "
    "pip install 'formation-marl[data]'"
)


class DatasetError(ValueError):
    """A data set file that cannot be read or written; the message names the file and says why."""


@dataclass
class ExpertDataset:
    """Episodes and their metadata (see the module doc for the keys)."""

    episodes: List[Episode]
    metadata: Dict[str, Any]

    @property
    def num_agent_steps(self) -> int:
        return sum(episode.num_steps * episode.num_agents for episode in self.episodes)

    @property
    def quality(self) -> str:
        return str(self.metadata.get("quality", "expert"))

    def flat(self, dtype: Any = np.float64) -> Tuple[np.ndarray, np.ndarray]:
        """The parameter-sharing view of every episode (:func:`train.data.collect.flat_rows`):
        observations and the expert's labels."""
        return flat_rows(self.episodes, dtype)

    def transitions(self, dtype: Any = np.float32) -> Transitions:
        """Every agent-step as an offline-RL transition (see :class:`Transitions`)."""
        parts = []
        for episode in self.episodes:
            observations = episode.observations
            obs_dim = observations.shape[-1]
            parts.append((observations[:-1].reshape(-1, obs_dim), episode.executed_actions.reshape(-1, 2),
                          episode.actions.reshape(-1, 2), episode.rewards.reshape(-1),
                          observations[1:].reshape(-1, obs_dim), episode.terminations.reshape(-1)))
        columns = [np.concatenate(column) for column in zip(*parts)]
        return Transitions(*(column.astype(dtype, copy=False) for column in columns[:5]), columns[5].astype(bool))


class Transitions(NamedTuple):
    """The parameter-sharing view for offline RL: row ``m`` is one agent at one step, ``M`` rows.

    Attributes:
        observations: ``(M, obs_dim)``; actions: ``(M, 2)`` the executed actions;
        expert_actions: ``(M, 2)`` the expert's labels; rewards: ``(M,)``;
        next_observations: ``(M, obs_dim)``; terminals: ``(M,)`` bool, the episode terminated
            at this step (a truncated episode's last step is not terminal: it bootstraps).
    """

    observations: np.ndarray
    actions: np.ndarray
    expert_actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray


def dataset_id(name: str, quality: str = "expert") -> str:
    """``formation/<name>/<quality>-v0`` (``name``: a task like ``paper-1`` or ``family-general``)."""
    return f"formation/{name}/{quality}-v0"


def collect_dataset(
    name: str,
    scenarios: Sequence[TrainingScenario],
    episodes: int,
    seed: int,
    horizon: int,
    noise: float = 0.0,
    progress: Any = None,
    near_ring_episodes: Optional[int] = None,
    quality: str = "expert",
) -> ExpertDataset:
    """Run tier ``quality``'s behaviour on ``episodes`` starts of each scenario and return the
    data set with its metadata (:mod:`train.data.tiers`).

    Args:
        name: the data set's task or family name (``paper-1``, ``family-general``).
        episodes: starts per scenario; ``near_ring_episodes`` (default: ``episodes``) for
            the near-ring scenarios of large formations.
        noise: DART noise on the expert tier's executed actions.
        progress: an optional ``tqdm`` bar, advanced by one per scenario (and replay round).
    """
    if quality not in QUALITIES:
        raise ValueError(f"unknown quality {quality!r}; known: {', '.join(QUALITIES)}")
    counts = [episodes if scenario.start_spread is None or near_ring_episodes is None else near_ring_episodes
              for scenario in scenarios]
    tier = collect_tier(quality, scenarios, counts, seed, horizon, noise=noise, progress=progress)
    collected = tier.episodes
    first = scenarios[0]
    config = first.env_config(horizon)
    gains = LimitCycleExpert(FormationSimulator(1, config)).gains
    env_config = config.to_dict()
    metadata = {
        "dataset_id": dataset_id(name, quality),
        "format": DATASET_FORMAT,
        "format_version": DATASET_FORMAT_VERSION,
        "name": name,
        "env_config": {key: value for key, value in env_config.items() if key != "formation"}
        if len(scenarios) > 1 else env_config,
        "formation": env_config["formation"] if len(scenarios) == 1 else None,
        "scenarios": [scenario.describe() for scenario in scenarios],
        "seed": int(seed),
        "episodes_per_scenario": int(episodes),
        "near_ring_episodes": None if near_ring_episodes is None else int(near_ring_episodes),
        "horizon": int(horizon),
        "noise": float(noise),
        "expert_gains": {"lam1": gains.lam1, "lam2": gains.lam2, "mu": gains.mu, "sigma": gains.sigma},
        "dt": float(config.dt),
        "package_version": __version__,
        **tier.metadata(quality),
        "num_episodes": len(collected),
        "num_agent_steps": sum(e.num_steps * e.num_agents for e in collected),
    }
    return ExpertDataset(collected, metadata)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return repr(value)


def _json(value: Any) -> str:
    return json.dumps(value, default=_json_default, allow_nan=False)


def write_native(path: str, dataset: ExpertDataset) -> str:
    """Write ``dataset`` to the HDF5 file ``path`` atomically; returns ``path``."""
    import h5py

    def write(temporary: str) -> None:
        with h5py.File(temporary, "w") as handle:
            group = handle.create_group("episodes")
            for index, episode in enumerate(dataset.episodes):
                child = group.create_group(f"{index:06d}")
                for key in EPISODE_KEYS:
                    child.create_dataset(key, data=getattr(episode, key))
                child.attrs["scenario"] = _json(episode.scenario)
                child.attrs["behaviour"] = _json(episode.behaviour)
            handle.attrs["metadata"] = _json(dataset.metadata)
            # Written last: a file cut short before this point has no marker and is refused.
            handle.attrs["complete"] = True

    return atomic_write(path, write)


def _native_path(path: str) -> str:
    return os.path.join(path, NATIVE_FILE) if os.path.isdir(path) else path


def load_native(path: str) -> ExpertDataset:
    """Read a native data set (``path``: the ``.hdf5`` file or its folder).

    Raises:
        DatasetError: missing, not HDF5, truncated, foreign, incomplete or of another format version.
    """
    import h5py

    file_path = _native_path(path)
    if not os.path.isfile(file_path):
        raise DatasetError(f"data set not found: {file_path}")
    try:
        handle = h5py.File(file_path, "r")
    except OSError as error:
        raise DatasetError(f"cannot read data set {file_path}: not an HDF5 file or truncated ({error})") from None
    with handle:
        if "metadata" not in handle.attrs:
            raise DatasetError(f"cannot read data set {file_path}: not a formation-marl data set (no metadata attribute)")
        try:
            metadata = json.loads(handle.attrs["metadata"])
        except (TypeError, ValueError):
            raise DatasetError(f"cannot read data set {file_path}: its metadata is not JSON") from None
        if not isinstance(metadata, dict) or metadata.get("format") != DATASET_FORMAT:
            raise DatasetError(
                f"cannot read data set {file_path}: not a formation-marl data set (format {DATASET_FORMAT!r} expected)"
            )
        if metadata.get("format_version") != DATASET_FORMAT_VERSION:
            raise DatasetError(
                f"cannot read data set {file_path}: format version {metadata.get('format_version')!r}, "
                f"this package reads version {DATASET_FORMAT_VERSION}"
            )
        if not handle.attrs.get("complete", False) or "episodes" not in handle:
            raise DatasetError(f"cannot read data set {file_path}: incomplete (its write did not finish)")
        episodes = []
        try:
            for key in sorted(handle["episodes"]):
                group = handle["episodes"][key]
                arrays = {name: np.asarray(group[name]) for name in EPISODE_KEYS}
                behaviour = json.loads(group.attrs["behaviour"]) if "behaviour" in group.attrs else {}
                episodes.append(Episode(**arrays, scenario=json.loads(group.attrs["scenario"]), behaviour=behaviour))
        except (KeyError, OSError, ValueError) as error:
            raise DatasetError(f"cannot read data set {file_path}: damaged episode ({type(error).__name__}: {error})") from None
    return ExpertDataset(episodes, metadata)


def _require_minari() -> Any:
    try:
        import minari
    except ImportError:
        raise DatasetError(MINARI_EXTRA_MESSAGE) from None
    return minari


def write_minari(root: str, dataset: ExpertDataset) -> str:
    """Write the parameter-sharing view of ``dataset`` as a Minari data set under the root
    folder ``root`` (one Minari episode per agent and episode); returns the data set's folder.

    The data set is built in a temporary root inside ``root`` and moved into place (an
    existing data set of the same id is replaced).
    """
    minari = _require_minari()
    import gymnasium
    from minari.data_collector import EpisodeBuffer

    identifier = dataset.metadata["dataset_id"]
    obs_dim = dataset.episodes[0].observations.shape[-1]
    max_acceleration = float(dataset.metadata["env_config"].get("max_acceleration", 20.0))
    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    action_space = gymnasium.spaces.Box(-max_acceleration, max_acceleration, (2,), np.float64)
    buffers = []
    for episode in dataset.episodes:
        for agent in range(episode.num_agents):
            buffers.append(
                EpisodeBuffer(
                    id=len(buffers),
                    observations=episode.observations[:, agent],
                    actions=np.clip(episode.executed_actions[:, agent], -max_acceleration, max_acceleration),
                    rewards=episode.rewards[:, agent],
                    terminations=episode.terminations[:, agent],
                    truncations=episode.truncations[:, agent],
                    infos={"expert_action": np.concatenate([episode.actions[:, agent], np.full((1, 2), np.nan)])},
                )
            )
    destination = os.path.join(root, *identifier.split("/"))
    os.makedirs(root, exist_ok=True)
    staging = tempfile.mkdtemp(dir=root, prefix=".tmp-minari-")
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = staging
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            created = minari.create_dataset_from_buffers(
                dataset_id=identifier,
                buffer=buffers,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name=dataset.metadata.get("behaviour_policy", "limit-cycle expert"),
                author="formation-marl",
                author_email="n/a",
                code_permalink="n/a",
                description=f"formation-marl data set {identifier}, one episode per agent (parameter sharing); "
                            "actions: the executed actions; infos['expert_action']: the expert's labels",
            )
        # Minari keeps reference scores only when it can build the environment from a
        # Gymnasium spec, which a multi-agent task has not: set them on the storage directly.
        extra = {key: dataset.metadata[key] for key in ("ref_min_score", "ref_max_score") + BEHAVIOUR_KEYS
                 if key in dataset.metadata}
        extra["formation_marl"] = _json(dataset.metadata)
        created.storage.update_metadata(extra)
        if os.path.isdir(destination):
            shutil.rmtree(destination)
        os.makedirs(os.path.dirname(destination), exist_ok=True)
        os.replace(os.path.join(staging, *identifier.split("/")), destination)
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
        shutil.rmtree(staging, ignore_errors=True)
    return os.path.join(root, *identifier.split("/"))


def load_minari(root: str, identifier: Optional[str] = None) -> Any:
    """``minari.load_dataset(identifier)`` with ``root`` as the Minari data set root; the only
    data set under ``root`` when ``identifier`` is omitted."""
    minari = _require_minari()
    if identifier is None:
        found = [os.path.relpath(folder, root) for folder, names, _ in os.walk(root) if "data" in names
                 and os.path.isfile(os.path.join(folder, "data", "metadata.json"))]
        if len(found) != 1:
            raise DatasetError(f"cannot read Minari data set under {root}: expected one data set, found {len(found)}")
        identifier = found[0].replace(os.sep, "/")
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(root)
    try:
        return minari.load_dataset(identifier)
    except (FileNotFoundError, ValueError, KeyError, OSError) as error:
        raise DatasetError(f"cannot read Minari data set {identifier} under {root}: {error}") from None
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def load_dataset(path: str) -> ExpertDataset:
    """A native data set by file or folder (see :func:`load_native`)."""
    return load_native(path)
