"""Tests of the command-line interface (``isojax.cli.main``, in process)."""

from __future__ import annotations

import inspect
import math
import re
import subprocess
import sys

import numpy as np
import pytest

import isojax
from isojax import cli

RADIUS = inspect.signature(isojax.examples.sphere).parameters["radius"].default
N = 2000


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def read_ply_props(path):
    with open(path, "rb") as f:
        lines = []
        while True:
            line = f.readline().decode("ascii").strip()
            lines.append(line)
            if line == "end_header":
                break
        assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
        n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
        props = [ln.split()[2] for ln in lines if ln.startswith("property float")]
        rec = np.fromfile(f, dtype=[(p, "<f4") for p in props])
    assert rec.shape == (n,)
    return rec


def read_ply(path):
    rec = read_ply_props(path)
    assert rec.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    nrm = np.stack([rec["nx"], rec["ny"], rec["nz"]], axis=1)
    return pts, nrm


def check_sphere(pts, nrm, n=N):
    assert pts.shape == (n, 3) and nrm.shape == (n, 3)
    assert pts.dtype == np.float32 and nrm.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), RADIUS, atol=0.02)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-4)
    # outward normals of a signed distance (negative inside)
    assert np.all(np.sum(pts * nrm, axis=1) > 0)


def test_sample_npz(tmp_path, capsys):
    out = tmp_path / "out.npz"
    code, stdout, err = run(capsys, "sample", "sphere", "-n", N, "-o", out)
    assert code == 0, err
    with np.load(out) as f:
        check_sphere(f["points"], f["normals"])
        assert float(f["level"]) == 0.0
    assert stdout.count("\n") == 1
    assert f"{N} points" in stdout and "proposals" in stdout and "points/s" in stdout
    assert re.search(r"acceptance \d+(\.\d)?%", stdout)


def test_sample_ply_and_xyz(tmp_path, capsys):
    ply, xyz = tmp_path / "out.ply", tmp_path / "out.xyz"
    assert run(capsys, "sample", "sphere", "-n", N, "--seed", 3, "-o", ply)[0] == 0
    assert run(capsys, "sample", "sphere", "-n", N, "--seed", 3, "-o", xyz)[0] == 0
    p1, n1 = read_ply(ply)
    check_sphere(p1, n1)
    data = np.loadtxt(xyz)
    assert data.shape == (N, 6)
    p2, n2 = data[:, :3].astype(np.float32), data[:, 3:].astype(np.float32)
    check_sphere(p2, n2)
    # same seed, same points (xyz keeps 7 significant digits)
    np.testing.assert_allclose(p2, p1, atol=1e-6)


def test_sample_options_and_density(tmp_path, capsys):
    out = tmp_path / "d.npz"
    argv = ["sample", "sphere", "-n", N, "--density", "0.5+0.5*z/0.4", "-o", out]
    code, _, err = run(capsys, *argv)
    assert code == 0, err
    with np.load(out) as f:
        pts = f["points"]
    assert pts.shape == (N, 3)
    # density 0.5 (1 + z/r) on the sphere: E[z] = r/3 ≈ 0.133
    assert pts[:, 2].mean() > 0.05


def test_sample_stratified(tmp_path, capsys):
    out = tmp_path / "s.npz"
    code, stdout, err = run(capsys, "sample", "sphere", "-n", N, "--mode", "stratified", "-o", out)
    assert code == 0, err
    with np.load(out) as f:
        m = f["points"].shape[0]
        check_sphere(f["points"], f["normals"], n=m)
    assert 0 < m <= N and stdout.startswith(f"{m} points")


def test_area_sphere(tmp_path, capsys):
    code, out, err = run(capsys, "area", "sphere", "-n", 200_000)
    assert code == 0, err
    m = re.search(r"area = (\S+) ± (\S+) \(world units\^2\)", out)
    assert m, out
    exact = 4 * math.pi * RADIUS**2
    assert abs(float(m.group(1)) - exact) < 0.02 * exact
    assert 0 < float(m.group(2)) < 0.01 * exact
    assert re.search(r"boundary cells: \d+", out)
    assert "normalised" in out

    # the same volume from a file without spacing: --level is required, --spacing applies
    vol = isojax.examples.sphere()
    path = tmp_path / "vol.npy"
    np.save(path, vol.values)
    code, _, err = run(capsys, "area", path, "-n", 200_000)
    assert code == 2 and "--level" in err and "Traceback" not in err
    h = float(vol.spacing[0])
    code, out2, err = run(capsys, "area", path, "--level", 0, "--spacing", h, h, h, "-n", 200_000)
    assert code == 0, err
    assert out2.splitlines()[:2] == out.splitlines()[:2]


