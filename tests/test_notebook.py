"""The example notebook (examples/design.ipynb) runs top to bottom in a fresh kernel and shows what it says."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "examples" / "design.ipynb"


def _outputs(nb, kind):
    return [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs if o.output_type == kind]


def _text(nb):
    parts = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            parts.append(o.get("text", ""))
            data = o.get("data", {})
            parts += [data.get("text/plain", ""), data.get("text/html", "")]
    return "\n".join(parts)


def test_example_notebook_executes_and_shows_its_results(tmp_path):
    nbformat = pytest.importorskip("nbformat", reason="the dev extra installs nbformat")
    nbclient = pytest.importorskip("nbclient", reason="the dev extra installs nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = []  # what is checked below comes from this run, not from the stored outputs
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}},
                            ).execute()
    assert _outputs(nb, "error") == []
    assert not any(o.get("name") == "stderr" and "Traceback" in o.get("text", "") for o in _outputs(nb, "stream"))
    text = _text(nb)
    html = [o["data"]["text/html"] for o in _outputs(nb, "execute_result") if "text/html" in o.get("data", {})]
    assert any("SUCCESS" in h and "<table>" in h and "phase margin" in h for h in html)  # the design's table
    assert any("FAILED" in h for h in html)  # the proportional gain's evaluation
    pngs = [o for o in _outputs(nb, "execute_result") + _outputs(nb, "display_data") if "image/png" in o.get("data", {})]
    assert len(pngs) >= 3  # Bode, step, the diverging step
    assert "Design(success=True" in text and "TransferFunction" in text and "python-control: PM =" in text
    pm_line = next(line for line in text.splitlines() if line.startswith("python-control: PM ="))
    ours, theirs = (float(part.split("PM = ")[1].split(" deg")[0]) for part in pm_line.split(";"))
    assert ours == pytest.approx(theirs, rel=1e-3)
    assert text.count("SUCCESS in") == 3  # the loaded agent designed all three plants


def test_stored_notebook_has_outputs_and_no_errors():
    nbformat = pytest.importorskip("nbformat", reason="the dev extra installs nbformat")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count for c in code)  # committed executed, in order
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1))
    assert _outputs(nb, "error") == []
