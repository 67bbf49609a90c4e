"""Trainer configurations as JSON files and command-line flags.

Every trainer (:class:`train.imitation.TrainConfig`, :class:`train.ppo.PPOConfig`,
:class:`train.rllib.RLlibConfig`) is a dataclass with a docstring under each field; these
helpers read such a class's config files (unknown keys are errors naming the file and the
key) and turn its fields into flags whose help is that docstring.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
from typing import Any, Dict, List, Mapping, Optional, Type

__all__ = ["field_docs", "parse_int_list", "read_config_file", "flag_type"]


def field_docs(config_class: type) -> Dict[str, str]:
    """The docstring written under each field of the dataclass ``config_class``."""
    body = ast.parse(inspect.getsource(config_class)).body[0].body
    docs: Dict[str, str] = {}
    for statement, following in zip(body, body[1:]):
        if isinstance(statement, ast.AnnAssign) and isinstance(statement.target, ast.Name):
            if isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
                docs[statement.target.id] = " ".join(str(following.value.value).split())
    return docs


def parse_int_list(text: str) -> List[int]:
    """``"256,256"`` as ``[256, 256]``; an ``argparse`` type error otherwise."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}")
    return values


def read_config_file(path: str, config_class: type, error: Type[Exception]) -> Dict[str, Any]:
    """The fields of the JSON config file ``path`` for the dataclass ``config_class``;
    ``error`` (the trainer's usage error) naming the file when it is missing, unreadable,
    not a JSON object, or has a key that is not a field."""
    try:
        with open(path, encoding="utf-8") as stream:
            values = json.load(stream)
    except FileNotFoundError:
        raise error(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as reason:
        raise error(f"cannot read config file {path}: {reason}") from None
    if not isinstance(values, dict):
        raise error(f"config file {path} must hold a JSON object, got {type(values).__name__}")
    known = sorted(field.name for field in dataclasses.fields(config_class))
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise error(f"config file {path}: unknown key(s) {unknown}; known keys: {known}")
    return values


def flag_type(field: dataclasses.Field, optional_types: Optional[Mapping[str, type]] = None) -> Any:
    """The ``argparse`` type of a flag for ``field``, from its default: ``None`` for a bool
    (a switch), ``int``, ``float``, a comma-separated integer list for a list default, and
    ``str`` otherwise; ``optional_types`` names the type of fields whose default is ``None``."""
    if field.default is not dataclasses.MISSING:
        default = field.default
    elif field.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        default = field.default_factory()  # type: ignore[misc]
    else:
        default = None
    if default is None and optional_types and field.name in optional_types:
        return optional_types[field.name]
    if isinstance(default, bool):
        return None
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, list):
        return parse_int_list
    return str
