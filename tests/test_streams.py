"""The random-stream registry: unique ids, no literal stream numbers or salts in the code,
independent streams, and the one intended sharing (integrate and its gradient)."""

import ast
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import isojax
from isojax import _streams as S
from isojax.gradients import _interior_lanes, make_config

PKG = Path(isojax.__file__).parent


def test_registry_unique_and_fits_the_seed_words():
    for enum in (S.Stream, S.Salt, S.Mix):
        values = [int(m) for m in enum]
        assert len(values) == len(set(values))
    assert 2 * max(S.Stream) + 1 < S.N_SEEDS
    # a stream number outside the registry is refused, not silently a new stream
    with pytest.raises(ValueError):
        S.stream(S.seeds_from_key(jax.random.key(0)), 13, jnp.uint32(0), jnp.uint32(0))


def _literal_uses(source: str):
    """(call, literal) for every stream/fold_in/derive call given a number literal as its
    stream or salt argument."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
        pos = {"stream": 1, "fold_in": 1, "derive": 1, "numpy_rng": 1}.get(name)
        if pos is None or len(node.args) <= pos:
            continue
        arg = node.args[pos]
        if isinstance(arg, ast.Constant) and isinstance(arg.value, int):
            out.append((name, arg.value))
    return out


def test_no_literal_streams_or_salts():
    found = {}
    for p in PKG.glob("*.py"):
        uses = _literal_uses(p.read_text())
        if uses:
            found[p.name] = uses
    assert not found, f"use isojax._streams names instead of numbers: {found}"


def test_literal_detector_sees_a_literal():
    # negative control: the scanner flags the kind of line the registry replaced
    src = "seeds = K.seeds_from_key(jax.random.fold_in(key, 0x6A7D))\nx = stream(seeds, 8, lo, hi)"
    assert sorted(_literal_uses(src)) == [("fold_in", 0x6A7D), ("stream", 8)]


def test_no_hex_salt_constants_outside_the_registry():
    # salts and mixes are written once, in _streams.py
    pattern = re.compile(r"0x[0-9A-Fa-f]{3,}")
    allowed = {"_streams.py"}
    hits = {}
    for p in PKG.glob("*.py"):
        if p.name in allowed:
            continue
        consts = {c for c in pattern.findall(p.read_text()) if c.lower() not in ("0xffffffff",)}
        if consts:
            hits[p.name] = consts
    assert not hits, hits


def test_streams_are_uncorrelated():
    # every pair of registered streams at the same counters: correlation ~ N(0, 1/n)
    seeds = S.seeds_from_key(jax.random.key(11))
    n = 1 << 16
    lo = jnp.arange(n, dtype=jnp.uint32)
    u = {k: np.asarray(S.unit(S.stream(seeds, k, lo, jnp.uint32(5)))) for k in S.Stream}
    worst = 0.0
    for a in S.Stream:
        for b in S.Stream:
            if a < b:
                worst = max(worst, abs(np.corrcoef(u[a], u[b])[0, 1]))
    assert worst < 5.5 / np.sqrt(n)  # 5.5 sigma over 55 pairs
    # negative control: one stream against itself is perfectly correlated
    assert np.corrcoef(u[S.Stream.XI], u[S.Stream.XI])[0, 1] > 0.999


def test_integrate_and_gradient_share_their_interior_points():
    # the one intended sharing: the gradient's interior proposals are integrate's own
    seeds = S.seeds_from_key(jax.random.key(2))
    z8 = jnp.array([-1.0, 1.0, -0.5, 0.7, -0.2, 0.9, -0.8, 0.4])
    cfg = make_config(1, 600, batches=1)
    u, v, *_ = _interior_lanes(
        z8, jnp.zeros(3), jnp.ones(3), seeds, jnp.uint32(7), cfg._replace(per_region=100)
    )
    rid = (jnp.uint32(7) * 3 + jnp.arange(3, dtype=jnp.uint32))[:, None]
    xi, eta = S.interior_uniforms(seeds, rid, jnp.arange(100, dtype=jnp.uint32)[None, :])
    # u = u0 + (u1 - u0) xi per chart: u is an affine image of the same xi
    for a in range(3):
        if float(jnp.ptp(u[a])) > 0:
            assert abs(np.corrcoef(np.asarray(u[a]), np.asarray(xi[a]))[0, 1]) > 0.9999
        if float(jnp.ptp(v[a])) > 0:
            assert abs(np.corrcoef(np.asarray(v[a]), np.asarray(eta[a]))[0, 1]) > 0.9999


def test_derive_orders_salt_before_indices():
    key = jax.random.key(0)
    a = S.derive(key, S.Salt.CHUNK_PILOT, 3)
    b = jax.random.fold_in(jax.random.fold_in(key, int(S.Salt.CHUNK_PILOT)), 3)
    assert np.array_equal(jax.random.key_data(a), jax.random.key_data(b))
    # an index equal to another salt does not reproduce that salt's key
    c = S.derive(key, S.Salt.CHUNK_INTEGRATE, int(S.Salt.CHUNK_PILOT))
    assert not np.array_equal(jax.random.key_data(c), jax.random.key_data(a))
