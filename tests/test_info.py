"""``isojax info VOLUME`` (issue 16): geometry, values, suggested levels and radii."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import nibabel as nib
import nrrd
import numpy as np
import pytest
from skimage.filters import threshold_otsu

import isojax
from isojax import cli

DATA = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data").resolve()
FILES = sorted(p for p in DATA.glob("*") if p.is_file() and p.suffix in isojax.io.SUPPORTED_FORMATS)


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _field(out, name):
    return re.search(rf"^{name}\s+(.*)$", out, re.M).group(1)


@pytest.mark.skipif(not FILES, reason=f"no shared CT data in {DATA}")
@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_info_on_the_shared_data(capsys, path):
    code, out, err = run(capsys, "info", path)
    assert code == 0, err
    header = nrrd.read_header(str(path))
    shape = " x ".join(str(n) for n in header["sizes"])
    assert _field(out, "shape").startswith(shape)
    spacing = np.linalg.norm(np.asarray(header["space directions"], float), axis=1)
    got = [float(x) for x in re.search(r"\((.*?)\)", _field(out, "spacing")).group(1).split(",")]
    np.testing.assert_allclose(got, spacing, rtol=1e-5)
    lo, hi = (float(x) for x in re.search(r"\[(\S+), (\S+)\]", _field(out, "values")).groups())
    levels = [float(x) for x in re.findall(r"--level (\S+)", out)]
    assert len(levels) >= 1 and all(lo < c < hi for c in levels)
    assert len(re.findall(r"^\s+\S+ \.\.\s+\S+ \| #*\s+\d+\.\d%$", out, re.M)) == 24  # histogram
    counts = [int(n.replace(",", "")) for n in re.findall(r"about\s+([\d,]+) samples", out)]
    assert len(counts) == 5 and counts[:4] == sorted(counts[:4], reverse=True)


def test_info_levels_and_counts_are_right(tmp_path, capsys):
    """Otsu's level is scikit-image's, and the counts match real Poisson-disk runs."""
    g = np.linspace(-1, 1, 30)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    values = np.where(x**2 / 0.5 + y**2 / 0.3 + z**2 / 0.4 < 1, 1200.0, 40.0)
    values = (values + np.random.default_rng(0).normal(0, 30, values.shape)).astype(np.float32)
    affine = np.diag([-1.5, -1.5, 2.0, 1.0])  # flips: the common NIfTI affine
    affine[:3, 3] = (80, 90, -30)
    nib.save(nib.Nifti1Image(values, affine), tmp_path / "v.nii.gz")
    code, out, err = run(capsys, "info", tmp_path / "v.nii.gz")
    assert code == 0, err
    assert _field(out, "direction") == "flips of axes x, y"
    rows = re.findall(r"^\s+\[+([^\]]*)\]", out, re.M)[:4]
    np.testing.assert_allclose([[float(v) for v in r.split()] for r in rows], affine)
    otsu = float(re.search(r"--level (\S+)\s+Otsu", out).group(1))
    assert otsu == pytest.approx(threshold_otsu(values.astype(np.float64)), rel=1e-6)
    assert "the solid is above it" in out  # bright object on dark background
    # the estimated counts against maximal samplings at two of the listed radii
    surf = isojax.isosurface(isojax.load(tmp_path / "v.nii.gz"), otsu)
    for r, n in re.findall(r"-r (0\.01|0\.02)\s+= .*?about\s+([\d,]+) samples", out):
        pd, _ = isojax.poisson_disk(jax.random.key(1), surf, radius=float(r))
        assert 0.85 < len(pd) / int(n.replace(",", "")) < 1.15


def test_info_edge_cases(tmp_path, capsys):
    np.save(tmp_path / "c.npy", np.full((4, 4, 4), 7.0))
    code, out, _ = run(capsys, "info", tmp_path / "c.npy")
    assert code == 0 and "the volume is constant" in out
    code, out, _ = run(capsys, "info", "sphere", "--level", 99)
    assert code == 0 and "the level 99 is outside" in out
    code, out, _ = run(capsys, "info", "sphere")  # an example: its own level
    assert code == 0 and "at --level 0 " in out
    code, _, err = run(capsys, "info", tmp_path / "missing.nrrd")
    assert code == 2 and "no such file" in err