def test_poisson_disk(tmp_path, capsys):
    from scipy.spatial import cKDTree

    out = tmp_path / "pd.npz"
    code, stdout, err = run(capsys, "poisson-disk", "sphere", "-r", 0.08, "-o", out, "-q")
    assert code == 0, err
    assert "maximal" in stdout and "points/s" in stdout and "conflicts" in stdout
    with np.load(out) as f:
        pts, radii = f["points"], f["radii"]
        assert float(f["radius"]) == 0.08
    assert not cKDTree(pts).query_pairs(0.08)  # the sphere example's scale is 1
    np.testing.assert_allclose(radii, 0.08)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), RADIUS, atol=0.02)
    ply = tmp_path / "pd.ply"
    code, _, err = run(capsys, "poisson-disk", "sphere", "--count", 60, "-o", ply, "-q")
    assert code == 0, err
    rec = read_ply_props(ply)
    assert rec.dtype.names == ("x", "y", "z", "radius")
    assert abs(rec.shape[0] - 60) <= 1
    xyz = tmp_path / "pd.xyz"
    code, _, err = run(
        capsys, "poisson-disk", "torus", "-r", 0.05, "--adaptive", "--lam", 3, "-o", xyz, "-q"
    )
    assert code == 0, err
    rad = np.loadtxt(xyz)[:, 3]
    assert rad.min() >= 0.05 - 1e-6 and rad.max() <= 0.15 + 1e-6


@pytest.mark.parametrize(
    "args, message",
    [
        (["-r", "-1"], "radius must be a positive"),
        (["-r", "0.1", "--adaptive", "--lam", "0.5"], "lam must be"),
        (["--count", "10", "--adaptive"], "--adaptive needs a base radius"),
        (["-r", "1e-7"], "choose a larger radius"),
    ],
)
def test_poisson_disk_errors(tmp_path, capsys, args, message):
    code, _, err = run(capsys, "poisson-disk", "sphere", *args, "-o", tmp_path / "x.npz", "-q")
    assert code == 2
    assert message in err and "isojax: error:" in err


def test_mesh_and_quality(tmp_path, capsys):
    import trimesh

    out = tmp_path / "sphere.ply"
    code, stdout, err = run(capsys, "mesh", "sphere", "-r", 0.06, "-o", out, "-q")
    assert code == 0, err
    assert "Euler characteristic 2" in stdout and "inside below" in stdout
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight and mesh.volume > 0  # outward normals
    ang = np.degrees(mesh.face_angles)
    assert ang.min() >= 30 - 1e-4 and ang.max() <= 120 + 1e-4
    code, stdout, err = run(capsys, "quality", out, "--reference", "sphere", "--refine", 2)
    assert code == 0, err
    assert "Hausdorff" in stdout and "Euler characteristic 2" in stdout
    code, stdout, err = run(capsys, "quality", out, "--json")
    q = __import__("json").loads(stdout)
    assert q["euler"] == 2 and q["pct_angle_below_30"] == 0 and math.isnan(q["hausdorff"])
    # a surface cut by the box: boundary edges on the box, unless --close
    vol = isojax.examples.sphere(24, radius=0.6)
    np.save(tmp_path / "cut.npy", np.asarray(vol.values))
    for flags, closed in (([], False), (["--close"], True)):
        obj = tmp_path / "cut.obj"
        code, stdout, err = run(
            capsys, "mesh", tmp_path / "cut.npy", "--level", 0, "-r", 0.08, *flags, "-o", obj, "-q"
        )
        assert code == 0, err
        assert ("cut by the volume's box" in stdout) != closed
        assert trimesh.load(obj, process=False).is_watertight == closed
    code, stdout, err = run(
        capsys,
        "mesh",
        "torus",
        "-r",
        0.03,
        "--adaptive",
        "--lam",
        2,
        "-o",
        tmp_path / "t.stl",
        "-q",
    )
    assert code == 0 and "Euler characteristic 0" in stdout, err


def test_mesh_repair_default_and_no_repair(tmp_path, capsys):
    """A random field whose plain mesh has a non-manifold edge: `isojax mesh` writes a
    closed 2-manifold by default (marching cubes contracted onto the samples, certified),
    --no-exact the repaired one and says what the repair did; --no-repair writes the
    paper's plain mesh and says it is not a manifold."""
    import trimesh
    from test_refine import random_field

    vol = random_field(32, seed=3)
    np.save(tmp_path / "rf.npy", np.asarray(vol.values))
    seen = {}
    for flags in ([], ["--no-exact"], ["--no-repair"]):
        out = tmp_path / f"rf{len(seen)}.ply"
        code, stdout, err = run(
            capsys, "mesh", tmp_path / "rf.npy", "--level", 0, "-r", 0.03, *flags, "-o", out
        )
        assert code == 0, err
        seen[tuple(flags)] = stdout
        mesh = trimesh.load(out, process=False)
        e = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        mult = np.unique(e, axis=0, return_counts=True)[1]
        assert np.all(mult == 2) == (flags != ["--no-repair"])
    assert "contracted onto the samples" in seen[()] and "; certified" in seen[()]
    assert "repaired to a closed 2-manifold" in seen[("--no-exact",)]
    assert "non-manifold edges 0" in seen[()] and "non-manifold edges 0" in seen[("--no-exact",)]
    assert "not a closed manifold" in seen[("--no-repair",)]


