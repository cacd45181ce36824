"""The one configuration system: frozen dataclasses, typed ``key=value`` overrides, plain data.

Every config in kerb (the training loop's, the environment's, each agent's, nested ones) is a
frozen dataclass. This module turns the text a user writes into typed values, and configs into
plain YAML/JSON data and back, the same way for every key:

- One vocabulary: ``~``, ``null`` or ``none`` is None; ``true``/``false`` (also ``yes``/``no``,
  ``on``/``off``, ``1``/``0``) a boolean; ``[a, b]`` or ``a,b`` a list; ``{k: v}`` a mapping;
  numbers as Python writes them (``1e-3``, ``100_000``). A field of type ``str`` takes the text
  as written, and ``""`` is the empty string (never None).
- Dotted keys reach into nested configs: ``regression.lr=3e-4``.
- A key given twice, an unknown key (the error lists the known ones) or a value of the wrong
  type is a :class:`~kerb.errors.ConfigError` that names it.
- A config class may force settings that follow from others (``implied``, see :func:`build`):
  they are applied and reported, not refused; only a contradiction with a key the user set
  is an error.

Validation and conversion are pydantic's (``TypeAdapter`` over the standard dataclasses, whose
``__post_init__`` checks still run): it knows unions, tuples, literals and nested dataclasses
and reports where a value failed. The dataclasses stay plain standard-library ones, so the
library's configs need no pydantic to be read or constructed in code.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Iterable, Mapping, Sequence
from enum import Enum
from functools import cache
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import numpy as np
import yaml
from pydantic import TypeAdapter, ValidationError

from kerb.errors import ConfigError

NONE_WORDS = frozenset({"~", "null", "none"})
"""Texts (any case) that mean None."""
BOOL_WORDS = {"true": True, "yes": True, "on": True, "1": True,
              "false": False, "no": False, "off": False, "0": False}  # fmt: skip
"""Texts (any case) of a boolean field."""


# --- types ----------------------------------------------------------------------------------


@cache
def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type of a config dataclass (init fields only)."""
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


@cache
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


def _union_args(hint: Any) -> tuple[Any, ...] | None:
    if get_origin(hint) in (Union, types.UnionType):
        return get_args(hint)
    return None


def _is_sequence(hint: Any) -> bool:
    return get_origin(hint) in (tuple, list, Sequence)


def _takes_text(hint: Any) -> bool:
    """True for ``str``, ``Path`` and string literals, alone or with None."""
    args = _union_args(hint)
    if args is not None:
        rest = [a for a in args if a is not type(None)]
        return len(rest) == 1 and _takes_text(rest[0])
    if hint in (str, Path):
        return True
    return get_origin(hint) is Literal and all(isinstance(a, str) for a in get_args(hint))


def _is_bool(hint: Any) -> bool:
    """``bool`` or ``bool | None``."""
    args = _union_args(hint)
    if args is not None:
        return [a for a in args if a is not type(None)] == [bool]
    return hint is bool


def _allows_none(hint: Any) -> bool:
    args = _union_args(hint)
    return hint is Any or (args is not None and type(None) in args)


def _list_text(hint: Any) -> str:
    """``always`` when every non-None type of ``hint`` is a sequence (``64`` is ``[64]``),
    ``comma`` when only some are (``a,b`` is a list, ``a`` is not), else ``never``."""
    args = _union_args(hint)
    kinds = [a for a in args if a is not type(None)] if args is not None else [hint]
    if all(_is_sequence(a) for a in kinds):
        return "always"
    return "comma" if any(_is_sequence(a) for a in kinds) else "never"


def _nested_class(hint: Any) -> type | None:
    """The dataclass a field holds (``X`` or ``X | None``), else None."""
    args = _union_args(hint)
    candidates = [a for a in args if a is not type(None)] if args is not None else [hint]
    if len(candidates) == 1 and dataclasses.is_dataclass(candidates[0]):
        return candidates[0]
    return None


# --- text -> value --------------------------------------------------------------------------


def _scalar(text: str) -> Any:
    """A bare scalar: None, an int, a float, or the text itself (pydantic converts the rest)."""
    stripped = text.strip()
    if stripped.lower() in NONE_WORDS:
        return None
    try:
        return int(stripped)
    except ValueError:
        pass
    try:
        value = float(stripped)
    except ValueError:
        return stripped
    return value


def parse_text(text: str, hint: Any = Any) -> Any:
    """The value written as ``text`` for a field of type ``hint``, before validation (booleans
    already as booleans, so that settings can be compared before it)."""
    if _is_bool(hint) and text.strip().lower() in BOOL_WORDS:
        return BOOL_WORDS[text.strip().lower()]
    if _takes_text(hint):
        if text.strip().lower() in NONE_WORDS and _allows_none(hint):
            return None
        return text
    stripped = text.strip()
    if stripped[:1] in ("[", "{"):
        try:
            return yaml.safe_load(stripped)
        except yaml.YAMLError as err:
            problem = str(err).splitlines()[0]
            raise ConfigError(f"cannot read {text!r} as a list or mapping: {problem}") from None
    if stripped.lower() in NONE_WORDS:
        return None
    lists = _list_text(hint)
    if lists == "always" or (lists == "comma" and "," in stripped):
        return [_scalar(part) for part in stripped.split(",") if part.strip()]
    return _scalar(stripped)


