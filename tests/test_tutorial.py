"""examples/tutorial.ipynb runs top to bottom (nbclient), so the tutorial never rots."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "tutorial.ipynb"


def test_tutorial_notebook_executes(tmp_path, monkeypatch):
    # the kernel is a new process in tmp_path: relative PYTHONPATH entries (PYTHONPATH=src) must
    # still point at this checkout
    entries = [e for e in os.environ.get("PYTHONPATH", "").split(os.pathsep) if e]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(str(Path(e).resolve()) for e in entries))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the tutorial's model folder (mkdtemp) goes here
    monkeypatch.delenv("MPLBACKEND", raising=False)  # dfsb.figures sets Agg for this process
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit it without outputs"
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()  # raises on any error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(figures) == 3
    assert "the loaded model predicts the same: True" in text
    assert "chosen: {'lags'" in text
