"""Frozen, validated, documented settings dataclasses that round-trip to TOML and JSON.

Every settings class is a frozen dataclass deriving from :class:`Settings`. Each field
is declared with :func:`setting`, which records a one-line doc string (with units)
used by ``bayesmpc config show``. Unknown keys are rejected when loading.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Self

import tomli_w

from bayesmpc.errors import ConfigError, MissingInputError

_TYPE_NAMES = {
    bool: "a boolean (true or false)",
    int: "an integer",
    float: "a number",
    str: "a string",
}


def _check_scalar(where: str, hint: type, value: Any) -> Any:
    """``value`` checked strictly against a scalar ``hint`` (booleans are not numbers)."""
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        if isinstance(value, str) and value in ("inf", "-inf"):
            return float(value)
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok and math.isnan(float(value)):
            raise ConfigError(f"{where}: expected a number, got nan")
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    else:  # pragma: no cover - every settings field has one of the types above
        return value
    if not ok:
        raise ConfigError(
            f"{where}: expected {_TYPE_NAMES[hint]}, got {type(value).__name__} {value!r}"
        )
    return value


def _check_value(where: str, hint: Any, value: Any) -> Any:
    """``value`` checked against a settings field's type hint; raises ``ConfigError``."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        if not args or (len(args) == 2 and args[1] is Ellipsis):  # tuple[T, ...]: homogeneous
            elem = args[0] if args else Any
            return tuple(_check_value(f"{where}[{i}]", elem, v) for i, v in enumerate(value))
        if len(value) != len(args):  # tuple[A, B, ...]: fixed length, one hint per element
            raise ConfigError(
                f"{where}: expected {len(args)} elements, got {len(value)}: {value!r}"
            )
        return tuple(
            _check_value(f"{where}[{i}]", a, v)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if isinstance(hint, type):
        return _check_scalar(where, hint, value)
    return value


def setting(default: Any, doc: str) -> Any:
    """Declare a settings field with its default and a doc string (state the unit)."""
    if isinstance(default, list | dict | set):
        raise TypeError("use a tuple or a nested Settings for container defaults")
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata={"doc": doc})
    return dataclasses.field(default=default, metadata={"doc": doc})


@dataclasses.dataclass(frozen=True)
class Settings:
    """Base of all settings classes: validation on construction and dict/TOML round trip."""

    moved_keys: ClassVar[Mapping[str, str]] = {}
    """Keys of earlier versions of this section and where each one went (a subclass sets
    them): loading one is a ``ConfigError`` that names its new place."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list | tuple):
                # JSON writes infinite limits as "inf"/"-inf"; read them back as floats.
                value = tuple(_inf_string(v) for v in value)
                object.__setattr__(self, f.name, value)
            elif isinstance(value, str) and value in ("inf", "-inf"):
                object.__setattr__(self, f.name, float(value))
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field if a value is out of range."""

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict of the settings (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Settings):
                value = value.to_dict()
            elif isinstance(value, tuple):
                value = [list(v) if isinstance(v, tuple) else v for v in value]
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None = None, where: str = "") -> Self:
        """Build from a (possibly partial) dict; missing keys keep their defaults.

        Types are strict (a boolean must be ``true``/``false``, a list a list, a number
        a number) and every error is a ``ConfigError`` naming ``where`` (e.g. the file),
        the section and the key; a key of :attr:`moved_keys` is refused with its new place.
        """
        data = {} if data is None else data
        section = where or cls.__name__
        if not isinstance(data, dict):
            raise ConfigError(
                f"{section}: expected a table of settings, got {type(data).__name__} {data!r}"
            )
        moved = sorted(set(data) & set(cls.moved_keys))
        if moved:
            raise ConfigError(
                f"{section}: settings moved since an earlier version: "
                + "; ".join(f"{k} is now {cls.moved_keys[k]}" for k in moved)
            )
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"{section}: unknown setting(s) {', '.join(unknown)} for {cls.__name__}; "
                f"known: {', '.join(sorted(names))}"
            )
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            hint = hints.get(name)
            key = f"{where}.{name}" if where else name
            if isinstance(hint, type) and issubclass(hint, Settings):
                default = _field_default(cls, name)
                if isinstance(default, Settings) and isinstance(value, dict):
                    # a partial table overrides the section's default, not the class's
                    value = merge_tables(default.to_dict(), value)
                value = hint.from_dict(value, where=key)
            else:
                value = _check_value(key, hint, value)
            kwargs[name] = value
        try:
            return cls(**kwargs)
        except ConfigError:
            raise
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{section}: {exc}") from exc

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_toml(self) -> str:
        """TOML text of the settings."""
        return tomli_w.dumps(_drop_none(self.to_dict()))

    @classmethod
    def from_toml(cls, path: str | Path) -> Self:
        """Load from a TOML file (partial files override the defaults)."""
        path = Path(path)
        if not path.is_file():
            raise MissingInputError(f"config file {path} does not exist")
        try:
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"config file {path}: {exc}") from exc

    @classmethod
    def describe(cls, prefix: str = "") -> list[tuple[str, Any, str]]:
        """(dotted name, default, doc) for every field, recursing into nested settings."""
        return _describe(cls(), prefix)


def _describe(settings: Settings, prefix: str) -> list[tuple[str, Any, str]]:
    """(dotted name, value, doc) of every field of ``settings``, recursing into sections."""
    rows: list[tuple[str, Any, str]] = []
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if isinstance(value, Settings):
            rows.extend(_describe(value, f"{prefix}{f.name}."))
        else:
            rows.append((f"{prefix}{f.name}", value, f.metadata.get("doc", "")))
    return rows


def _field_default(cls: type, name: str) -> Any:
    """The default value of field ``name`` of dataclass ``cls``."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def merge_tables(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with the entries of ``override``, merged into nested tables."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = value
    return out


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (_drop_none(v) if isinstance(v, dict) else v) for k, v in d.items() if v is not None}


def _inf_string(value: Any) -> Any:
    return float(value) if isinstance(value, str) and value in ("inf", "-inf") else value
