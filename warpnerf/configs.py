"""Config dataclasses as data: one (de)serialiser for all of them, their doc lines, paths.

Every option of warpnerf is a field of a frozen dataclass with a one-line docstring under it
(the nerfstudio / tyro convention). This module turns any such dataclass into a JSON-able dict
and back (``to_dict`` / ``from_dict``, nested dataclasses, tuples, optionals and unions of
config classes told apart by their ``kind``), reads the field docstrings (``field_docs``, the
CLI's help), and sets values deep inside a config (``replace_paths``).

A config class that is one choice among several (a method, a representation) carries a class
attribute ``kind``: its name in config.json (``{"kind": "latent-nerf", ...}``) and on the
command line. Errors name the field's dotted path (``ConfigError.path``), so the CLI can name
its flag.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import types
import typing
from collections.abc import Sequence
from typing import Any

#: The layout version written into config.json (1: the flat layout before this module; 2: the
#: early stop compared renders, ``run.stop.side`` their size, off by default).
SCHEMA_VERSION = 3


class ConfigError(ValueError):
    """A config value that cannot be used; ``path`` is its dotted field path (may be empty)."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}" if path else message)
        self.path, self.reason = path, message


def is_config(cls: Any) -> bool:
    return isinstance(cls, type) and dataclasses.is_dataclass(cls)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def to_dict(config: Any) -> dict:
    """A dataclass as a JSON-able dict (tuples become lists; a class with ``kind`` records it)."""
    out = {"kind": config.kind} if isinstance(getattr(type(config), "kind", None), str) else {}
    for f in dataclasses.fields(config):
        out[f.name] = _plain(getattr(config, f.name))
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def from_dict(cls: type, data: Any, path: str = "") -> Any:
    """The ``cls`` that ``to_dict`` described; missing fields take their defaults.

    Raises:
        ConfigError: not a dict, an unknown field, a wrong type, or the class's own validation
            (its message, with the field's path).
    """
    if not isinstance(data, dict):
        raise ConfigError(path, f"must be an object, got {type(data).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names - {"kind"})
    if unknown:
        raise ConfigError(path, f"unknown field(s) {unknown}; known: {sorted(names)}")
    kind = getattr(cls, "kind", None)
    if "kind" in data and isinstance(kind, str) and data["kind"] != kind:
        raise ConfigError(path, f"kind must be {kind!r}, got {data['kind']!r}")
    values = {}
    for name in names & set(data):
        sub = f"{path}.{name}" if path else name
        values[name] = _value(hints[name], data[name], sub)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(path, str(err)) from None


def _value(hint: Any, value: Any, path: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return value  # already built (a part its owner resolved from a registry)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        configs = [a for a in options if is_config(a)]
        if configs and isinstance(value, dict):
            return from_dict(choose_kind(configs, value.get("kind"), path), value, path)
        return _value(options[0], value, path) if len(options) == 1 else value
    if is_config(hint):
        return from_dict(hint, value, path)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"must be a list, got {type(value).__name__}")
        inner = args[0] if args and (len(args) == 2 and args[1] is Ellipsis) else None
        return tuple(_value(inner, v, path) if inner else v for v in value)
    return value


def from_registry(registry: dict[str, type], data: Any, path: str) -> Any:
    """The config ``data`` describes, its class found by its ``kind`` in ``registry``."""
    if not isinstance(data, dict):
        raise ConfigError(path, f"must be an object with a kind, got {type(data).__name__}")
    return from_dict(choose_kind(tuple(registry.values()), data.get("kind"), path), data, path)


def choose_kind(classes: Sequence[type], kind: Any, path: str = "") -> type:
    """The class of ``classes`` whose ``kind`` is ``kind`` (ConfigError listing them)."""
    for cls in classes:
        if cls.kind == kind:
            return cls
    raise ConfigError(path, f"kind must be one of {[c.kind for c in classes]}, got {kind!r}")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """{field name: its docstring} of a dataclass and its bases (the string under a field)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, body[1:], strict=False):
            doc = _string(after)
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and doc:
                docs[node.target.id] = inspect.cleandoc(doc)
    return docs


def _string(node: ast.stmt) -> str | None:
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
        return node.value.value if isinstance(node.value.value, str) else None
    return None


def get_path(config: Any, path: Sequence[str]) -> Any:
    """The value at a field path (``("method", "guidance")``)."""
    for name in path:
        config = getattr(config, name)
    return config


def replace_paths(config: Any, values: dict[tuple[str, ...], Any], prefix: str = "") -> Any:
    """``config`` with every {field path: value} set; the values inside one nested config are
    set together (so options that depend on each other can change at once).

    Raises:
        ConfigError: a path the config does not have, or a value its class refuses (named by
            its dotted path, below ``prefix``).
    """
    if () in values:
        return values[()]
    heads: dict[str, dict] = {}
    for path, value in values.items():
        heads.setdefault(path[0], {})[tuple(path[1:])] = value
    names = {f.name for f in dataclasses.fields(config)} if is_config(type(config)) else set()
    for head in heads:
        if head not in names:
            where = type(config).__name__
            raise ConfigError(f"{prefix}{head}", f"{where} has no field {head!r}")
    changes = {
        head: replace_paths(getattr(config, head), sub, f"{prefix}{head}.")
        for head, sub in heads.items()
    }
    try:
        return dataclasses.replace(config, **changes)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(prefix + ".".join(next(iter(values))), str(err)) from None