def test_mesh_and_quality_errors(tmp_path, capsys):
    code, _, err = run(capsys, "mesh", "sphere", "-r", 0.1, "-o", tmp_path / "m.xyz")
    assert code == 2 and "mesh format" in err
    code, _, err = run(capsys, "mesh", "sphere", "-r", -0.1, "-o", tmp_path / "m.ply", "-q")
    assert code == 2 and "radius" in err
    bad = tmp_path / "notamesh.obj"
    bad.write_text("this is not a mesh\n")
    code, _, err = run(capsys, "quality", bad)
    assert code == 2 and "isojax: error:" in err and "mesh" in err and "Traceback" not in err
    code, _, err = run(capsys, "quality", tmp_path / "missing.ply")
    assert code == 2 and "no such mesh file" in err
    code, _, err = run(capsys, "quality", bad, "--level", 1)
    assert code == 2 and "--reference" in err


def test_chunked_volume_is_refused_clearly(tmp_path, capsys):
    scale = pytest.importorskip("isojax.scale")
    pytest.importorskip("zarr")
    store = tmp_path / "v.zarr"
    scale.save_zarr(store, isojax.examples.sphere(16), chunks=8)
    code, _, err = run(capsys, "area", store, "--level", 0)
    assert code == 2 and "chunked (zarr) volume" in err and "Traceback" not in err


def test_examples(capsys):
    code, out, _ = run(capsys, "examples")
    assert code == 0
    names = [ln.split()[0] for ln in out.splitlines()]
    assert "sphere" in names and "torus" in names
    assert "level 1.5" in out  # the plane example's default


def test_missing_file(tmp_path, capsys):
    code, _, err = run(
        capsys, "sample", tmp_path / "nope.nrrd", "--level", 1, "-n", 10, "-o", tmp_path / "o.npz"
    )
    assert code == 2
    assert err.startswith("isojax: error:") and "no such file" in err
    assert "Traceback" not in err
    code, _, err = run(capsys, "area", "no_such_example")
    assert code == 2 and "isojax: error:" in err


def test_empty_surface(tmp_path, capsys):
    out = tmp_path / "o.npz"
    for argv in (
        ["sample", "sphere", "--level", 100, "-n", 10, "-o", out],
        ["area", "sphere", "--level", 100],
    ):
        code, _, err = run(capsys, *argv)
        assert code == 2
        assert err.startswith("isojax: error:") and "no boundary cells" in err
    assert not out.exists()


def test_bad_arguments(tmp_path, capsys):
    code, _, err = run(capsys, "sample", "sphere", "-n", 10, "-o", tmp_path / "out.txt")
    assert code == 2 and "output format" in err and ".txt" in err
    code, _, err = run(capsys, "sample", "sphere", "-n", 0, "-o", tmp_path / "out.npz")
    assert code == 2 and "positive" in err
    code, _, err = run(capsys, "area", "sphere", "-n", -5)
    assert code == 2 and "positive" in err
    code, _, err = run(capsys, "area", "sphere", "-n", "2.5")
    assert code == 2 and "integer" in err
    code, _, err = run(capsys, "sample", "sphere", "-n", 10)  # no -o: argparse's error
    assert code == 2 and "isojax" in err and "-o" in err
    code, _, err = run(
        capsys, "sample", "sphere", "-n", 10, "--mode", "lhs", "-o", tmp_path / "o.npz"
    )
    assert code == 2
    assert not (tmp_path / "out.npz").exists() and not (tmp_path / "o.npz").exists()


@pytest.mark.parametrize(
    ("expr", "message"),
    [
        ("0.5 +* z", "invalid expression"),
        ("sin(z)", "cannot be evaluated"),
        ("__import__('os')", "cannot be evaluated"),
        ("jnp.stack([x, y])", "one number per point"),
    ],
)
def test_bad_density(tmp_path, capsys, expr, message):
    code, _, err = run(
        capsys, "sample", "sphere", "-n", 100, "--density", expr, "-o", tmp_path / "o.npz"
    )
    assert code == 2
    assert err.startswith("isojax: error:") and message in err
    assert "Traceback" not in err


