"""The quickstart notebook runs top to bottom in a fresh kernel and shows what it promises.

The kernel is ``python3``: ipykernel provides it for the running interpreter whether or not a
kernelspec was ever installed (jupyter_client falls back to ipykernel's own spec and launches
it with ``sys.executable``), so the test needs nothing beyond ``pip install -e .[test]``.
"""

import re
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import NATIVE_KERNEL_NAME, find_kernel_specs
from nbclient import NotebookClient

from jglocal import friction

#: end-to-end runs of minutes: CI runs them after the default run (D21)
pytestmark = pytest.mark.heavy

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "quickstart.ipynb"


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    assert NATIVE_KERNEL_NAME in find_kernel_specs(), "ipykernel's python3 kernel is missing"
    nb = nbformat.read(NOTEBOOK, as_version=4)
    workdir = tmp_path_factory.mktemp("notebook")
    client = NotebookClient(nb, timeout=600, kernel_name=NATIVE_KERNEL_NAME,
                            resources={"metadata": {"path": str(workdir)}})
    client.execute()  # raises CellExecutionError, with the cell and traceback, on any error
    return nb, workdir


def cell(nb, tag: str):
    matches = [c for c in nb.cells if tag in c.get("metadata", {}).get("tags", [])]
    assert len(matches) == 1, f"expected one cell tagged {tag!r}, found {len(matches)}"
    return matches[0]


def text(c) -> str:
    return "".join(o.get("text", "") for o in c.outputs if o.output_type == "stream")


def has_image(c) -> bool:
    return any("image/png" in o.get("data", {}) for o in c.outputs
               if o.output_type in ("display_data", "execute_result"))


def test_no_cell_errors(executed):
    nb, workdir = executed
    for c in nb.cells:
        if c.cell_type == "code":
            assert not [o for o in c.outputs if o.output_type == "error"], c.source[:200]
            assert c.execution_count is not None
    assert list(workdir.iterdir()) == []  # the notebook writes nothing


def test_setup_enables_float64(executed):
    assert "default float: float64" in text(cell(executed[0], "setup"))


def test_design_reports_d6_diagnostics(executed):
    out = text(cell(executed[0], "design"))
    residual = float(re.search(r"global CARE residual \(relative\): (\S+)", out).group(1))
    assert residual < 1e-10
    assert "status                         : OK" in out
    assert float(re.search(r"spectral abscissa of A_cl\s*: (\S+)", out).group(1)) < 0


def test_rollout_timing_and_figure(executed):
    nb = executed[0]
    out = text(cell(nb, "rollout"))
    match = re.search(r"first call \(trace \+ compile \+ run\): (\S+) s; second call: (\S+) ms",
                      out)
    first_s, second_ms = float(match.group(1)), float(match.group(2))
    assert second_ms * 1e-3 < first_s  # the second call reuses the compiled program
    assert len(re.findall(r"^(odd|even) +F[xy] ", out, flags=re.M)) == 4
    assert has_image(cell(nb, "rollout-plot"))


def test_sweep_prints_a_row_per_named_scenario(executed):
    nb = executed[0]
    out = text(cell(nb, "sweep"))
    names = list(friction.named_scenarios(1.0))
    for name in names:
        row = re.search(rf"^{name} +(-?\d+) +(\S+) ", out, flags=re.M)
        assert row, f"no table row for {name}"
        assert int(row.group(1)) == 0  # every design succeeded
        assert float(row.group(2)) < 0  # and is stable
    assert has_image(cell(nb, "sweep-plot"))


def test_tuning_lowers_the_loss(executed):
    nb = executed[0]
    c = cell(nb, "tuning")
    out = text(c)
    match = re.search(r"initial loss (\S+), final loss (\S+), best loss (\S+)", out)
    initial, final, best = (float(match.group(k).rstrip(",")) for k in (1, 2, 3))
    assert final < initial and best < initial
    assert "20 steps on 8 scenarios" in out
    assert has_image(c)
    tuned = text(cell(nb, "tuned"))
    assert len(re.findall(r"^(Q_|R_|r_)\S* +\S+ +\S+$", tuned, flags=re.M)) == 14
    for name in friction.named_scenarios(1.0):
        assert re.search(rf"^{name} +-?\d+ ", tuned, flags=re.M), f"no tuned row for {name}"
