"""The notebooks under docs/notebooks/ (jupytext percent scripts, kept without outputs) executed in a Jupyter
kernel as a reader runs them: recording on, the viewer inline (``rerun-notebook``'s widget), no cell failing.

Each notebook's wall time is printed (``-s``) and kept as the test's ``seconds`` property (the JUnit report)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import jupytext
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "docs" / "notebooks").glob("*.py"))
WIDGET = "application/vnd.jupyter.widget-view+json"


def test_every_notebook_is_a_percent_script_without_outputs() -> None:
    assert {p.stem for p in NOTEBOOKS} >= {"quickstart", "own_data", "decoders", "study", "picture"}
    for path in NOTEBOOKS:
        text = path.read_text(encoding="utf-8")
        assert "formats: py:percent" in text, path.name
        notebook = jupytext.reads(text, fmt="py:percent")
        kinds = {cell.cell_type for cell in notebook.cells}
        assert kinds == {"markdown", "code"}, path.name
    assert not list((ROOT / "docs" / "notebooks").glob("*.ipynb")), "notebooks are kept as percent scripts only"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_with_the_viewer_inline(
    path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, record_property
) -> None:
    monkeypatch.setenv("RERUN", "on")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend
    notebook = jupytext.read(path)
    client = NotebookClient(
        notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    start = time.perf_counter()
    client.execute()  # a failing cell raises CellExecutionError with its traceback
    seconds = time.perf_counter() - start
    record_property("seconds", round(seconds, 1))
    print(f"{path.stem}: {seconds:.1f} s")
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.get("outputs", [])]
    shown = [o for o in outputs if WIDGET in o.get("data", {})]
    assert shown, f"{path.name}: no inline viewer was shown"
    errors = [o for o in outputs if o.get("output_type") == "error" or "Traceback" in o.get("text", "")]
    assert not errors, errors