def test_help(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "sample" in out and "area" in out


def test_python_dash_m():
    proc = subprocess.run(
        [sys.executable, "-m", "isojax", "examples"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "sphere" in proc.stdout and "torus" in proc.stdout


# --------------------------------------------------------------------------- outputs are atomic


def _strays(folder):
    from isojax._atomic import TEMP_MARK

    return sorted(p.name for p in folder.iterdir() if TEMP_MARK in p.name)


@pytest.mark.parametrize(
    "argv",
    [
        ["sample", "sphere", "--level", 100, "-n", 10],
        ["poisson-disk", "sphere", "--level", -100, "-r", 0.1],
        ["mesh", "sphere", "--level", 100, "-r", 0.1],
    ],
)
def test_failed_run_leaves_existing_output_unchanged(tmp_path, capsys, argv):
    out = tmp_path / "out.ply"
    old = b"ply\nan earlier, complete result that must survive\n" + bytes(range(256))
    out.write_bytes(old)
    code, _, err = run(capsys, *argv, "-o", out, "-q")
    assert code == 2 and "no boundary cells" in err
    assert out.read_bytes() == old and _strays(tmp_path) == []


def test_error_while_writing_leaves_existing_output_unchanged(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out.xyz"
    out.write_text("old\n")

    def broken_savetxt(f, *a, **k):
        f.write(b"1 2 3 partial")
        raise OSError("No space left on device")

    monkeypatch.setattr(np, "savetxt", broken_savetxt)
    code, _, err = run(capsys, "sample", "sphere", "-n", 100, "-o", out)
    assert code == 2 and "No space left" in err
    assert out.read_text() == "old\n" and _strays(tmp_path) == []
    monkeypatch.undo()
    assert run(capsys, "sample", "sphere", "-n", 100, "-o", out)[0] == 0
    assert np.loadtxt(out).shape == (100, 6) and _strays(tmp_path) == []


def test_quality_json_output(tmp_path, capsys):
    mesh = tmp_path / "m.ply"
    assert run(capsys, "mesh", "sphere", "-r", 0.1, "-o", mesh, "-q")[0] == 0
    out = tmp_path / "q.json"
    code, _, err = run(capsys, "quality", mesh, "-o", out)
    assert code == 0, err
    assert __import__("json").loads(out.read_text())["euler"] == 2
    code, _, err = run(capsys, "quality", mesh, "-o", tmp_path / "q.txt")
    assert code == 2 and "statistics format" in err


def test_killed_write_leaves_no_partial_output(tmp_path):
    """SIGKILL at several moments of a long write: no output or a complete one, never partial."""
    import os
    import signal
    import time

    from isojax._atomic import TEMP_MARK

    n = 200_000
    out = tmp_path / "big.xyz"
    env = dict(os.environ, ISOJAX_CACHE_DIR=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "isojax", "sample", "sphere", "-n", str(n), "-q", "-o", str(out)]

    def temp_size():
        for p in tmp_path.iterdir():
            if p.name.startswith(".big.xyz" + TEMP_MARK):
                try:
                    return p.stat().st_size
                except FileNotFoundError:
                    return None
        return None

    def complete(path):
        data = np.loadtxt(path)
        return data.shape == (n, 6)

    def kill_when(ready, old):
        """Start a run, SIGKILL it once ``ready()`` holds; return the temp size at the kill."""
        if old is None:
            out.unlink(missing_ok=True)
        else:
            out.write_bytes(old)
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t0, at_kill = time.monotonic(), None
        try:
            while proc.poll() is None and time.monotonic() - t0 < 240:
                size = temp_size()
                if ready(time.monotonic() - t0, size):
                    at_kill = size
                    proc.send_signal(signal.SIGKILL)
                    break
                time.sleep(0.002)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=60)
            proc.stderr.close()
        # the name holds the previous file, or nothing, or a complete result
        if out.exists():
            assert out.read_bytes() == old or complete(out), "a partial output under the name"
        else:
            assert old is None
        for p in tmp_path.iterdir():  # SIGKILL may leave the hidden temporary file, nothing else
            assert p.name in ("cache", "big.xyz") or TEMP_MARK in p.name, p.name
            if TEMP_MARK in p.name:
                p.unlink()
        return at_kill

    old = b"an earlier complete result\n"
    kill_when(lambda t, size: t > 1.0, None)  # while starting up
    first = kill_when(lambda t, size: size is not None, None)  # as the temp file appears
    mid = kill_when(lambda t, size: size is not None and size > 0, old)  # writing
    late = kill_when(lambda t, size: size is not None and size > 4_000_000, old)  # well into it
    # the kills landed during the write (a non-atomic writer would have left these
    # partial files under the output's name)
    assert [first, mid, late].count(None) <= 1, (first, mid, late)
    assert late is None or late < 40 * n  # an xyz line is ~ 60 bytes: the write was unfinished
    # and an uninterrupted run gives the complete file, with no temporary left
    proc = subprocess.run(cmd, env=env, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert complete(out) and _strays(tmp_path) == []
