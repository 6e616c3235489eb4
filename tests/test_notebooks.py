"""Execute every teaching notebook (notebooks/*.ipynb) top to bottom and fail on any error.

Each notebook reads ``JAXSPH_NB_SIZE`` in its first code cell; the suite sets ``small``
(fewer particles, fewer runs) so that all of them together take a few minutes on a
2-core CPU.  ``JAXSPH_NB_SIZE=full python -m pytest -m slow tests/test_notebooks.py``
runs them at the size they are committed with.  The kernel imports the jaxsph of this
checkout (the repository root is put first on its ``PYTHONPATH``), and the files a
notebook writes go to ``JAXSPH_NB_OUT`` (a temporary folder here).
"""
import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _execute(path: Path, size: str, out_dir: Path, timeout: int) -> None:
    nb = nbformat.read(path, as_version=4)
    env_before = {k: os.environ.get(k) for k in ("JAXSPH_NB_SIZE", "JAXSPH_NB_OUT", "PYTHONPATH")}
    # The kernel is a subprocess: it inherits this process's environment at start-up.
    os.environ["JAXSPH_NB_SIZE"] = size
    os.environ["JAXSPH_NB_OUT"] = str(out_dir)
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + ([env_before["PYTHONPATH"]] if env_before["PYTHONPATH"] else []))
    try:
        client = nbclient.NotebookClient(
            nb, kernel_name="python3", timeout=timeout,
            resources={"metadata": {"path": str(path.parent)}})
        client.execute()  # raises CellExecutionError on the first failing cell
    finally:
        for k, v in env_before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_readme_lists_the_notebooks_in_order():
    """notebooks/README.md names every notebook, in order; the ones not written are 'planned'."""
    import re

    rows = [line for line in (ROOT / "notebooks" / "README.md").read_text().splitlines()
            if re.match(r"\| \[?`\d\d_", line)]
    listed = [re.search(r"`(\d\d_\w+\.ipynb)`", r).group(1) for r in rows]
    assert listed == sorted(listed)
    present = {p.name for p in NOTEBOOKS}
    assert present <= set(listed)
    for row, name in zip(rows, listed):
        assert (name in present) != ("*planned*" in row), row
    assert {"01_kernels.ipynb", "02_particle_approximation.ipynb", "03_first_simulation.ipynb",
            "04_artificial_viscosity.ipynb"} <= present


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_small(path, tmp_path):
    _execute(path, "small", tmp_path, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_full(path, tmp_path):
    _execute(path, "full", tmp_path, timeout=600)
