"""One rule for turning configs and results into JSON."""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(obj: Any, *, strict: bool = False) -> Any:
    """``obj`` as plain JSON types: dataclasses become dicts, tuples lists, paths and enums strings,
    NumPy scalars and arrays Python numbers and lists.

    Non-finite floats stay (Python's ``json`` writes and reads ``Infinity``/``NaN``; a lost track's
    infinite error is information) unless ``strict``, which turns them into ``None`` for readers
    that follow the JSON standard.  Tuples become lists so that a config resolved now compares
    equal to the same config read back from disk.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): jsonable(v, strict=strict) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, strict=strict) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), strict=strict)
    if isinstance(obj, np.generic):
        return jsonable(obj.item(), strict=strict)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) or not strict else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, enum.Enum):
        return jsonable(obj.value)
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


NO_DEFAULT = object()
"""What :func:`field_defaults` gives a field without a default."""


UNRECORDED = "unrecorded"
"""Field metadata key: the value a record written before the field existed stands for, where the
field's default has changed since it was added (``field(default=0.1, metadata={UNRECORDED: 1e-5})``:
older records ran at 1e-5, so they are not the same run as one at the new default)."""


def field_defaults(obj: Any) -> Any:
    """What a record that lacks a field of ``obj`` stands for, nested like ``jsonable(obj)``: the
    field's default (fields are added with defaults that keep the earlier behaviour), or its
    ``UNRECORDED`` metadata where the default changed later; a field holding a dataclass maps to
    that dataclass's own, a field without a default to ``NO_DEFAULT``."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        return NO_DEFAULT
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if UNRECORDED in f.metadata:
            out[f.name] = jsonable(f.metadata[UNRECORDED])
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            out[f.name] = field_defaults(value)
        elif f.default is not dataclasses.MISSING:
            out[f.name] = jsonable(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = jsonable(f.default_factory())
        else:
            out[f.name] = NO_DEFAULT
    return out


def _is_default(value: Any, default: Any) -> bool:
    if isinstance(default, dict) and isinstance(value, dict):
        return all(k in default and _is_default(v, default[k]) for k, v in value.items())
    return default is not NO_DEFAULT and value == default


def config_differences(old: Any, new: Any, defaults: Any = NO_DEFAULT, path: str = "") -> list[str]:
    """Where the recorded config ``old`` and this run's ``new`` differ, as ``"a.b: old -> new"``.

    A key that ``new`` has and ``old`` lacks is a field added to the code after ``old`` was
    written; it is no difference when its value is the field's default (``defaults``, nested like
    ``new``), because fields are added with defaults that keep the earlier behaviour.  Such a key
    set to anything else, a key that ``old`` has and ``new`` lacks, or a changed value, is one.
    """
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            sub = f"{path}.{k}" if path else k
            d = defaults.get(k, NO_DEFAULT) if isinstance(defaults, dict) else NO_DEFAULT
            if k not in old:
                if not _is_default(new[k], d):
                    out.append(f"{sub}: (not recorded) -> {new[k]!r}")
            elif k not in new:
                out.append(f"{sub}: {old[k]!r} -> (no such field)")
            else:
                out.extend(config_differences(old[k], new[k], d, sub))
        return out
    return [] if old == new else [f"{path}: {old!r} -> {new!r}"]


def dataclass_from_record(cls: type, record: dict) -> Any:
    """Rebuild the (nested, frozen) dataclass ``cls`` from ``record``, as :func:`jsonable` wrote it.

    Fields that ``record`` lacks take their defaults (fields added to the code after the record
    was written); a key that ``cls`` has no field for raises ``ValueError`` naming it.  Types come
    from the annotations: dataclass fields recurse, ``Path`` (also ``Path | None``) and tuple
    fields get their types back.  The result written out again equals ``record`` on every key
    ``record`` has, or ``ValueError`` says where it does not (a type this rule does not know)."""

    def build(tp, value, path):
        if value is None:
            return None
        origin = typing.get_origin(tp)
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if origin in (typing.Union, types.UnionType) and len(args) == 1:
            return build(args[0], value, path)
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ValueError(f"{path or cls.__name__}: expected a record of {tp.__name__}, got {value!r}")
            hints = typing.get_type_hints(tp)
            names = {f.name for f in dataclasses.fields(tp)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise ValueError(f"{path or cls.__name__}: {tp.__name__} has no field {', '.join(unknown)}")
            return tp(**{k: build(hints[k], v, f"{path}.{k}" if path else k) for k, v in value.items()})
        if tp is Path:
            return Path(value)
        if origin is tuple and isinstance(value, list):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(build(args[0], v, path) for v in value)
            if len(args) == len(value):
                return tuple(build(a, v, path) for a, v in zip(args, value))
            return tuple(value)
        return value

    obj = build(cls, record, "")
    diffs = config_differences(record, jsonable(obj), field_defaults(obj))
    if diffs:
        raise ValueError(f"{cls.__name__}: the record does not round-trip: {'; '.join(diffs)}")
    return obj
