"""Element geometry: volumes, areas, perimeters, centroids, normals, ordering (jnp, device side;
the volumes also take host numpy arrays, for readers and converters).

All functions take element-gathered positions, work on any leading batch shape, are jit/vmap
friendly and return finite values for degenerate or inverted elements. Padded vertex slots of an
element repeat one of its real vertices (see `maven_jax.scene`), which keeps the formulas exact:
a triangle stored in a width-4 facet row repeats vertex 0 in slot 3, so the quad formulas below
reduce to the triangle ones; a tet stored in a width-8 cell row uses the tet branch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from maven_jax.mesh import HEX_FACES, TET_FACES

_TINY = 1e-30
_G = 0.5 / np.sqrt(3.0)
# 2x2x2 Gauss points on [0,1]^3; det J of a trilinear map is of degree <= 2 per axis, so this
# rule integrates the hex volume exactly.
_GAUSS = np.array(
    [[0.5 + a, 0.5 + b, 0.5 + c] for a in (-_G, _G) for b in (-_G, _G) for c in (-_G, _G)]
)
_HEX_REF = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float
)


def safe_norm(v: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm whose gradient is finite at zero."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    return jnp.where(sq > _TINY, jnp.sqrt(jnp.maximum(sq, _TINY)), 0.0)


def _namespace(x):
    """(x, numpy) for a host array, cast to the dtype jax would compute it in (float32 unless x64
    is on) so that host and device volumes agree; (x, jnp) for a jax array or tracer."""
    if isinstance(x, np.ndarray):
        return x.astype(jax.dtypes.canonicalize_dtype(x.dtype), copy=False), np
    return x, jnp


def cross(a: jnp.ndarray, b: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """Cross product of the size-3 `axis`, written out (cheaper than jnp.cross on CPU for small
    trailing dims); `axis=0` for component-first arrays ([3, ...], see `maven_jax.contact`)."""
    if isinstance(a, np.ndarray):
        return np.cross(a, b, axis=axis)
    a0, a1, a2 = (jax.lax.index_in_dim(a, i, axis, keepdims=False) for i in range(3))
    b0, b1, b2 = (jax.lax.index_in_dim(b, i, axis, keepdims=False) for i in range(3))
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=axis)


def det3(a: jnp.ndarray, b: jnp.ndarray, c: jnp.ndarray) -> jnp.ndarray:
    """Determinant of the 3x3 matrix with columns a, b, c (= a . (b x c))."""
    return (a * cross(b, c)).sum(axis=-1)


def tet_volume(x: jnp.ndarray) -> jnp.ndarray:
    """Signed volume of tets, x [...,4,3]; positive for VTK order. A host array is computed with
    numpy (`_namespace`), so that readers and converters check volumes without compiling."""
    x, _ = _namespace(x)
    return (
        det3(x[..., 1, :] - x[..., 0, :], x[..., 2, :] - x[..., 0, :], x[..., 3, :] - x[..., 0, :])
        / 6.0
    )


def _hex_shape_gradients() -> np.ndarray:
    """d N_a / d xi at the Gauss points, [8 gauss, 8 nodes, 3]."""
    grads = np.zeros((8, 8, 3))
    for g, (u, v, w) in enumerate(_GAUSS):
        for a, (p, q, r) in enumerate(_HEX_REF):
            fu, fv, fw = (u if p else 1 - u), (v if q else 1 - v), (w if r else 1 - w)
            du, dv, dw = (1 if p else -1), (1 if q else -1), (1 if r else -1)
            grads[g, a] = [du * fv * fw, fu * dv * fw, fu * fv * dw]
    return grads


_HEX_DN = _hex_shape_gradients()


def hex_volume(x: jnp.ndarray) -> jnp.ndarray:
    """Signed volume of trilinear hexes, x [...,8,3] in VTK order; exact (2x2x2 Gauss of det J).
    A host array is computed with numpy (`_namespace`)."""
    x, xp = _namespace(x)
    jac = xp.einsum("gak,...ai->...gik", _HEX_DN.astype(x.dtype), x)  # [...,8,3(i),3(k)]
    det = det3(jac[..., :, 0], jac[..., :, 1], jac[..., :, 2])
    return det.sum(axis=-1) / 8.0


def facet_vector_area(x: jnp.ndarray) -> jnp.ndarray:
    """Area vector of facets, x [...,4,3]: half the cross product of the diagonals.

    Exact for triangles (slot 3 repeats vertex 0) and planar quads; for a warped quad it is the
    area of its projection on the mean plane.
    """
    return 0.5 * cross(x[..., 2, :] - x[..., 0, :], x[..., 3, :] - x[..., 1, :])


def facet_area(x: jnp.ndarray) -> jnp.ndarray:
    """Area of facets, x [...,4,3]."""
    return safe_norm(facet_vector_area(x))


def facet_normal(x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Unit normal and validity of facets, x [...,4,3]; a zero-area facet gets (0,0,0), False."""
    a = facet_vector_area(x)
    n = safe_norm(a, keepdims=True)
    valid = n[..., 0] > 1e-12 * jnp.maximum(1.0, facet_perimeter(x) ** 2)
    return jnp.where(valid[..., None], a / jnp.maximum(n, _TINY), 0.0), valid


def facet_perimeter(x: jnp.ndarray) -> jnp.ndarray:
    """Perimeter of facets, x [...,4,3] (a triangle's repeated slot adds a zero-length edge)."""
    return jnp.sum(safe_norm(jnp.roll(x, -1, axis=-2) - x), axis=-1)


