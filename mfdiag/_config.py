"""Frozen parameter dataclasses to and from plain dicts (TOML files, JSON metadata).

One generic converter for every ``*Params`` class: unknown keys are refused with the list
of known ones, nested parameter tables map to nested dataclasses, lists to tuples, and the
class's own ``__post_init__`` validation runs as usual.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["ConfigError", "check_keys", "from_dict", "load_toml", "to_dict"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names where it came from."""


def load_toml(path: Path, what: str) -> dict[str, Any]:
    """The table in TOML file ``path``; unreadable or invalid raises ConfigError naming it."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def check_keys(data: Any, known: Iterable[str], where: str, what: str = "key") -> None:
    """Refuse a table that is not one, or has a key not in ``known``: ConfigError naming
    ``where``, the first unknown key and the known ones (the one check for every file)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    names = list(known)
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown {what} {unknown[0]!r}; known: {', '.join(names)}")


def to_dict(obj: Any) -> dict[str, Any]:
    """A dataclass instance as a JSON/TOML-ready dict (tuples become lists)."""
    return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build ``cls`` from ``data``; any problem raises :class:`ConfigError` naming ``where``."""
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    check_keys(data, names, where)
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _convert(hint: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return from_dict(hint, v, where)
    if origin is tuple:
        if not isinstance(v, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {v!r}")
        (item, *_) = typing.get_args(hint)
        return tuple(_convert(item, x, where) for x in v)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if v is None else _convert(args[0], v, where)
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"{where}: expected a number, got {v!r}")
        return float(v)
    if hint is int and (isinstance(v, bool) or not isinstance(v, int)):
        raise ConfigError(f"{where}: expected an integer, got {v!r}")
    if hint is str and not isinstance(v, str):
        raise ConfigError(f"{where}: expected a string, got {v!r}")
    return v