def _prepare(value: Any, hint: Any) -> Any:
    """Mappings where (key, value) pairs are expected become their items; nested dataclass
    values are prepared field by field."""
    if value is None:
        return None
    cls = _nested_class(hint)
    if cls is not None and isinstance(value, Mapping):
        hints = field_types(cls)
        return {k: _prepare(v, hints[k]) if k in hints else v for k, v in value.items()}
    args = _union_args(hint)
    if args is not None:
        seqs = [a for a in args if _is_sequence(a)]
        return _prepare(value, seqs[0]) if seqs and isinstance(value, Mapping) else value
    if _is_sequence(hint) and isinstance(value, Mapping):
        return [list(item) for item in value.items()]
    return value


# --- config <-> plain data ------------------------------------------------------------------


def to_plain(obj: Any) -> Any:
    """``obj`` (dataclasses, tuples, enums, paths, numpy scalars) as plain YAML/JSON data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_plain(x) for x in obj]
    if isinstance(obj, Enum):
        return to_plain(obj.value)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise ConfigError(f"cannot write {type(obj).__name__} value {obj!r} as plain data")


def defaults_of(cls: type) -> dict[str, Any]:
    """The plain values of the fields of ``cls`` that have defaults."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = to_plain(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = to_plain(f.default_factory())
    return out


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def _check_keys(cls: type, values: Mapping[str, Any], where: str, prefix: str = "") -> None:
    hints = field_types(cls)
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(
                f"unknown {where} option {prefix + key!r}; options: {', '.join(sorted(hints))}"
            )
        nested = _nested_class(hints[key])
        if nested is not None and isinstance(value, Mapping):
            _check_keys(nested, value, where, f"{prefix}{key}.")


def _validation_message(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if loc and e["type"] != "value_error":
            parts.append(f"{loc}={e['input']!r}: {msg}")
        else:
            parts.append(f"{loc + ': ' if loc else ''}{msg}")
    return "; ".join(dict.fromkeys(parts))


def validate(cls: type, values: Mapping[str, Any], where: str) -> Any:
    """An instance of ``cls`` from plain ``values`` (unknown keys and bad values are
    ConfigErrors naming them; fields left out take their defaults)."""
    _check_keys(cls, values, where)
    merged = _merge(defaults_of(cls), values)
    hints = field_types(cls)
    prepared = {k: _prepare(v, hints[k]) for k, v in merged.items()}
    try:
        return _adapter(cls).validate_python(prepared)
    except ValidationError as err:
        raise ConfigError(f"invalid {where} config: {_validation_message(err)}") from None
    except (ValueError, TypeError) as err:
        raise ConfigError(f"invalid {where} config: {err}") from None


# --- overrides ------------------------------------------------------------------------------


def split_pairs(pairs: Iterable[str]) -> dict[str, str]:
    """``["lr=1e-3", "hidden=[64,64]"]`` -> ``{"lr": "1e-3", "hidden": "[64,64]"}``; a missing
    ``=``, an empty key or a key given twice is a ConfigError naming it."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {pair!r} is not of the form key=value")
        if key in out:
            raise ConfigError(f"override key {key!r} is given twice")
        out[key] = text
    return out


def field_type(cls: type, dotted: str, where: str) -> Any:
    """The type of the (possibly nested, dotted) field ``dotted`` of ``cls``."""
    current: Any = cls
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        nested = _nested_class(current) if i else current
        if nested is None:
            raise ConfigError(f"{where} option {'.'.join(parts[:i])!r} has no fields")
        hints = field_types(nested)
        if part not in hints:
            name = ".".join(parts[: i + 1])
            raise ConfigError(
                f"unknown {where} option {name!r}; options: {', '.join(sorted(hints))}"
            )
        current = hints[part]
    return current


def typed_overrides(cls: type, given: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Dotted ``key -> text or value`` overrides as a nested mapping of plain values for
    ``cls`` (texts parsed by :func:`parse_text`). A field set both as a whole and by one of
    its own fields is an error, in either order."""
    tree: dict[str, Any] = {}
    whole: set[str] = set()
    for dotted, given_value in given.items():
        hint = field_type(cls, dotted, where)
        value = parse_text(given_value, hint) if isinstance(given_value, str) else given_value
        *parents, leaf = dotted.split(".")
        node = tree
        for i, part in enumerate(parents):
            if ".".join(parents[: i + 1]) in whole:
                raise ConfigError(f"{where} option {dotted!r} is set as a whole and by field")
            node = node.setdefault(part, {})
        if leaf in node:
            raise ConfigError(f"{where} option {dotted!r} is set as a whole and by field")
        node[leaf] = to_plain(value)
        whole.add(dotted)
    return tree


def build(
    cls: type,
    overrides: Mapping[str, Any] | None = None,
    *,
    base: Mapping[str, Any] | None = None,
    where: str,
) -> tuple[Any, list[str]]:
    """``cls`` from plain ``base`` values (e.g. a tuned default or a saved config) with the
    user's ``overrides`` (texts or values, dotted keys for nested fields) on top, and the notes
    on settings that were forced.

    A config class may define ``implied(values) -> {field: (value, reason)}``: the settings
    the merged values force. Each is applied (and noted) unless the user set that field to
    another value, which is a ConfigError naming both.
    """
    user = typed_overrides(cls, overrides or {}, where)
    _check_keys(cls, base or {}, where)
    values = _merge(dict(base or {}), user)
    notes: list[str] = []
    implied = getattr(cls, "implied", None)
    if implied is not None:
        merged = _merge(defaults_of(cls), values)
        for key, (value, reason) in implied(merged).items():
            if to_plain(merged.get(key)) == to_plain(value):
                continue
            if key in user:
                raise ConfigError(
                    f"{where} option {key}={user[key]!r} contradicts {reason} ({key}={value!r})"
                )
            values[key] = to_plain(value)
            notes.append(f"{key}={to_plain(value)!r}: {reason}")
    return validate(cls, values, where), notes
