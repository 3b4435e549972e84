"""Every notebook in notebooks/ executes top to bottom (nbclient, python3 kernel), so a notebook
broken by an API change fails CI.

The kernel runs with ``POETJAX_NB_SMALL=1`` (the notebooks' smallest settings), the repository's
JAX compilation cache (inherited from conftest's environment) and ``POETJAX_NB_OUT`` in a temporary
directory, so nothing is written into the repository; 02_poet's POET run takes the stand-in
evaluation (``POETJAX_NB_EVALUATION=stand-in``: the same calls without compiling the physics, which
the other tests compile), its clip the physics. Outputs are not stored back: the
committed notebooks hold the outputs of a run with their default settings (01_walker) or with
``POETJAX_NB_SMALL=1`` (02_poet: a smoke POET run; 03_study: the stand-in evaluation), so a reader
sees the pictures without running anything; a notebook committed with its outputs cleared (after
a change to the code it calls) is exempt from that until it is executed again. Under
``POETJAX_NB_SMALL`` from a cold compilation cache on 2 idle CPU cores, 01_walker takes ~10-25 s
and 02_poet ~90 s, nearly all of it tracing and compiling the physics (2-3x that when the cores are
heavily shared); with a warm cache about 10 s and 30 s.
"""

import os
import pathlib

import nbformat
import pytest

nbclient = pytest.importorskip("nbclient")

NB_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 600


def test_notebooks_exist():
    assert [p.name for p in NOTEBOOKS][:2] == ["01_walker.ipynb", "02_poet.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_v4_with_its_outputs(path):
    """Valid nbformat v4, python3 kernel, committed executed top to bottom (execution counts
    1, 2, ...), no error outputs, and pictures among the outputs (01_walker: the bodies, the
    terrains, the rollout stills and its GIF)."""
    nb = nbformat.read(path, as_version=nbformat.NO_CONVERT)
    assert nb.nbformat == 4
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    if all(c.execution_count is None and not c.outputs for c in code):
        pytest.skip("outputs cleared (the code changed since its last run): execute it to store them")
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), "not run in order"
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"], "an error output is stored"
    images = [m for o in outputs for m in o.get("data", {}) if m.startswith("image/")]
    assert images, "no pictures stored"
    if path.stem == "01_walker":
        assert images.count("image/png") >= 4 and "image/gif" in images


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    root = str(NB_DIR.parent)  # the kernel imports this checkout, not another installed copy
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("POETJAX_NB_SMALL", "1")
    monkeypatch.setenv("POETJAX_NB_EVALUATION", "stand-in")  # 02_poet: its POET run, without physics
    monkeypatch.setenv("POETJAX_NB_OUT", str(tmp_path))
    monkeypatch.delenv("POETJAX_NB_GENERATIONS", raising=False)  # the small default
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NB_DIR)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    assert any(tmp_path.rglob("*.png")), "the notebook wrote no pictures"
