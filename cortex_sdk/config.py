"""Typed configuration dataclasses, saved and loaded as JSON.

Every configuration in the SDK is a flat (or shallowly nested) dataclass
deriving from :class:`Config`. Validation lives in ``__post_init__`` and
raises :class:`~cortex_sdk.errors.ConfigError` naming the field and the
accepted range, so a bad value fails where it is written, not deep inside a
training run.

Command-line overrides use dotted paths: ``--set model.latent_dim=128``.
Values are parsed according to the field's declared type.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Self, TypeVar

from cortex_sdk.errors import ConfigError

C = TypeVar("C", bound="Config")


@dataclasses.dataclass
class Config:
    """Base class: JSON round trip, strict loading and dotted overrides."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        if not isinstance(data, dict):
            raise ConfigError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
        hints = typing.get_type_hints(cls)
        known = {f.name: f for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(
                f"{cls.__name__}: unknown field(s) {unknown}; valid fields are {sorted(known)}"
            )
        kwargs = {name: _coerce(hints[name], value, f"{cls.__name__}.{name}") for name, value in data.items()}
        return cls(**kwargs)

    @classmethod
    def from_json(cls, source: str | Path) -> Self:
        path = Path(source)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist; check the path") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid JSON ({exc}); fix the file") from None
        return cls.from_dict(data)

    def override(self, assignments: list[str] | tuple[str, ...]) -> Self:
        """Return a copy with ``path.to.field=value`` assignments applied."""
        data = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            if not sep or not key:
                raise ConfigError(f"override {item!r} must look like field=value (e.g. steps=100)")
            _assign(type(self), data, key.strip().split("."), raw.strip(), item)
        return type(self).from_dict(data)


def _assign(cls: type, data: dict[str, Any], path: list[str], raw: str, item: str) -> None:
    hints = typing.get_type_hints(cls)
    head = path[0]
    if head not in hints or head not in data:
        raise ConfigError(f"override {item!r}: {cls.__name__} has no field {head!r}; valid fields are {sorted(data)}")
    hint = hints[head]
    if len(path) > 1:
        if not (isinstance(hint, type) and dataclasses.is_dataclass(hint)):
            raise ConfigError(f"override {item!r}: {cls.__name__}.{head} is not a nested config")
        _assign(hint, data[head], path[1:], raw, item)
        return
    data[head] = _parse(hint, raw, f"{cls.__name__}.{head}")


def _parse(hint: Any, raw: str, where: str) -> Any:
    """Parse a command-line string into a value of type ``hint``."""
    if hint is str:
        return raw
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return _coerce(hint, value, where)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    """Check (and gently convert) a JSON value against a type hint."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} matches none of {hint}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(a, v, where) for a, v in zip(args, value))
        inner = args[0] if args else Any
        return origin(_coerce(inner, v, where) for v in value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected an object, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_coerce(kt, k, where): _coerce(vt, v, where) for k, v in value.items()}
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        return hint.from_dict(value) if issubclass(hint, Config) else hint(**value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def require(condition: bool, message: str) -> None:
    """Raise :class:`ConfigError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(message)
