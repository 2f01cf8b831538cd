"""Every notebook runs end to end with tiny settings (TORCHHAND_NB_QUICK=1)."""
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
# 02 and 03 compile optimizers (~80 s each): they run with `pytest -m slow`, so that the default run stays
# within its ~10-minute budget; 01 runs in both
QUICK = ["01_hand_model.ipynb", pytest.param("02_optimizers.ipynb", marks=pytest.mark.slow),
         pytest.param("03_tracking.ipynb", marks=pytest.mark.slow)]


def _run(name, tmp_path):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    os.environ["TORCHHAND_NB_QUICK"] = "1"
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    return nb


def _outputs(nb) -> str:
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


@pytest.mark.parametrize("name", QUICK)
def test_notebook_runs(name, tmp_path):
    nb = _run(name, tmp_path)
    text = _outputs(nb)
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert images >= 1, f"{name} drew no figure"
    if name.startswith("01"):
        assert "non-tip joints inside the mesh (winding number > 0.5): 16 of 16" in text
        assert "minimum at truth (all points): True" in text
    if name.startswith("02"):
        assert "icp-pso-k4" in text


@pytest.mark.slow
def test_compile_notebook_runs(tmp_path):
    text = _outputs(_run("04_compile_benchmark.ipynb", tmp_path))
    assert "speed-up" in text
