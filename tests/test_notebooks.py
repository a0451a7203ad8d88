"""The analysis notebooks execute end to end on their tiny configuration (``ACSLWL_NB_TINY=1``).

``01_learning_to_detour`` runs phase 2 through the public API; ``02_detection_rates`` finds no
aggregate table at its tiny path and runs a tiny alpha sweep through ``acslwl-run -m`` itself.
Both are executed with nbclient in a fresh kernel; together they take well under three minutes.
The notebooks are committed without outputs.
"""

import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("01_learning_to_detour.ipynb", "02_detection_rates.ipynb")


def _execute(path: pathlib.Path, monkeypatch, run_dir=None) -> nbformat.NotebookNode:
    cache = os.environ.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
    monkeypatch.setenv("ACSLWL_NB_TINY", "1")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", cache)
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    monkeypatch.delenv("ACSLWL_ALPHA_AGGREGATE", raising=False)
    if run_dir is None:
        monkeypatch.delenv("ACSLWL_NB_RUN", raising=False)
    else:
        monkeypatch.setenv("ACSLWL_NB_RUN", str(run_dir))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=240, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    return nb


def _outputs(nb, kind):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
            if o.get("output_type") == kind or kind in o.get("data", {})]


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, name
    tagged = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1 and "ACSLWL_NB_TINY" in tagged[0].source


def test_learning_to_detour_notebook_executes(monkeypatch):
    nb = _execute(NOTEBOOKS / NAMES[0], monkeypatch)
    assert not _outputs(nb, "error")
    images = _outputs(nb, "image/png")
    # trajectories (few seeds and population, before/after), C_S panels, shares, C_U.
    assert len(images) >= 8
    text = "\n".join(o.get("text", "") for o in _outputs(nb, "stream"))
    assert "detection in epoch 0" in text and "target reached before" in text
    html = "\n".join(o["data"].get("text/plain", "") for o in _outputs(nb, "text/plain"))
    assert "paper P(HV=1)" in html and "paper P(BT'=1)" in html


def test_learning_to_detour_notebook_loads_an_existing_run(monkeypatch, tmp_path):
    import acslwl_jax as ax

    out = ax.run(overrides=["+sweep=tiny", "experiment.n_seeds=3", "experiment.seed=7",
                            "output.trace_seeds=2"]).save(tmp_path / "run")
    nb = _execute(NOTEBOOKS / NAMES[0], monkeypatch, run_dir=out)
    assert not _outputs(nb, "error")
    text = "\n".join(o.get("text", "") for o in _outputs(nb, "stream"))
    assert f"loaded {out}: 3 seeds x 2 epochs x 15 steps" in text and "2 traced seed(s)" in text
    html = "\n".join(o["data"].get("text/plain", "") for o in _outputs(nb, "text/plain"))
    assert "[floor-dependent]" in html and "(floor-invariant)" in html


def test_notebooks_use_the_public_api_only():
    import json

    for name in NAMES:
        code = "\n".join("".join(c["source"]) for c in json.loads((NOTEBOOKS / name).read_text())["cells"]
                         if c["cell_type"] == "code")
        assert "._" not in code.replace("__", ""), name  # no private name (plots._figure, ...)
        assert "acslwl_jax import params" not in code and "output import tables" not in code, name


def test_detection_rates_notebook_runs_its_own_tiny_sweep(monkeypatch):
    nb = _execute(NOTEBOOKS / NAMES[1], monkeypatch)
    assert not _outputs(nb, "error")
    text = "\n".join(o.get("text", "") for o in _outputs(nb, "stream"))
    assert "+sweep=[alpha,tiny]" in text
    assert len(_outputs(nb, "image/png")) >= 3
