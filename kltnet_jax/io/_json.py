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
