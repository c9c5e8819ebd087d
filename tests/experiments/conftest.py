"""``experiments/`` is a folder of runnable configs beside the package, not part of the installed
distribution: make it importable from the repository root however pytest is started."""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
