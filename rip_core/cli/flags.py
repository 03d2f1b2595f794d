"""Command-line flags derived from a config dataclass: the flag's name, type and default
come from the field, so a flag cannot drift from the config it sets (only its help text
is written here). ``add_config_flags(parser, TrainConfig, FLAGS)`` then
``config_from_flags(TrainConfig, args, FLAGS)``."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

_SCALARS = {"int": int, "float": float, "str": str}


@dataclass(frozen=True)
class Flag:
    """One flag for one config field: ``--field-name`` unless ``name`` says otherwise."""

    field: str
    help: str
    name: str | None = None
    metavar: str | None = None
    choices: tuple | None = None

    @property
    def option(self) -> str:
        return self.name or "--" + self.field.replace("_", "-")


def _scalar(annotation: Any) -> type:
    """``int``, ``"float | None"``, ... -> the scalar type argparse converts to."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    parts = [p.strip() for p in text.split("|") if p.strip() != "None"]
    if len(parts) != 1 or parts[0] not in _SCALARS:
        raise TypeError(f"a flag needs an int, float or str field, got {text!r}")
    return _SCALARS[parts[0]]


def add_config_flags(parser: argparse.ArgumentParser, cls: type, flags: Sequence[Flag]) -> None:
    """One option per ``Flag``, typed and defaulted from ``cls``'s field (a missing field
    is a ``KeyError`` at parser build time: a flag never outlives its field)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for fl in flags:
        f = fields[fl.field]
        if f.default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name} has no default: a flag for it must be required, not derived")
        kw: dict[str, Any] = {"dest": fl.field, "type": _scalar(f.type), "default": f.default, "help": fl.help}
        if fl.metavar:
            kw["metavar"] = fl.metavar
        if fl.choices:
            kw["choices"] = fl.choices
        parser.add_argument(fl.option, **kw)


def config_values(args: argparse.Namespace, flags: Sequence[Flag]) -> dict[str, Any]:
    """The parsed values of ``flags`` by field name."""
    return {fl.field: getattr(args, fl.field) for fl in flags}
