"""One bounded schema for the config: each key declared once, on its frozen dataclass field.

A key is one annotated field::

    max_age_ms: Annotated[float, num(0.0, 200.0, "older attitude -> FAULT", default=5.0, lo_open=True)]

i.e. its type, a finite range (or an enumeration), its TOML default and its documentation.
pydantic (v2) validates a TOML-shaped dict (what ``tomllib`` returns, what a flight log stores
in ``meta.json``) into the dataclasses with these constraints (:func:`validate`); the same
declarations drive the key reference in docs/config.md (:func:`keys`) and the property tests'
strategies. Scalars are strict (``true`` is not a number, ``"1"`` is not an integer; an integer
is accepted for a float), unknown keys are refused, NaN and infinities are refused.

Errors are one :class:`~drivers.errors.ConfigError` line naming the file, the key, the declared
range and the value::

    config/agro.toml: loop.telemetry_ring: expected an integer >= 16 and <= 65536, found 1000000

Cross-key rules (a timeout against a rate, names that must exist) are not here: they need the
whole config and live next to it (:mod:`firmware_py.config`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, TypeVar

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from drivers.errors import ConfigError

# pydantic config every schema dataclass carries as ``__pydantic_config__``
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
# names that end up in the status line, --skip-nodes NAME,NAME and --bus-map NAME=NAME: no separator,
# no whitespace, no control character
NAME_PATTERN = r"^[A-Za-z0-9_.:+\-]{1,32}$"
NAME_DOC = "1-32 characters of A-Z a-z 0-9 _ . : + - (no comma, '=', space or newline)"
MAX_TEXT = 4096        # any other string key, characters

_T = TypeVar("_T")
DERIVED = "(derived)"     # KeySpec.default of a key whose default is computed (another key, a table)


def num(lo: float, hi: float, doc: str, *, default: float | None = None, lo_open: bool = False,
        hi_open: bool = False) -> Any:
    """A float key in [lo, hi] ((lo, ...] when ``lo_open``); ``default`` None: required."""
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"a key's range must be finite and non-empty, found [{lo}, {hi}]")
    bounds: dict[str, Any] = {"gt" if lo_open else "ge": lo, "lt" if hi_open else "le": hi}
    return _field(doc, default, strict=True, **bounds)


def integer(lo: int, hi: int, doc: str, *, default: int | None = None,
            choices: Sequence[int] | None = None) -> Any:
    """An integer key in [lo, hi] (``choices``: only these values)."""
    if lo >= hi:
        raise ValueError(f"a key's range must be non-empty, found [{lo}, {hi}]")
    extra = {"enum": list(choices)} if choices is not None else None
    return _field(doc, default, strict=True, ge=lo, le=hi, json_schema_extra=extra)


def flag(doc: str, *, default: bool | None = None) -> Any:
    """A boolean key."""
    return _field(doc, default, strict=True)


def text(doc: str, *, default: str | None = None, choices: Sequence[str] | None = None,
         pattern: str | None = None, max_length: int = MAX_TEXT, pattern_doc: str = "") -> Any:
    """A string key: one of ``choices``, or matching ``pattern`` (described by ``pattern_doc``)."""
    extra: dict[str, Any] = {}
    if choices is not None:
        pattern = "^(" + "|".join(re.escape(c) for c in choices) + ")$"
        extra["enum"] = list(choices)
    if pattern_doc:
        extra["pattern_doc"] = pattern_doc
    return _field(doc, default, strict=True, pattern=pattern, max_length=max_length,
                  json_schema_extra=extra or None)


def items(n_min: int, n_max: int, doc: str, *, default: Any = None, alias: str | None = None) -> Any:
    """A list key (numbers, integers or [[tables]]) of ``n_min`` ... ``n_max`` items; the items'
    own bounds are on the item type."""
    return _field(doc, default, min_length=n_min, max_length=n_max, alias=alias)


def table(doc: str, *, default_factory: Any = None, alias: str | None = None) -> Any:
    """A sub-table; ``default_factory`` None: required."""
    if default_factory is None:
        return Field(description=doc, alias=alias)
    return Field(description=doc, default_factory=default_factory, alias=alias)


def _field(doc: str, default: Any, alias: str | None = None, **kw: Any) -> Any:
    kw = {k: v for k, v in kw.items() if v is not None}
    if callable(default):
        return Field(description=doc, default_factory=default, alias=alias, **kw)
    if default is None:
        return Field(description=doc, alias=alias, **kw)
    return Field(description=doc, default=default, alias=alias, **kw)


# ------------------------------------------------------------ introspection ---
@dataclass(frozen=True)
class KeySpec:
    """One TOML key as declared: its dotted path (``[]`` for any list index), kind, range, default."""

    path: str
    kind: str                     # number | integer | boolean | string | numbers | integers | table | tables
    doc: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    pattern: str | None = None
    pattern_doc: str = ""
    min_items: int | None = None
    max_items: int | None = None
    max_length: int | None = None
    required: bool = True
    default: Any = None

    def expected(self) -> str:
        """What the key accepts, in words: 'a number > 0 and <= 10000', "one of 'pd', 'fl'", ..."""
        if self.kind in ("numbers", "integers"):
            n = (f"{self.min_items}" if self.min_items == self.max_items
                 else f"{self.min_items} to {self.max_items}")
            each = self._scalar().replace("a number", "numbers").replace("an integer", "integers")
            return f"a list of {n} {each}"
        if self.kind == "tables":
            return f"an array of {self.min_items} to {self.max_items} tables ([[...]])"
        return self._scalar()

    def _scalar(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind in ("number", "numbers", "integer", "integers"):
            if self.kind.startswith("integer"):
                return f"an integer in [{_g(self.lo)}, {_g(self.hi)}]"
            return (f"a number {'>' if self.lo_open else '>='} {_g(self.lo)} and "
                    f"{'<' if self.hi_open else '<='} {_g(self.hi)}")
        if self.kind == "boolean":
            return "true or false"
        if self.kind == "string":
            if self.pattern_doc:
                return f"a string of {self.pattern_doc}"
            return f"a string of at most {self.max_length} characters"
        return "a table"


def _g(x: float | None) -> str:
    return "?" if x is None else (str(x) if isinstance(x, int) else f"{x:g}")


def _unwrap(tp: Any) -> tuple[Any, FieldInfo | None]:
    if typing.get_origin(tp) is typing.Annotated:
        base, *meta = typing.get_args(tp)
        infos = [m for m in meta if isinstance(m, FieldInfo)]
        return base, (FieldInfo.merge_field_infos(*infos) if infos else None)
    return tp, None


def _bounds(info: FieldInfo | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in (info.metadata if info is not None else []):
        for attr, key, is_open in (("gt", "lo", True), ("ge", "lo", False), ("lt", "hi", True),
                                   ("le", "hi", False)):
            v = getattr(m, attr, None)
            if v is not None:
                out[key] = v
                out[f"{key}_open"] = is_open
        for attr, key in (("min_length", "min_items"), ("max_length", "max_items"), ("pattern", "pattern")):
            v = getattr(m, attr, None)
            if v is not None:
                out[key] = v
    extra = info.json_schema_extra if info is not None and isinstance(info.json_schema_extra, dict) else {}
    if "enum" in extra:
        out["choices"] = tuple(extra["enum"])      # type: ignore[arg-type]
    if "pattern_doc" in extra:
        out["pattern_doc"] = extra["pattern_doc"]
    return out


def _kind(base: Any) -> str:
    return {float: "number", int: "integer", bool: "boolean", str: "string"}.get(base, "table")


@cache
def keys(cls: type, prefix: str = "") -> tuple[KeySpec, ...]:
    """Every key of the schema dataclass ``cls`` (and its sub-tables), in declaration order."""
    out: list[KeySpec] = []
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        if not f.init or f.name == "source":
            continue
        base, info = _unwrap(hints[f.name])
        name = (info.alias if info is not None and info.alias else f.name)
        path = f"{prefix}.{name}" if prefix else name
        doc = (info.description or "") if info is not None else ""
        required = info is None or info.is_required()
        default: Any = None
        if info is not None and not required:
            default = DERIVED if info.default_factory is not None else info.get_default()
        if f.default is not dataclasses.MISSING:
            required, default = False, f.default
        elif f.default_factory is not dataclasses.MISSING:
            required, default = False, DERIVED
        common = {"doc": doc, "required": required, "default": default, **_bounds(info)}
        if typing.get_origin(base) is tuple:
            item_tp, item_info = _unwrap(typing.get_args(base)[0])
            if dataclasses.is_dataclass(item_tp):
                out.append(KeySpec(path, "tables", **common))
                out.extend(keys(typing.cast(type, item_tp), f"{path}[]"))
            else:
                item = _bounds(item_info)
                out.append(KeySpec(path, _kind(item_tp) + "s", **{**common, **item,
                                                                  "min_items": common.get("min_items"),
                                                                  "max_items": common.get("max_items")}))
        elif dataclasses.is_dataclass(base):
            if name == "gains":                 # kept flat in its table (see ``flatten``)
                out.extend(keys(base, prefix))  # type: ignore[arg-type]
            else:
                out.append(KeySpec(path, "table", **common))
                out.extend(keys(base, path))    # type: ignore[arg-type]
        else:
            kind = _kind(base)
            if kind == "string":
                common["max_length"] = common.pop("max_items", None)
                common.pop("min_items", None)
            out.append(KeySpec(path, kind, **common))
    return tuple(out)


def leaf_keys(cls: type) -> tuple[KeySpec, ...]:
    """The keys that hold values (no tables)."""
    return tuple(k for k in keys(cls) if k.kind not in ("table", "tables"))


# --------------------------------------------------------------- validation ---
@cache
def _adapter(cls: type) -> TypeAdapter[Any]:
    return TypeAdapter(cls)


def validate(cls: type[_T], data: Mapping[str, Any], source: str) -> _T:
    """``data`` as a ``cls`` instance, or a :class:`ConfigError` naming the first bad key."""
    try:
        return typing.cast(_T, _adapter(typing.cast(type, cls)).validate_python(data))
    except ValidationError as exc:
        raise ConfigError(_one_line(cls, exc, source)) from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply (expected a config document)") from None


_BOUND_OPS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}


def _one_line(cls: type, exc: ValidationError, source: str) -> str:
    err = exc.errors(include_url=False)[0]
    loc = [p for p in err["loc"] if p != "gains"]
    dotted = "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else str(p))
                     for i, p in enumerate(loc))
    pattern = "".join("[]" if isinstance(p, int) else (f".{p}" if i else str(p)) for i, p in enumerate(loc))
    by_path = {k.path: k for k in keys(cls)}
    value = err.get("input")
    kind = err["type"]
    if kind == "missing":
        return f"{source}: {dotted}: missing required key"
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        parent = pattern.rpartition(".")[0] if "." in pattern else ""
        known = sorted(k.path.rpartition(".")[2] for k in keys(cls)
                       if k.path.rpartition(".")[0] == parent and "[]" not in k.path[len(parent):])
        return f"{source}: {dotted}: unknown key (known: {', '.join(known)})"
    spec = by_path.get(pattern)
    if spec is None and pattern.endswith("[]"):     # an item of a list: the list's own spec
        spec = by_path.get(pattern[:-2])
    expected = spec.expected() if spec is not None else err["msg"]
    if spec is not None and spec.kind in ("numbers", "integers") and pattern.endswith("[]"):
        expected = spec._scalar()
    bound = err.get("ctx") or {}
    if spec is not None and spec.kind.startswith("number") and kind in _BOUND_OPS:
        # the bound it broke, as the hand-written checks said it ("a number <= 0.99")
        expected = f"a number {_BOUND_OPS[kind]} {_g(next(iter(bound.values()), None))}"
    if isinstance(value, float) and not math.isfinite(value):
        expected = expected.replace("a number", "a finite number", 1)
    return f"{source}: {dotted}: expected {expected}, found {value!r}"
