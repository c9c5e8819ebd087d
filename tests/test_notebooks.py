"""Every notebook runs top to bottom without a cell error; its ``.ipynb`` matches its source and
is stored without outputs.

The sources are the jupytext percent-format scripts ``notebooks/*.py``, each paired with the
``.ipynb`` of the same name (``jupytext --sync notebooks/*.py`` after editing either; see
``notebooks/README.md``).  The scripts are what runs here; the ``.ipynb`` files must hold the same
cells.  New notebooks are picked up by the globs; nothing to register.  The kernel is a temporary
kernelspec that runs *this* interpreter (``sys.executable``): a ``python3`` kernelspec elsewhere
on the Jupyter path (a user-level one pointing at another Python) cannot shadow it, and nothing is
installed into the environment or the user's Jupyter directories.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
jupytext = pytest.importorskip("jupytext")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
SOURCES = sorted(NOTEBOOK_DIR.glob("*.py"))
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
PAIRING = "ipynb,py:percent"
SYNC_HINT = "edit the .py, then run `jupytext --sync notebooks/*.py` (notebooks/README.md)"
KERNEL_NAME = "kltnet-test-python"
CELL_TIMEOUT_S = 300  # one cell; whole notebooks are meant to take a minute or a few


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernelspec on a private JUPYTER_PATH entry whose argv is this interpreter."""
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = root / "kernels" / KERNEL_NAME
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "kltnet-jax tests",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    mp = pytest.MonkeyPatch()
    # JUPYTER_PATH entries come before the user and environment data directories.
    mp.setenv("JUPYTER_PATH", str(root))
    yield KERNEL_NAME
    mp.undo()


def _ids(paths):
    return [p.name for p in paths]


def test_every_source_has_its_notebook():
    assert SOURCES, f"no notebook sources in {NOTEBOOK_DIR}"
    sources, notebooks = {p.stem for p in SOURCES}, {p.stem for p in NOTEBOOKS}
    assert sources == notebooks, (
        f"sources without .ipynb: {sorted(sources - notebooks)}, .ipynb without source: {sorted(notebooks - sources)}; "
        + SYNC_HINT
    )


def _cells(nb):
    return [(c.cell_type, c.source) for c in nb.cells]


@pytest.mark.parametrize("path", SOURCES, ids=_ids(SOURCES))
def test_notebook_matches_its_source(path):
    """The .ipynb holds exactly the cells of its jupytext source, and the source is paired with it."""
    source = jupytext.read(path)
    assert source.metadata.get("jupytext", {}).get("formats") == PAIRING, (
        f"{path.name}: its jupytext header must pair it with the notebook (formats: {PAIRING})"
    )
    ipynb = path.with_suffix(".ipynb")
    if not ipynb.exists():
        pytest.fail(f"{ipynb.name} is missing; {SYNC_HINT}")
    want, got = _cells(source), _cells(nbformat.read(ipynb, as_version=4))
    differ = [i for i, (a, b) in enumerate(zip(want, got)) if a != b]
    assert len(want) == len(got) and not differ, (
        f"{ipynb.name} is out of sync with {path.name}: {len(got)} cells against {len(want)}"
        f"{f', first differing cell {differ[0]}' if differ else ''}; {SYNC_HINT}"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [
        i
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)
    ]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs; clear them before committing"


# Notebooks that read an ablation run directory get the suite's shared smoke run (see
# tests/conftest.py) instead of running the smoke preset again inside the kernel.  The smoke run
# is built once per process, so these run on the pytest-xdist worker of the runner's tests; the
# others are free to run beside them (one group holding every notebook made that worker the
# suite's last by a minute).
NEEDS_ABLATION_RUN = {"03_weight_supervision"}


def _execution_params(paths):
    return [
        pytest.param(
            p, id=p.name, marks=[pytest.mark.xdist_group("smoke_ablation")] if p.stem in NEEDS_ABLATION_RUN else []
        )
        for p in paths
    ]


@pytest.mark.parametrize("path", _execution_params(SOURCES))
def test_notebook_executes(path, kernel_name, request, monkeypatch):
    if path.stem in NEEDS_ABLATION_RUN:
        monkeypatch.setenv("KLTNET_RUN_DIR", str(request.getfixturevalue("smoke_ablation")))
    nb = jupytext.read(path)  # the source, as the notebook it pairs with (test above: same cells)
    client = nbclient.NotebookClient(
        nb,
        kernel_name=kernel_name,
        timeout=CELL_TIMEOUT_S,
        allow_errors=False,  # the first failing cell raises CellExecutionError with its traceback
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},  # run where the notebook lives
    )
    client.execute()
    assert any(c.cell_type == "code" for c in nb.cells), f"{path.name} has no code cell"
