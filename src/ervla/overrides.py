"""Typed dotted overrides of frozen dataclass configs: `--set model.choice=false optim.lr=1e-4`.

Each value is parsed against the type of the field it names, so an override either means what it says or
is refused with the key, the value and the expected type:

    bool            true / false (also yes/no, on/off, 1/0; any case)      model.choice=False -> False
    int, float      Python literals (1e-4, 10_000); an int field refuses 1.5
    str, Path       the text as written (a JSON-quoted string is unquoted)
    Literal[...]    one of the listed values
    X | None        null / None, or a value of X
    tuple[...]      a JSON list ([3,4,5], []) or comma-separated items (3,4,5)
    dataclasses     inside tuples, JSON objects with the dataclass's fields:
                    data.corpora='[{"name":"d","path":"runs/c","weight":1}]'

A key may not name a whole section (`model.dit=...`); set one of its fields instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import types
import typing
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

from ervla.untrusted import quote

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}
_NONE = {"null", "None"}


class OverrideError(ValueError):
    """An override that names an unknown key or a value of the wrong type."""


def apply_overrides(cfg: Any, overrides: Sequence[str]) -> Any:
    """["model.choice=false", "optim.lr=1e-4"] -> a new config (applied in order; later ones win)."""
    for item in overrides:
        if "=" not in item:
            raise OverrideError(
                f"override {quote(item)} has no '='; write dotted.field=value (e.g. model.choice=false)"
            )
        key, raw = item.split("=", 1)
        key = key.strip()
        cfg = _set(cfg, key.split("."), raw, key)
    return cfg


def _shown(raw: str, limit: int = 80) -> str:
    """The override as an error repeats it: the first `limit` characters (the value is quoted after it)."""
    return raw if len(raw) <= limit else f"{raw[:limit]}..."


@cache
def _hints(tp: type) -> dict[str, Any]:
    return typing.get_type_hints(tp)


def _set(obj: Any, parts: list[str], raw: str, key: str) -> Any:
    names = [f.name for f in dataclasses.fields(obj)]
    if parts[0] not in names:
        raise OverrideError(
            f"override {quote(key)}: {type(obj).__name__} has no field {quote(parts[0])}; "
            f"known {sorted(names)}"
        )
    current = getattr(obj, parts[0])
    if len(parts) == 1:
        if dataclasses.is_dataclass(current):
            fields = sorted(f.name for f in dataclasses.fields(current))
            raise OverrideError(
                f"override {quote(key)} names a whole section; set one of its fields instead: {fields}"
            )
        value = parse_value(_hints(type(obj))[parts[0]], raw, key)
        return dataclasses.replace(obj, **{parts[0]: value})
    if not dataclasses.is_dataclass(current):
        raise OverrideError(
            f"override {quote(key)}: {quote(parts[0])} is a {type(current).__name__}, not a section"
        )
    return dataclasses.replace(obj, **{parts[0]: _set(current, parts[1:], raw, key)})


def type_name(tp: Any) -> str:
    """A readable name of a type hint: 'bool', 'int | None', 'tuple[int, ...]', "one of 'pad', 'repeat'"."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"tuple[{type_name(args[0])}, ...] (a JSON list)"
        return f"tuple[{', '.join(type_name(a) for a in args)}] (a JSON list)"
    if dataclasses.is_dataclass(tp):
        return f"{tp.__name__} (a JSON object)"
    return getattr(tp, "__name__", str(tp))


def parse_value(tp: Any, raw: str, key: str) -> Any:
    """The text `raw` of override `key` as a value of type `tp` (raises OverrideError naming all three)."""

    def bad(why: str = "") -> OverrideError:
        return OverrideError(f"--set {key}={_shown(raw)}: expected {type_name(tp)}, got {quote(raw)}{why}")

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    text = raw.strip()
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text in _NONE:
            return None
        for arm in (a for a in args if a is not type(None)):
            with contextlib.suppress(OverrideError):
                return parse_value(arm, raw, key)
        raise bad()
    if tp is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise bad(" (write true or false)")
    if tp is int:
        try:
            return int(text)
        except ValueError:
            raise bad() from None
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise bad() from None
    if tp in (str, Path):
        if len(text) >= 2 and text[0] == text[-1] == '"':
            with contextlib.suppress(json.JSONDecodeError):
                return tp(json.loads(text))
        return tp(raw)
    if origin is typing.Literal:
        for a in args:
            if str(a) == text or (isinstance(a, bool) and text.lower() in (_TRUE if a else _FALSE)):
                return a
        raise bad()
    if origin is tuple or dataclasses.is_dataclass(tp):
        if text.startswith(("[", "{")):
            try:
                value = json.loads(text)
            except json.JSONDecodeError as e:
                raise bad(f" (invalid JSON: {e.msg} at column {e.colno})") from None
        elif origin is tuple:
            value = [] if not text else [v.strip() for v in text.split(",")]
            return coerce(tp, [_scalar_text(v) for v in value], key, raw)
        else:
            raise bad()
        return coerce(tp, value, key, raw)
    raise OverrideError(
        f"--set {key}={_shown(raw)}: a {type_name(tp)} field cannot be set from the command line"
    )


def _scalar_text(v: str) -> Any:
    """One comma-separated item: a JSON scalar when it parses as one, else the text."""
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def coerce(tp: Any, value: Any, key: str, raw: str) -> Any:
    """A JSON value as type `tp`, strictly: no bool for int, no float for int, lists -> tuples."""

    def bad(why: str = "") -> OverrideError:
        return OverrideError(f"--set {key}={_shown(raw)}: expected {type_name(tp)}, got {quote(value)}{why}")

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arm in (a for a in args if a is not type(None)):
            with contextlib.suppress(OverrideError):
                return coerce(arm, value, key, raw)
        raise bad()
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _TRUE | _FALSE:
            return value.lower() in _TRUE
        raise bad()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad()
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise bad()
    if tp in (str, Path):
        if isinstance(value, str | int | float) and not isinstance(value, bool):
            return tp(str(value))
        raise bad()
    if origin is typing.Literal:
        if value in args:
            return value
        raise bad()
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise bad()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(args[0], v, key, raw) for v in value)
        if len(value) != len(args):
            raise bad(f" ({len(args)} items)")
        return tuple(coerce(a, v, key, raw) for a, v in zip(args, value, strict=True))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad()
        hints = _hints(tp)
        fields = {f.name: f for f in dataclasses.fields(tp)}
        unknown = sorted(set(value) - set(fields))
        if unknown:
            raise OverrideError(
                f"--set {key}={_shown(raw)}: {tp.__name__} has no field(s) {quote(unknown)}; "
                f"known {sorted(fields)}"
            )
        missing = dataclasses.MISSING
        required = [
            n
            for n, f in fields.items()
            if f.default is missing and f.default_factory is missing and n not in value
        ]
        if required:
            raise OverrideError(f"--set {key}={_shown(raw)}: {tp.__name__} needs field(s) {required}")
        return tp(**{k: coerce(hints[k], v, f"{key}.{k}", raw) for k, v in value.items()})
    if isinstance(value, tp):
        return value
    raise bad()
