"""ROS 2 message definitions as rosbag2 stores them in an MCAP ``ros2msg`` schema. Plain Python, no rclpy.

A definition is looked up as ``share/<pkg>/msg/<Type>.msg`` under every prefix of ``AMENT_PREFIX_PATH``
(then the interpreter's own prefix, where the PyPI ROS wheels install their share directory). The full
text is the layout of rosbag2's local message definition source, which ``mcap_ros2`` and ``rosbags`` parse:

    <text of the root .msg file>
    \\n================================================================================\\n
    MSG: pkg/Dependency\\n
    <text of the dependency's .msg file>
    ...

Dependencies are taken depth first, each type once, the dependencies of one file in sorted order.
Type names: ``pkg/msg/Type`` is the name of a message type (schema name, metadata); ``pkg/Type`` is the
name inside the text (the ``MSG:`` lines), as the .msg files write it.
"""
from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

SEPARATOR = "=" * 80
SCHEMA_ENCODING = "ros2msg"

PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})

_NAME = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(?:msg/)?([A-Za-z][A-Za-z0-9_]*)$")
# field type token: base type, optional '<=N' bound (strings), optional array suffix [], [N], [<=N]
_TYPE_TOKEN = re.compile(r"^([A-Za-z][A-Za-z0-9_/]*)(?:<=\d+)?(?:\[(?:<=)?\d*\])?$")


class DefinitionError(LookupError):
    """A message type name that is malformed, or whose definition cannot be found or parsed."""


@dataclass(frozen=True)
class MessageDefinition:
    """The full definition of one message type, ready for an MCAP schema."""

    type_name: str      # pkg/msg/Type
    text: str           # full text, dependencies included
    type_hash: str      # RIHS01_... from the type's .json description, "" if unavailable
    dependencies: tuple[str, ...]  # pkg/Type of every dependency, in the order of the text
    encoding: str = SCHEMA_ENCODING


def split_type_name(type_name: str) -> tuple[str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> ``(pkg, Type)``; DefinitionError otherwise."""
    m = _NAME.match(type_name.strip())
    if not m:
        raise DefinitionError(f"message type name {type_name!r} is not of the form pkg/msg/Type")
    return m.group(1), m.group(2)


def full_type_name(type_name: str) -> str:
    """The ``pkg/msg/Type`` form of a type name."""
    pkg, name = split_type_name(type_name)
    return f"{pkg}/msg/{name}"


def search_prefixes() -> tuple[Path, ...]:
    """Install prefixes to search, in order: AMENT_PREFIX_PATH, then this interpreter's prefix."""
    entries = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    entries += [sys.prefix, sys.base_prefix]
    seen: list[Path] = []
    for e in entries:
        p = Path(e)
        if p not in seen:
            seen.append(p)
    return tuple(seen)


def find_definition_file(type_name: str, prefixes: tuple[Path, ...] | None = None,
                         suffix: str = ".msg") -> Path:
    """Path of ``share/<pkg>/msg/<Type><suffix>`` in the first prefix that has it."""
    pkg, name = split_type_name(type_name)
    for prefix in prefixes if prefixes is not None else search_prefixes():
        candidate = prefix / "share" / pkg / "msg" / f"{name}{suffix}"
        if candidate.is_file():
            return candidate
    where = ", ".join(str(p) for p in (prefixes if prefixes is not None else search_prefixes()))
    raise DefinitionError(f"no definition of {pkg}/msg/{name}: share/{pkg}/msg/{name}{suffix} "
                          f"is in none of the prefixes {where} (is the package built and sourced?)")


def field_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of one .msg text as sorted, unique ``pkg/Type`` names.

    Comments, blank lines and constants (``TYPE NAME=VALUE``, always primitive) are skipped; a bare
    ``Header`` is ``std_msgs/Header``, any other bare type belongs to ``package``.
    """
    deps: set[str] = set()
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        token = line.split()[0]
        m = _TYPE_TOKEN.match(token)
        if not m:
            raise DefinitionError(f"{package}: cannot parse field type {token!r} on line {lineno}: {raw!r}")
        base = m.group(1)
        if base in PRIMITIVE_TYPES:
            continue
        if "/" in base:
            pkg, name = split_type_name(base)
        elif base == "Header":
            pkg, name = "std_msgs", "Header"
        else:
            pkg, name = package, base
        deps.add(f"{pkg}/{name}")
    return sorted(deps)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DefinitionError(f"cannot read {path}: {exc}") from exc


def type_hash(type_name: str, prefixes: tuple[Path, ...] | None = None) -> str:
    """The RIHS01 type hash rosidl wrote next to the .msg file (``<Type>.json``); "" if there is none."""
    full = full_type_name(type_name)
    try:
        path = find_definition_file(full, prefixes, suffix=".json")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (DefinitionError, OSError, ValueError):
        return ""
    for entry in data.get("type_hashes", []) if isinstance(data, dict) else []:
        if isinstance(entry, dict) and entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


def _build(type_name: str, prefixes: tuple[Path, ...]) -> MessageDefinition:
    root_pkg, root_name = split_type_name(type_name)
    seen: set[str] = set()
    order: list[str] = []

    def append(pkg: str, name: str, depth: int) -> str:
        if depth > 64:
            raise DefinitionError(f"definition of {type_name} nests deeper than 64 levels")
        text = _read_text(find_definition_file(f"{pkg}/{name}", prefixes))
        out = text
        for dep in field_dependencies(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            order.append(dep)
            dep_pkg, dep_name = dep.split("/")
            out += f"\n{SEPARATOR}\nMSG: {dep}\n" + append(dep_pkg, dep_name, depth + 1)
        return out

    text = append(root_pkg, root_name, 0)
    full = f"{root_pkg}/msg/{root_name}"
    return MessageDefinition(full, text, type_hash(full, prefixes), tuple(order))


@lru_cache(maxsize=256)
def _cached(type_name: str, prefixes: tuple[Path, ...]) -> MessageDefinition:
    return _build(type_name, prefixes)


def message_definition(type_name: str, prefixes: tuple[Path, ...] | None = None) -> MessageDefinition:
    """The full definition of ``type_name`` (``pkg/msg/Type``), dependencies included."""
    return _cached(full_type_name(type_name), prefixes if prefixes is not None else search_prefixes())
