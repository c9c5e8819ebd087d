"""The layer rules of docs/DESIGN.md, read from the source: every import statement of a layer's
modules (at module level or inside a function, absolute or relative) names only the layers it may
use.  A static scan, so a lazy import inside a function breaks a rule as surely as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Layer -> the other project layers it may import (kltnet_jax.<name>; "data_gen" is the generator).
# Private top-level helpers (_track_result, _malloc, _compile_cache) are shared utilities.
_UTIL = {"_track_result", "_malloc", "_compile_cache"}
ALLOWED: dict[str, set[str]] = {
    "geometry": set(),
    "ops": set(),
    "io": set(),
    "models": {"geometry", "ops"},
    "losses": {"geometry", "ops"},
    "pretrained": {"io", "models", "ops"},
    "tracker": {"io", "models", "ops", "pretrained"} | _UTIL,
    "vio": {"geometry", "io"} | _UTIL,
    "viz": {"geometry", "io"} | _UTIL,
    "eval": {"geometry", "ops", "io", "models", "pretrained", "tracker", "losses", "data_gen"} | _UTIL,
    "train": {"geometry", "ops", "io", "models", "pretrained", "losses", "data_gen"} | _UTIL,
    "frontends": {"tracker", "eval"},
    "data_gen": {"geometry"},
}
# Everything below the commands: none of them imports the command layer or the entry point.
LIBRARY = set(ALLOWED) - {"data_gen"}
COMMAND_LAYERS = {"commands", "cli", "bench"}


def _layer_of(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    if rel[0] == "data_gen":
        return "data_gen"
    return rel[1].removesuffix(".py")


def _imported_layers(path: Path) -> set[str]:
    """The project layers ``path`` imports: ``kltnet_jax.<layer>`` names (``from kltnet_jax import
    vio`` counts as vio) and ``data_gen``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = list(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found: set[str] = set()

    def add(module: str, names: list[str]) -> None:
        parts = module.split(".")
        if parts[0] == "data_gen":
            found.add("data_gen")
        elif parts[0] == "kltnet_jax":
            if len(parts) > 1:
                found.add(parts[1])
            else:
                found.update(names)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, [])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            add(module, [a.name for a in node.names])
    return found


def _modules(layer: str) -> list[Path]:
    if layer == "data_gen":
        return sorted((ROOT / "data_gen").rglob("*.py"))
    d = ROOT / "kltnet_jax" / layer
    return sorted(d.rglob("*.py")) if d.is_dir() else [ROOT / "kltnet_jax" / f"{layer}.py"]


def _violations(layer: str, allowed: set[str]) -> list[str]:
    own = {layer}
    bad = []
    for path in _modules(layer):
        for used in sorted(_imported_layers(path) - own - allowed):
            bad.append(f"{path.relative_to(ROOT)} imports {used}")
    return bad


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_each_layer_imports_only_what_it_may(layer):
    assert _modules(layer) and all(p.is_file() for p in _modules(layer)), f"no modules for layer {layer}"
    assert not _violations(layer, ALLOWED[layer])


def test_no_library_layer_imports_the_commands():
    bad = [v for layer in sorted(LIBRARY) for v in _violations(layer, set(ALLOWED) | _UTIL | {"data_gen"})]
    used = {v.rsplit(" ", 1)[1] for v in bad}
    assert not (used & COMMAND_LAYERS), bad


def test_every_layer_is_ruled():
    """A new top-level module or subpackage of kltnet_jax must get a rule here (or be a command)."""
    names = {p.name.removesuffix(".py") for p in (ROOT / "kltnet_jax").iterdir() if p.suffix == ".py" or p.is_dir()}
    names -= {"__init__", "__pycache__", "weights"} | _UTIL | COMMAND_LAYERS
    assert names <= set(ALLOWED), sorted(names - set(ALLOWED))


def test_the_scan_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    """The oracle for the scan itself: a function-level absolute import and a relative one."""
    pkg = tmp_path / "kltnet_jax" / "geometry"
    pkg.mkdir(parents=True)
    mod = pkg / "_bad.py"
    mod.write_text("def f():\n    from kltnet_jax.train import fit\n    from ..models import x\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    assert _imported_layers(mod) == {"train", "models"}
    assert _violations("geometry", set()) == [
        "kltnet_jax/geometry/_bad.py imports models",
        "kltnet_jax/geometry/_bad.py imports train",
    ]
