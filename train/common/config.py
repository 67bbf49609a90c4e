"""The config base of every trainer: shared fields declared once, bounds declared beside each field.

A trainer's config is a dataclass deriving from :class:`TrainerConfig` (or :class:`NetworkConfig`
for one that trains a network, with :class:`train.data.source.ScenarioFields` for one that trains
on a task or a family). Each field is declared with its bounds::

    steps: int = integer(20_000, minimum=1)
    \"\"\"Minibatch steps.\"\"\"

and :meth:`TrainerConfig.validate` checks every declared bound once, with the field and the value
in the message (``steps must be an integer >= 1, got 0``), then the checks that span several
fields (:meth:`TrainerConfig.check`, written by the trainer). The field's docstring is its
``--help`` text (tyro reads it).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Dict, List, Mapping, Optional, Sequence, Tuple, Type, TypeVar

from baselines.normaliser import OBS_STD_FLOOR
from formation_marl import EnvConfig
from formation_marl.controller import ExpertGains
from formation_marl.validation import is_integer, is_real_number

__all__ = [
    "ConfigError",
    "Bounds",
    "integer",
    "number",
    "choice",
    "switch",
    "integers",
    "numbers",
    "check_declared_bounds",
    "TrainerConfig",
    "NetworkConfig",
    "PPOFields",
    "read_config_file",
    "config_from_values",
    "law_gains",
    "parse_env_fields",
    "check_env_fields",
]

BOUNDS_KEY = "formation_marl_bounds"
ConfigT = TypeVar("ConfigT")


class ConfigError(ValueError):
    """A configuration value or file that cannot start a run; the message names the field or file."""


@dataclass(frozen=True)
class Bounds:
    """What one field may hold; :meth:`check` raises :class:`ConfigError` naming the field and value.

    Attributes:
        kind: ``integer``, ``number``, ``choice``, ``switch`` (true or false), ``integers`` or
            ``numbers`` (a list whose every element is bounded).
        minimum: the smallest value allowed (inclusive), or ``None``.
        above: a value the field must exceed (exclusive), or ``None``.
        maximum: the largest value allowed (inclusive), or ``None``.
        choices: the allowed values of a ``choice``.
        optional: ``None`` is allowed too (written ``null`` in a config file).
        non_empty: a list must hold at least one element.
        distinct_sorted: a list is replaced by its sorted distinct values.
    """

    kind: str
    minimum: Optional[float] = None
    above: Optional[float] = None
    maximum: Optional[float] = None
    choices: Tuple[Any, ...] = ()
    optional: bool = False
    non_empty: bool = False
    distinct_sorted: bool = False

    def describe(self) -> str:
        """What the field must be, as the error message says it."""
        if self.kind == "choice":
            text = f"one of {list(self.choices)}"
        elif self.kind == "switch":
            text = "true or false"
        elif self.kind in ("integers", "numbers"):
            element = _scalar_text(self.kind[:-1], self.minimum, self.above, self.maximum, plural=True)
            text = ("a non-empty list of " if self.non_empty else "a list of ") + element
        else:
            text = _scalar_text(self.kind, self.minimum, self.above, self.maximum)
        return text + (" or null" if self.optional else "")

    def _holds(self, value: Any) -> bool:
        if self.kind == "choice":
            return value in self.choices
        if self.kind == "switch":
            return isinstance(value, bool)
        if self.kind in ("integers", "numbers"):
            if not isinstance(value, (list, tuple)) or (self.non_empty and not value):
                return False
            return all(self._scalar_holds(self.kind[:-1], element) for element in value)
        return self._scalar_holds(self.kind, value)

    def _scalar_holds(self, kind: str, value: Any) -> bool:
        if kind == "integer":
            if not is_integer(value):
                return False
        elif not is_real_number(value) or not math.isfinite(value):
            return False
        return ((self.minimum is None or value >= self.minimum) and (self.above is None or value > self.above)
                and (self.maximum is None or value <= self.maximum))

    def check(self, name: str, value: Any) -> Any:
        """``value`` as the config keeps it (a list made a list of ints or floats, sorted if so declared);
        :class:`ConfigError` ``"{name} must be {describe()}, got {value!r}"`` when it is out of bounds."""
        if value is None and self.optional:
            return None
        if not self._holds(value):
            raise ConfigError(f"{name} must be {self.describe()}, got {value!r}")
        if self.kind == "integers":
            value = [int(element) for element in value]
        elif self.kind == "numbers":
            value = [float(element) for element in value]
        if self.distinct_sorted:
            value = sorted(set(value))
        return value


def _scalar_text(kind: str, minimum: Optional[float], above: Optional[float], maximum: Optional[float],
                 plural: bool = False) -> str:
    noun = {"integer": ("an integer", "integers"), "number": ("a number", "numbers")}[kind][plural]
    if minimum is not None and maximum is not None:
        if kind == "integer":
            return f"{noun} in [{minimum}, {maximum}]"
        return f"{noun} in [{float(minimum)}, {float(maximum)}]"
    if above is not None:
        return f"{noun} > {above}"
    if minimum is not None:
        return f"{noun} >= {minimum}"
    if maximum is not None:
        return f"{noun} <= {maximum}"
    return noun if kind == "integer" else ("finite numbers" if plural else "a finite number")


def _declare(bounds: Bounds, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING) -> Any:
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={BOUNDS_KEY: bounds})
    return dataclasses.field(default=default, metadata={BOUNDS_KEY: bounds})


def integer(default: Optional[int], *, minimum: Optional[int] = None, maximum: Optional[int] = None,
            optional: bool = False) -> Any:
    """A field holding an integer in ``[minimum, maximum]`` (either may be open)."""
    return _declare(Bounds("integer", minimum=minimum, maximum=maximum, optional=optional), default)


def number(default: Optional[float], *, minimum: Optional[float] = None, above: Optional[float] = None,
           maximum: Optional[float] = None, optional: bool = False) -> Any:
    """A field holding a finite number ``>= minimum`` (or ``> above``) and ``<= maximum``."""
    return _declare(Bounds("number", minimum=minimum, above=above, maximum=maximum, optional=optional), default)


def choice(default: Any, choices: Sequence[Any], *, optional: bool = False) -> Any:
    """A field holding one of ``choices``."""
    return _declare(Bounds("choice", choices=tuple(choices), optional=optional), default)


def switch(default: bool) -> Any:
    """A field holding true or false (a ``--x/--no-x`` flag)."""
    return _declare(Bounds("switch"), default)


def integers(default_factory: Any, *, minimum: Optional[int] = None, non_empty: bool = False,
             distinct_sorted: bool = False) -> Any:
    """A field holding a list of integers ``>= minimum``."""
    return _declare(Bounds("integers", minimum=minimum, non_empty=non_empty, distinct_sorted=distinct_sorted),
                    default_factory=default_factory)


def numbers(default_factory: Any, *, minimum: Optional[float] = None, above: Optional[float] = None,
            non_empty: bool = False, distinct_sorted: bool = False) -> Any:
    """A field holding a list of finite numbers ``>= minimum`` (or ``> above``)."""
    return _declare(Bounds("numbers", minimum=minimum, above=above, non_empty=non_empty,
                           distinct_sorted=distinct_sorted), default_factory=default_factory)


def check_declared_bounds(config: Any) -> None:
    """Check every field of ``config`` declared with bounds, in declaration order; each is replaced by
    its checked value. :class:`ConfigError` naming the first field out of its bounds."""
    for field in dataclasses.fields(config):
        bounds = field.metadata.get(BOUNDS_KEY)
        if bounds is not None:
            setattr(config, field.name, bounds.check(field.name, getattr(config, field.name)))


@dataclass
class TrainerConfig:
    """The fields every trainer has. Every field can be set in a ``--config`` JSON file or by its flag."""

    seed: int = integer(0, minimum=0)
    """Seeds every random stream of the run (training starts and formations, network weights, noise,
    minibatches), each from a named stream of its own."""

    # Old spellings of fields: a config file using one is refused with the new name.
    RENAMED: ClassVar[Mapping[str, str]] = {}

    def validate(self: ConfigT) -> ConfigT:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        check_declared_bounds(self)
        self.check()  # type: ignore[attr-defined]
        return self

    def check(self) -> None:
        """The checks that span several fields (each field's own bounds hold already)."""


@dataclass
class NetworkConfig(TrainerConfig):
    """The fields of a trainer that trains a network shared by every agent."""

    hidden_sizes: List[int] = integers(lambda: [256, 256], minimum=1, non_empty=True)
    """Widths of the network's hidden layers."""
    activation: str = choice("tanh", ("tanh", "relu"))
    """The hidden layers' activation, ``tanh`` or ``relu``."""
    obs_std_floor: float = number(OBS_STD_FLOOR, above=0)
    """The normaliser's floor: it divides each observation component by ``sqrt(var + floor²)``."""
    threads: int = integer(1, minimum=1)
    """torch CPU threads (on a shared 2-core machine one thread is often faster than two)."""


@dataclass
class PPOFields:
    """The hyperparameters of PPO that every PPO trainer (SB3's, RLlib's) has, spelled as SB3 spells them."""

    learning_rate: float = number(3e-4, above=0)
    """Adam's learning rate (SB3: at step 0, falling linearly to ``learning_rate · final_lr_fraction``)."""
    gamma: float = number(0.99, above=0, maximum=1.0)
    """Discount per control step."""
    gae_lambda: float = number(0.95, minimum=0.0, maximum=1.0)
    """GAE's λ."""
    clip_range: float = number(0.2, above=0)
    """PPO's ratio clip."""
    ent_coef: float = number(0.0, minimum=0.0)
    """Entropy bonus weight."""
    n_epochs: int = integer(5, minimum=1)
    """Passes over each rollout."""


def read_config_file(path: str, config_class: type) -> Dict[str, Any]:
    """The fields in the JSON config file ``path`` for ``config_class``; :class:`ConfigError`
    naming the file when it is missing, unreadable, not a JSON object, or has a key that is
    not a field (with the known keys, and the new name of a renamed one)."""
    try:
        with open(path, encoding="utf-8") as stream:
            values = json.load(stream)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as reason:
        raise ConfigError(f"cannot read config file {path}: {reason}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a JSON object, got {type(values).__name__}")
    known = sorted(field.name for field in dataclasses.fields(config_class))
    unknown = sorted(set(values) - set(known))
    if unknown:
        renamed = getattr(config_class, "RENAMED", {})
        hints = "".join(f"; {old} is now {renamed[old]}" for old in unknown if old in renamed)
        raise ConfigError(f"config file {path}: unknown key(s) {unknown}{hints}; known keys: {known}")
    return values


def config_from_values(config_class: Type[ConfigT], values: Mapping[str, Any]) -> ConfigT:
    """``config_class(**values).validate()``: the one place a config is checked."""
    try:
        config = config_class(**values)
    except TypeError as error:
        raise ConfigError(str(error)) from None
    return config.validate()  # type: ignore[attr-defined]


def law_gains(config: Any, prefix: str) -> ExpertGains:
    """The gains of the paper's law in the fields ``{prefix}lam1``, ``{prefix}lam2``, ``{prefix}mu``
    (numbers > 0) and ``{prefix}sigma`` (finite); :class:`ConfigError` naming the first bad one."""
    for name in ("lam1", "lam2", "mu"):
        value = getattr(config, prefix + name)
        if not is_real_number(value) or not 0 < value < math.inf:
            raise ConfigError(f"{prefix}{name} must be a number > 0, got {value!r}")
    sigma = getattr(config, prefix + "sigma")
    if not is_real_number(sigma) or not math.isfinite(sigma):
        raise ConfigError(f"{prefix}sigma must be a finite number, got {sigma!r}")
    return ExpertGains(lam1=getattr(config, prefix + "lam1"), lam2=getattr(config, prefix + "lam2"),
                       mu=getattr(config, prefix + "mu"), sigma=sigma)


def parse_env_fields(entries: Sequence[str], owned: Sequence[str]) -> Dict[str, Any]:
    """The :class:`~formation_marl.EnvConfig` fields of ``FIELD=VALUE`` entries (VALUE read as
    JSON, else kept as a string), e.g. ``observation_delay=5`` or
    ``disturbance={"kind": "constant", "acceleration": [0.2, 0]}``; :class:`ConfigError` naming the
    entry for a bad form or a field in ``owned`` (the trainer sets it from its own fields).
    A config's ``check`` verifies the values once with :func:`check_env_fields`."""
    values: Dict[str, Any] = {}
    for entry in entries:
        name, separator, text = str(entry).partition("=")
        if not separator or not name:
            raise ConfigError(f"env_fields: {entry!r} is not FIELD=VALUE")
        if name in owned:
            raise ConfigError(f"env_fields: {name} is set by the trainer's own fields ({', '.join(owned)}), "
                              "not by env_fields")
        try:
            values[name] = json.loads(text)
        except json.JSONDecodeError:
            values[name] = text
    return values


def check_env_fields(entries: Sequence[str], owned: Sequence[str]) -> None:
    """:func:`parse_env_fields`, and the values built into an env (on paper-1, so per-agent lists
    need its 6 agents here); :class:`ConfigError` naming the field and value the env refuses."""
    values = parse_env_fields(entries, owned)
    try:
        EnvConfig.from_kwargs({"formation": "paper-1", **values})
    except (TypeError, ValueError) as error:
        raise ConfigError(f"env_fields: {error}") from None
