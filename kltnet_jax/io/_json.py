"""One rule for turning configs and results into JSON."""

from __future__ import annotations

import dataclasses
import enum
import math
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


def field_defaults(obj: Any) -> Any:
    """The defaults of ``obj``'s dataclass fields, nested like ``jsonable(obj)``: a field holding a
    dataclass maps to that dataclass's own defaults, a field without a default to ``NO_DEFAULT``."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        return NO_DEFAULT
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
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
