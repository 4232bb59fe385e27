"""Every notebook in notebooks/ runs top to bottom, shows each figure it makes, and
01_sampling_bias's printed p-values say what its text claims (outputs are not kept)."""

import math
import re
from pathlib import Path

import pytest
from scipy import stats

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))

# Run first in the kernel: count every matplotlib Figure the notebook builds (isojax.plot's
# and its own), so that a figure built but never displayed fails the test.
COUNT_FIGURES = """\
import matplotlib.figure as _test_mf
_test_figures = [0]
_test_init = _test_mf.Figure.__init__
def _test_counting_init(self, *args, **kwargs):
    _test_figures[0] += 1
    _test_init(self, *args, **kwargs)
_test_mf.Figure.__init__ = _test_counting_init
"""
REPORT = 'print("FIGURES MADE", _test_figures[0])'


def execute(path):
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "commit notebooks with outputs stripped"
    )
    body = len(nb.cells)
    nb.cells.insert(0, nbformat.v4.new_code_cell(COUNT_FIGURES))
    nb.cells.append(nbformat.v4.new_code_cell(REPORT))
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    assert len(nb.cells) == body + 2
    return nb.cells[1:-1], "".join(o.get("text", "") for o in nb.cells[-1].outputs)


def outputs(cells):
    return [o for c in cells if c.cell_type == "code" for o in c.outputs]


def stdout(cells):
    return "".join(o.text for o in outputs(cells) if o.output_type == "stream")


def test_notebooks_exist():
    assert len(NOTEBOOKS) >= 5


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_and_shows_its_figures(path):
    cells, report = execute(path)
    errors = [o for o in outputs(cells) if o.output_type == "error"]
    assert not errors, [f"{o.ename}: {o.evalue}" for o in errors]
    made = int(re.search(r"FIGURES MADE (\d+)", report).group(1))
    images = sum("image/png" in o.get("data", {}) for o in outputs(cells))
    assert made >= 1, f"{path.name} makes no figure"
    assert images >= made, f"{path.name} makes {made} figures but shows {images} images"
    if path.name.startswith("01_"):
        check_sampling_bias(stdout(cells))


LINE = re.compile(r"^(?P<name>\S.*?)\s+chi2 =\s*(?P<stat>\S+)\s+df = (?P<df>\d+)\s+p = (?P<p>\S+)$")
NAIVE = ("marching-cubes vertices", "one-face projection", "area-weighted MC triangles")


def parse_p_values(text):
    """{sampler: p} from 01's table; each p is checked against its printed chi2 and df."""
    found = {}
    for line in text.splitlines():
        m = LINE.match(line.strip())
        if m:
            stat, df = float(m["stat"]), int(m["df"])
            p = float(m["p"])  # "1e-6128" (from logsf, below float range) reads as 0.0
            log10p = stats.chi2.logsf(stat, df) / math.log(10)
            if math.isfinite(log10p):
                # chi2 is printed to 0.1: allow that rounding, in log10 p
                assert p > 0 and abs(math.log10(p) - log10p) < 0.05 + 0.01 * -log10p, line
            else:
                assert p == 0.0, line
            found[m["name"]] = p
    return found


def check_sampling_bias(text):
    n = {int(s.replace(",", "")) for s in re.findall(r"n = ([\d,]+) points per sampler", text)}
    assert len(n) == 1, "01 must state the one n that every sampler gets"
    p = parse_p_values(text)
    assert set(p) == {*NAIVE, "isojax.sample"}, p
    for name in NAIVE:
        assert p[name] < 1e-6, f"{name} is not rejected: p = {p[name]}"
    assert p["isojax.sample"] > 1e-3, f"isojax.sample is rejected: p = {p['isojax.sample']}"


def test_p_value_parser_rejects_what_it_should():
    """A negative control for check_sampling_bias: a naive sampler that passes fails it."""
    table = (
        "n = 1,000 points per sampler\n"
        "marching-cubes vertices      chi2 =    28297.3  df = 11  p = 1e-6128\n"
        "one-face projection          chi2 =      114.8  df = 11  p = 1.97e-19\n"
        "area-weighted MC triangles   chi2 =        {tri}  df = 11  p = {p_tri}\n"
        "isojax.sample                chi2 =        {iso}  df = 11  p = {p_iso}\n"
    )
    check_sampling_bias(table.format(tri="114.8", p_tri="1.97e-19", iso="4.5", p_iso="0.953"))
    with pytest.raises(AssertionError, match="not rejected"):
        check_sampling_bias(table.format(tri="4.5", p_tri="0.953", iso="4.5", p_iso="0.953"))
    with pytest.raises(AssertionError, match="isojax.sample is rejected"):
        check_sampling_bias(
            table.format(tri="114.8", p_tri="1.97e-19", iso="114.8", p_iso="1.97e-19")
        )
    with pytest.raises(AssertionError):  # a printed p that its chi2 does not give
        check_sampling_bias(table.format(tri="4.5", p_tri="1e-9", iso="4.5", p_iso="0.953"))


def test_figure_count_catches_a_figure_never_shown(tmp_path):
    """Negative control for the image count: a figure built and not shown is counted, and a
    plain matplotlib Figure (no pyplot, no isojax.plot) shows no image."""
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_code_cell("from isojax import plot\nhidden = plot.figure()"),
        nbformat.v4.new_code_cell("plot.figure((2, 2)).add_subplot().plot([0, 1])\nplot.figure()"),
        nbformat.v4.new_code_cell("from matplotlib.figure import Figure\nFigure()"),
    ]
    path = tmp_path / "probe.ipynb"
    nbformat.write(nb, path)
    cells, report = execute(path)
    made = int(re.search(r"FIGURES MADE (\d+)", report).group(1))
    shown = ["image/png" in o.get("data", {}) for o in outputs(cells)]
    assert made == 4
    assert shown == [True, False]  # the isojax figure shown; the plain one only as text
