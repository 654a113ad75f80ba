"""Config overlays: a TOML file that states only what differs from another (``base = "../agro.toml"``).

A config file with a top-level ``base`` key (a path, relative to the file) is the base file's
document with the overlay's keys merged on top (:func:`merge`):

- a table merges key by key, recursively;
- an array of tables whose items all have a ``name`` (``[[motor]]``, ``[[can.bus]]``) merges
  item by item by name: an overlay item with a base item's name changes that item's keys, an
  item with a new name is appended (in overlay order); nothing is removed;
- any other value (a number, a string, an array of numbers) replaces the base value.

A base may itself have a base (at most :data:`MAX_BASE_DEPTH` deep, no cycles). ``agro
check-config --show-merged`` prints the merged result. :func:`difference` is the inverse: the
smallest overlay that turns one document into another (how a flight records the scenario's
changes to the config it flew, and how the tests check an example states nothing twice).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeGuard

from firmware_py.errors import ConfigError

BASE_KEY = "base"
MAX_BASE_DEPTH = 8
NAME_KEY = "name"


def _named_items(v: Any) -> TypeGuard[list[dict[str, Any]]]:
    return (isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)
            and all(isinstance(x.get(NAME_KEY), str) for x in v))


def merge(base: Mapping[str, Any], overlay: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """``base`` with ``overlay`` merged on top (module docstring); neither argument is changed."""
    out = copy.deepcopy(dict(base))
    for key, new in overlay.items():
        old = out.get(key)
        dotted = f"{where}.{key}" if where else key
        if isinstance(old, dict) and isinstance(new, dict):
            out[key] = merge(old, new, dotted)
        elif _named_items(old) and _named_items(new):
            items = {x[NAME_KEY]: i for i, x in enumerate(old)}
            merged = list(out[key])
            for item in new:
                i = items.get(item[NAME_KEY])
                if i is None:
                    merged.append(copy.deepcopy(item))
                else:
                    merged[i] = merge(merged[i], item, f"{dotted}[{item[NAME_KEY]!r}]")
            out[key] = merged
        else:
            out[key] = copy.deepcopy(new)
    return out


def difference(base: Mapping[str, Any], derived: Mapping[str, Any]) -> dict[str, Any]:
    """The smallest overlay with ``merge(base, overlay) == derived`` for keys ``derived`` has
    (keys only ``base`` has cannot be removed by an overlay and are left out)."""
    out: dict[str, Any] = {}
    for key, new in derived.items():
        old = base.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            sub = difference(old, new)
            if sub:
                out[key] = sub
        elif _named_items(old) and _named_items(new):
            by_name = {x[NAME_KEY]: x for x in old}
            items = []
            for item in new:
                was = by_name.get(item[NAME_KEY])
                if was is None:
                    items.append(copy.deepcopy(item))
                    continue
                sub = difference(was, item)
                if sub:
                    items.append({NAME_KEY: item[NAME_KEY], **sub})
            if items:
                out[key] = items
        elif old != new or key not in base:
            out[key] = copy.deepcopy(new)
    return out


def resolve(path: Path, read: Callable[[Path], dict[str, Any]], _chain: tuple[Path, ...] = ()
            ) -> dict[str, Any]:
    """The document of ``path`` with its ``base`` chain merged in (``base`` removed)."""
    doc = read(path)
    if BASE_KEY not in doc:
        return doc
    ref = doc.pop(BASE_KEY)
    if not isinstance(ref, str) or not ref.strip():
        raise ConfigError(f"{path}: {BASE_KEY} = {ref!r}: expected the path of the config this file "
                          f"overlays (relative to {path.parent}), e.g. base = \"../agro.toml\"")
    target = (path.parent / ref).resolve()
    chain = (*_chain, path.resolve())
    if target in chain:
        raise ConfigError(f"{path}: {BASE_KEY} = {ref!r}: overlays form a cycle "
                          f"({' -> '.join(str(p) for p in (*chain, target))}); expected a chain that ends "
                          f"in a file without {BASE_KEY}")
    if len(chain) > MAX_BASE_DEPTH:
        raise ConfigError(f"{path}: {BASE_KEY} = {ref!r}: more than {MAX_BASE_DEPTH} overlays deep; "
                          f"expected at most {MAX_BASE_DEPTH}")
    if not target.is_file():
        raise ConfigError(f"{path}: {BASE_KEY} = {ref!r}: {target} is not a file; expected the path of "
                          f"the config this file overlays, relative to {path.parent}")
    return merge(resolve(target, read, chain), doc)