def masked_centroid(x: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Mean of the real vertices, x [...,K,3], mask [...,K]."""
    m = mask.astype(x.dtype)[..., None]
    return jnp.sum(x * m, axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1.0)


def centroid_vectors(x: jnp.ndarray, mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Centroid [...,3] and centroid->vertex vectors [...,K,3] (zero on padded slots)."""
    c = masked_centroid(x, mask)
    return c, jnp.where(mask[..., None], x - c[..., None, :], 0.0)


def green_strain(vec: jnp.ndarray, rest: jnp.ndarray, mask: jnp.ndarray,
                 normal: jnp.ndarray | None = None,
                 rest_normal: jnp.ndarray | None = None) -> jnp.ndarray:
    """[...,6] Green-Lagrange strain E = (F^T F - I) / 2 (xx, yy, zz, xy, yz, xz, in the rest
    frame) of the least-squares affine map F from an element's rest centroid->vertex vectors
    rest [...,K,3] to its current ones vec (exact for a tet, the best fit for a hex; 0 on padded
    slots, mask [...,K]). A facet's vectors span a plane only: with its unit normals given
    (current and rest), F also maps the rest normal to the current one, so E is the in-plane
    strain and 0 along the normal. Zero for a rigid motion; finite for degenerate elements."""
    m = mask.astype(vec.dtype)[..., None]
    a = jnp.einsum("...ki,...kj->...ij", vec * m, rest)
    b = jnp.einsum("...ki,...kj->...ij", rest * m, rest)
    scale = jnp.trace(b, axis1=-2, axis2=-1)[..., None, None]
    if normal is not None:
        s = 0.5 * scale
        a = a + s * normal[..., :, None] * rest_normal[..., None, :]
        b = b + s * rest_normal[..., :, None] * rest_normal[..., None, :]
    eye = jnp.eye(3, dtype=vec.dtype)
    b = b + 1e-6 * jnp.maximum(scale, _TINY) * eye  # a sliver stays invertible
    f = jnp.swapaxes(jnp.linalg.solve(b, jnp.swapaxes(a, -1, -2)), -1, -2)  # a b^-1
    e = 0.5 * (jnp.einsum("...ki,...kj->...ij", f, f) - eye)
    out = jnp.stack([e[..., 0, 0], e[..., 1, 1], e[..., 2, 2], e[..., 0, 1], e[..., 1, 2],
                     e[..., 0, 2]], -1)
    return jnp.where(jnp.any(mask, -1)[..., None], out, 0.0)


# A fixed direction with no rational relation between its components: `canonical_order` sorts
# an element's vertices by their projection on it, so two vertices tie only when they coincide.
_TIE_DIRECTION = np.array([1.0, 0.6180339887, 0.4142135624]) / np.sqrt(1 + 0.6180339887**2
                                                                          + 0.4142135624**2)


def canonical_order(vectors: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Permutation [...,K] ordering an element's real slots by the projection of their
    centroid->vertex vectors [...,K,3] on a fixed generic direction, padded (or non-finite)
    slots last, ties by index.

    The order is a function of the element's shape alone (not of the file's vertex order within
    it), and float rounding (a translated or noisy copy) reorders two vertices only when their
    projections are within rounding of each other. The paper sorts by distance to the
    centroid, but on the coarse structured meshes of mbd every vertex of a hex is equidistant,
    and distances compared in bins flipped at bin edges under rounding (2 of 55 facets of a
    unit-size scene shifted by 1e3). Ranks come from all K x K comparisons instead of a sort: K
    is 4 or 8, and this is elementwise work XLA fuses, where a sort of short rows is a slow
    serial loop on CPU.
    """
    d = jnp.sum(vectors * vectors, axis=-1)
    ok = mask & jnp.isfinite(d)
    p = jnp.where(ok, jnp.sum(vectors * jnp.asarray(_TIE_DIRECTION, vectors.dtype), -1), jnp.inf)
    i = jnp.arange(d.shape[-1])
    pi, pj = p[..., :, None], p[..., None, :]
    before = (pj < pi) | ((pj == pi) & (i < i[:, None]))  # [...,i,j]: slot j sorts before i
    rank = jnp.sum(before, axis=-1)  # a permutation of 0..K-1: (p, index) is a strict order
    return jnp.sum(jnp.where(rank[..., None, :] == i[:, None], i, 0), axis=-1).astype(jnp.int32)


def cell_volume(x: jnp.ndarray, nverts: jnp.ndarray) -> jnp.ndarray:
    """Signed volume of cells stored in width-8 rows, x [...,8,3], nverts [...] (4 | 8), or
    of tets in width-4 rows, x [...,4,3] (a tet-only scene)."""
    if x.shape[-2] == 4:
        return tet_volume(x)
    return jnp.where(nverts == 4, tet_volume(x[..., :4, :]), hex_volume(x))


def cell_surface_area(x: jnp.ndarray, nverts: jnp.ndarray) -> jnp.ndarray:
    """Total surface area of cells, x [...,8,3], nverts [...] (4 | 8), or of tets in width-4
    rows, x [...,4,3]."""
    tet = jnp.sum(facet_area(x[..., TET_FACES, :]), axis=-1)
    if x.shape[-2] == 4:
        return tet
    hex_ = jnp.sum(facet_area(x[..., HEX_FACES, :]), axis=-1)
    return jnp.where(nverts == 4, tet, hex_)
