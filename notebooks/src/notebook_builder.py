"""Shared by the notebook builders: ``python notebooks/src/build_NN_name.py`` writes
``notebooks/NN_name.ipynb`` (without outputs) from a list of ``(kind, source)`` cells."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook


def write_notebook(cells, filename: str) -> Path:
    """Write ``cells`` (``("md" | "code", source)`` pairs) to ``notebooks/<filename>``."""
    nb = new_notebook()
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    path = Path(__file__).resolve().parents[1] / filename
    nbformat.write(nb, path)
    print(f"wrote {path}")
    return path
