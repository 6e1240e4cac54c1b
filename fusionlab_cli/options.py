"""Typer options generated from a config dataclass (:func:`fusionlab.options.option_specs`).

:func:`config_options` adds one option per field of a config to a command: a field declared
with :func:`fusionlab.options.option` gets its flag, type and help from the declaration, so a
new field is an option of the command without touching it. Only typer and the standard library
are imported (``fusionlab --help`` stays fast).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterable, Mapping
from enum import Enum
from typing import Annotated, Any

import typer

from fusionlab.options import OptionSpec, option_specs

__all__ = ["config_options", "command_flags"]


def _parameter(spec: OptionSpec, always: bool) -> inspect.Parameter:
    """The typer parameter of one field: ``T | None`` defaulting to None (the field is
    changed only when the option is given), or, with ``always``, ``T`` with the field's
    default. An Enum is taken by its value, as text (the config parses it)."""
    tp: Any = str if issubclass(spec.type, Enum) else spec.type
    decl = f"--{spec.flag}/--no-{spec.flag}" if tp is bool else f"--{spec.flag}"
    default = spec.text(spec.default) if always and tp is str else spec.default
    if not always:
        tp, default = tp | None, None
    return inspect.Parameter(spec.name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[tp, typer.Option(decl, help=spec.help)])


def config_options(cls: type, *, exclude: Iterable[str] = (), always: Iterable[str] = (),
                   ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a typer command with one option per field of the config dataclass ``cls``.

    The options follow the command's own, in field order; the command is called with its own
    options and ``settings``: ``{field: value}`` of every generated option that was given (and
    of those in ``always``, which take the field's default and are always set). ``exclude``
    names fields the command offers itself (or not at all).
    """
    skip, fixed = set(exclude), set(always)
    specs = [s for s in option_specs(cls) if s.name not in skip]

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        own = inspect.signature(fn, eval_str=True)
        own_params = [p for p in own.parameters.values() if p.name != "settings"]
        clash = {p.name for p in own_params} & {s.name for s in specs}
        if clash:
            raise TypeError(f"{fn.__name__}: options {sorted(clash)} are also config fields")
        names = {s.name for s in specs}

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            settings = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
            return fn(**kwargs, settings={k: v for k, v in settings.items()
                                          if v is not None or k in fixed})

        params = own_params + [_parameter(s, s.name in fixed) for s in specs]
        command.__signature__ = own.replace(parameters=params)  # type: ignore[attr-defined]
        command.option_specs = tuple(specs)  # type: ignore[attr-defined]
        return command

    return decorate


def command_flags(settings: Mapping[str, Any], specs: Iterable[OptionSpec], *,
                  always: Iterable[str] = ()) -> list[str]:
    """The flags that reproduce ``settings`` (what :func:`config_options` passed), in the order
    of ``specs``: every option that was given; one in ``always`` only when it is not the
    field's default."""
    fixed = set(always)
    args: list[str] = []
    for s in specs:
        if s.name not in settings or (s.name in fixed and settings[s.name] == s.default):
            continue
        value = settings[s.name]
        if isinstance(value, bool):
            args.append(f"--{s.flag}" if value else f"--no-{s.flag}")
        else:
            args += [f"--{s.flag}", s.text(value)]
    return args
