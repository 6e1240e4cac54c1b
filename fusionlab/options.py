"""Parsing options: Enums from their values, dataclass configs from mappings; config fields
that describe themselves as command-line options.

One place for the checks every configurable part needs, so that a wrong option reads the same
everywhere: what was given, and what is known. A config field declared with :func:`option`
carries its one-line help (and its option name, where that is not the field's);
:func:`option_specs` reads every field of a config back as an :class:`OptionSpec` (name, type,
default, help), from which a command builds its options (``fusionlab train``: every
:class:`deep.config.DeepConfig` field), so a new field is an option without touching the
command.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from enum import Enum
from typing import Any, TypeVar

from .errors import ConfigError

__all__ = ["parse_enum", "config_from", "option", "OptionSpec", "option_specs"]

E = TypeVar("E", bound=Enum)
C = TypeVar("C")


def parse_enum(cls: type[E], value: Any, what: str) -> E:
    """``cls(value)`` (a member passes through), or a ConfigError listing the known values."""
    if isinstance(value, cls):
        return value
    try:
        return cls(value)
    except ValueError:
        known = ", ".join(str(m.value) for m in cls)
        raise ConfigError(f"unknown {what} {value!r}; known: {known}") from None


def config_from(cls: type[C], config: C | Mapping[str, Any] | None, what: str) -> C:
    """A config dataclass from None (defaults), an instance, or a mapping of its fields.

    Unknown keys are a ConfigError naming them and the known ones.
    """
    if config is None:
        return cls()
    if isinstance(config, cls):
        return config
    if isinstance(config, Mapping) and is_dataclass(cls):
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ConfigError(f"unknown {what} field(s): {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(known))}")
        return cls(**dict(config))
    raise ConfigError(f"{what} must be a {cls.__name__} or a mapping, got "
                      f"{type(config).__name__}")


def option(default: Any, help: str, *, flag: str | None = None) -> Any:
    """A dataclass field with ``default`` that is also a command-line option: ``help`` is its
    one-line help, ``flag`` its option name when that is not the field's name with dashes
    (``hidden`` for ``hidden_size``)."""
    metadata: dict[str, str] = {"help": help}
    if flag is not None:
        metadata["flag"] = flag
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class OptionSpec:
    """One config field as an option: what a command line needs to offer it."""

    name: str  #: the field
    flag: str  #: the option's name without its dashes, e.g. ``head-skip``
    type: Any  #: the field's type with None removed: int, float, bool, str or an Enum class
    optional: bool  #: whether None is a value of the field
    default: Any
    help: str

    def text(self, value: Any) -> str:
        """A value as the option takes it (an Enum member by its value)."""
        return str(value.value if isinstance(value, Enum) else value)


def _without_none(tp: Any) -> tuple[Any, bool]:
    """(the type without None, whether None was in it) of ``T`` or ``T | None``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def option_specs(cls: type) -> tuple[OptionSpec, ...]:
    """Every field of the dataclass ``cls``, in order, as an :class:`OptionSpec`.

    Each field must have been declared with :func:`option` and have a default and a plain type
    (int, float, bool, str, an Enum, or one of them or None): a TypeError otherwise, which a
    test of the config turns into a failure before any command line sees it.
    """
    hints = typing.get_type_hints(cls)
    out = []
    for f in fields(cls):
        help_text = f.metadata.get("help")
        if not help_text:
            raise TypeError(f"{cls.__name__}.{f.name} has no help: declare it with "
                            "fusionlab.options.option()")
        if f.default is MISSING:
            raise TypeError(f"{cls.__name__}.{f.name} has no default")
        tp, optional = _without_none(hints[f.name])
        if not (tp in (int, float, bool, str) or (isinstance(tp, type) and issubclass(tp, Enum))):
            raise TypeError(f"{cls.__name__}.{f.name}: type {tp!r} is not an option type")
        out.append(OptionSpec(f.name, f.metadata.get("flag") or f.name.replace("_", "-"), tp,
                              optional, f.default, help_text))
    return tuple(out)
