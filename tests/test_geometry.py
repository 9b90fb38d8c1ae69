"""Element geometry against independent truths: analytic values, fine subdivision, invariances."""

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from maven_jax import features, geometry, meshgen, scene

UNIT_HEX = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.0]]
)


def trilinear(corners, uvw):
    """Map reference points uvw [...,3] through the trilinear hex with `corners` [8,3]."""
    u, v, w = uvw[..., 0:1], uvw[..., 1:2], uvw[..., 2:3]
    out = 0.0
    for a, (p, q, r) in enumerate(UNIT_HEX.astype(int)):
        out = out + corners[a] * (u if p else 1 - u) * (v if q else 1 - v) * (w if r else 1 - w)
    return out


def fine_tet_volume(corners, n=24):
    """Volume of a trilinear hex by a Kuhn tet split of an n^3 subdivision (converges O(n^-2))."""
    ref, tets = meshgen.tet_box((n, n, n))
    x = trilinear(corners, ref)[tets]
    e1, e2, e3 = (x[:, i] - x[:, 0] for i in (1, 2, 3))
    return float(np.sum(np.einsum("ni,ni->n", e1, np.cross(e2, e3))) / 6.0)


class TestVolumes(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_unit_elements(self):
        tet = jnp.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
        vol = self.variant(geometry.tet_volume)(tet)
        np.testing.assert_allclose(vol, 1 / 6, rtol=1e-6)
        regular = jnp.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1.0]])
        np.testing.assert_allclose(
            self.variant(geometry.tet_volume)(regular), (2 * np.sqrt(2)) ** 3 / (6 * np.sqrt(2))
        )
        np.testing.assert_allclose(self.variant(geometry.hex_volume)(jnp.asarray(UNIT_HEX)), 1.0)
        area = self.variant(geometry.cell_surface_area)(jnp.asarray(UNIT_HEX), jnp.array(8))
        np.testing.assert_allclose(area, 6.0, rtol=1e-6)
        tet8 = jnp.concatenate([tet, jnp.repeat(tet[:1], 4, axis=0)])
        np.testing.assert_allclose(
            self.variant(geometry.cell_surface_area)(tet8, jnp.array(4)),
            1.5 + np.sqrt(3) / 2,
            rtol=1e-6,
        )

    @chex.variants(with_jit=True, without_jit=True)
    def test_sheared_hex_matches_convex_hull(self):
        shear = np.array([[1.0, 0.7, 0.2], [0.0, 1.3, -0.4], [0.0, 0.0, 0.8]])
        corners = UNIT_HEX @ shear.T
        vol = self.variant(geometry.hex_volume)(jnp.asarray(corners))
        np.testing.assert_allclose(vol, ConvexHull(corners).volume, rtol=1e-5)


def test_host_arrays_get_the_device_volumes_without_compiling():
    """A float64 numpy array (a reader's or converter's) is computed with numpy in float32, as
    jax would: the same signed volumes as the jitted device path, on jittered, inverted and
    nearly flat cells, as a numpy array."""
    rng = np.random.default_rng(4)
    hexes = UNIT_HEX + 0.2 * rng.standard_normal((50, 8, 3))
    hexes[:5] = hexes[:5, [0, 3, 2, 1, 4, 7, 6, 5]]  # inverted
    hexes[5:10, 4:] = hexes[5:10, :4] + [0.0, 0.0, 1e-4]  # nearly flat
    for volume, cells in ((geometry.hex_volume, hexes), (geometry.tet_volume, hexes[:, :4])):
        host = volume(cells)
        assert isinstance(host, np.ndarray) and host.dtype == np.float32
        np.testing.assert_allclose(host, jax.jit(volume)(jnp.asarray(cells)), rtol=1e-5,
                                   atol=1e-7)


def test_trilinear_hex_with_warped_faces_matches_fine_subdivision():
    rng = np.random.default_rng(0)
    corners = UNIT_HEX + 0.25 * rng.standard_normal((8, 3))
    exact = float(geometry.hex_volume(jnp.asarray(corners, jnp.float32)))
    coarse, fine = fine_tet_volume(corners, 12), fine_tet_volume(corners, 24)
    richardson = (4 * fine - coarse) / 3  # removes the O(n^-2) term
    assert abs(fine - exact) < abs(coarse - exact)
    np.testing.assert_allclose(exact, richardson, rtol=1e-5)


def test_domain_volume_equals_sum_of_cells():
    """A globally trilinear domain meshed by sub-hexes: summed cell volumes = domain volume."""
    rng = np.random.default_rng(1)
    corners = UNIT_HEX * [2.0, 1.0, 3.0] + 0.3 * rng.standard_normal((8, 3))
    ref, cells = meshgen.hex_box((3, 4, 2))
    pts = trilinear(corners, ref)
    total = np.sum(geometry.hex_volume(jnp.asarray(pts[cells], jnp.float32)))
    np.testing.assert_allclose(
        total, geometry.hex_volume(jnp.asarray(corners, jnp.float32)), rtol=1e-5
    )
    pts_t, tets = meshgen.tet_box((3, 4, 2), size=(2.0, 1.0, 3.0))
    np.testing.assert_allclose(
        np.sum(geometry.tet_volume(jnp.asarray(pts_t[tets]))), 6.0, rtol=1e-5
    )


def test_rigid_motion_invariance_with_large_offset():
    rng = np.random.default_rng(2)
    pts, cells = meshgen.hex_box((2, 2, 2))
    pts = pts + 0.1 * rng.standard_normal(pts.shape)
    rot = Rotation.random(random_state=3).as_matrix()
    moved = pts @ rot.T + 1e3
    sc = scene.make_scene(pts, np.zeros(len(pts)), None, cells, None)
    geom = jax.jit(features.step_geometry)
    v = sc.bucket.vertices
    a = geom(sc, jnp.asarray(scene.pad_vertices(pts, v), jnp.float32))
    b = geom(sc, jnp.asarray(scene.pad_vertices(moved, v), jnp.float32))
    # (volume, surface area) per cell and (area, perimeter) per facet, current and rest
    for name in ("cell", "facet"):
        np.testing.assert_allclose(
            getattr(b, name), getattr(a, name), rtol=2e-3, atol=1e-4, err_msg=name
        )
    np.testing.assert_allclose(b.facet_normal, a.facet_normal @ rot.T, atol=2e-3)


def test_facet_area_perimeter_triangle_and_quad():
    tri = jnp.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [0, 0, 0.0]])
    np.testing.assert_allclose(geometry.facet_area(tri), 6.0)
    np.testing.assert_allclose(geometry.facet_perimeter(tri), 12.0)
    n, valid = geometry.facet_normal(tri)
    np.testing.assert_allclose(n, [0, 0, 1]) and bool(valid)
    quad = jnp.array([[0, 0, 0], [2, 0, 0], [2, 3, 0], [0, 3, 0.0]])
    np.testing.assert_allclose(geometry.facet_area(quad), 6.0)
    np.testing.assert_allclose(geometry.facet_perimeter(quad), 10.0)


def test_degenerate_and_inverted_elements_are_finite():
    flat = jnp.zeros((4, 3))
    n, valid = geometry.facet_normal(flat)
    assert not bool(valid) and np.all(np.asarray(n) == 0)
    grads = jax.grad(lambda x: geometry.facet_normal(x)[0].sum() + geometry.facet_area(x))(flat)
    assert np.all(np.isfinite(grads))
    inverted = UNIT_HEX.copy()
    inverted[[4, 5, 6, 7], 2] = -1.0  # top pushed through the bottom
    assert float(geometry.hex_volume(jnp.asarray(inverted))) < 0
    sliver = jnp.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, 1e-7]])
    vol = geometry.tet_volume(sliver)
    assert np.isfinite(vol) and vol > 0
    collapsed = jnp.zeros((8, 3))
    out = [geometry.hex_volume(collapsed), geometry.cell_surface_area(collapsed, jnp.array(8))]
    assert np.all(np.isfinite(out))


def test_canonical_order_by_direction_padding_last():
    vec = jnp.array([[2.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, 0.5]])
    mask = jnp.array([True, True, True, False])
    # by the projection on u = (1, 0.618, 0.414)/|u|: (0,1,0) 0.618, (1,0,0) 1, (2,0,0) 2
    assert geometry.canonical_order(vec, mask).tolist() == [1, 2, 0, 3]
    # the 8 corners of a box about its centroid are equidistant: ordered by the projection on
    # (1, 0.618, 0.414); by hand, corner 1 (+,-,-) at 1 - 0.618 - 0.414 < 0 comes before 7
    cube = jnp.asarray(UNIT_HEX - 0.5)
    proj = (UNIT_HEX - 0.5) @ np.array([1.0, 0.6180339887, 0.4142135624])
    assert geometry.canonical_order(cube, jnp.ones(8, bool)).tolist() == \
        np.argsort(proj, kind="stable").tolist() == [0, 4, 3, 1, 7, 5, 2, 6]


@pytest.mark.parametrize("k", [4, 8])
def test_canonical_order_ignores_the_slot_numbering_and_float_rounding(k):
    """Permuting an element's slots permutes the order with them (it picks the same vertices),
    and a copy moved far off and rounded to float32 (a regular element: all its vertices
    equidistant up to rounding) keeps the order."""
    rng = np.random.default_rng(k)
    regular = (UNIT_HEX - 0.5)[:k] if k == 8 else np.array(
        [[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    shapes = np.concatenate([rng.standard_normal((500, k, 3)),
                             np.broadcast_to(regular * [1.0, 3.0, 5.0], (500, k, 3))])
    perm = np.argsort(rng.random(shapes.shape[:2]), axis=1)
    mask = np.ones(shapes.shape[:2], bool)
    def picked(x):  # the slot contents in canonical order, as centroid->vertex vectors
        x = jnp.asarray(x, jnp.float32)
        _, vec = geometry.centroid_vectors(x, jnp.asarray(mask))
        order = np.asarray(geometry.canonical_order(vec, jnp.asarray(mask)))
        return np.take_along_axis(np.asarray(x), order[..., None], axis=1)
    base = picked(shapes)
    np.testing.assert_array_equal(picked(np.take_along_axis(shapes, perm[..., None], 1)), base)
    moved = (shapes + 1e3).astype(np.float32)
    np.testing.assert_allclose(picked(moved) - 1e3, base, atol=1e-3)


def test_canonical_order_is_a_permutation_with_non_finite_vectors():
    vec = jnp.array([[1.0, 0, 0], [jnp.nan, 0, 0], [jnp.inf, 0, 0], [0.5, 0, 0]])
    order = geometry.canonical_order(vec, jnp.array([True, True, True, False]))
    assert order.tolist() == [0, 1, 2, 3]  # non-finite slots go with the padded one, by index


def test_padding_does_not_change_real_entries():
    rng = np.random.default_rng(4)
    pts_h, hexes = meshgen.hex_box((2, 1, 2))
    pts_t, tets = meshgen.tet_box((1, 1, 1), origin=(3.0, 0, 0))
    pts = np.concatenate([pts_h, pts_t]) + 0.05 * rng.standard_normal((len(pts_h) + len(pts_t), 3))
    nt = np.zeros(len(pts), np.int32)
    small = scene.make_scene(pts, nt, tets + len(pts_h), hexes, None)
    b = small.bucket
    big = scene.make_scene(
        pts,
        nt,
        tets + len(pts_h),
        hexes,
        None,
        bucket=b._replace(
            vertices=2 * b.vertices, cells=3 * b.cells, facets=2 * b.facets, edges=2 * b.edges
        ),
    )
    geom = jax.jit(features.step_geometry)
    ga = geom(small, jnp.asarray(scene.pad_vertices(pts, b.vertices), jnp.float32))
    gb = geom(big, jnp.asarray(scene.pad_vertices(pts, 2 * b.vertices), jnp.float32))
    nc, nf = int(small.cell_mask.sum()), int(small.facet_mask.sum())
    for name, value in ga._asdict().items():
        n = nc if name.startswith("cell") else nf
        # equal up to float32 rounding: XLA may vectorise the two shapes differently
        np.testing.assert_allclose(
            getattr(gb, name)[:n], value[:n], rtol=1e-6, atol=1e-7, err_msg=name
        )
    # padded elements have zero features
    assert np.all(np.asarray(gb.cell)[nc:] == 0) and np.all(np.asarray(gb.facet)[nf:] == 0)


@pytest.mark.parametrize("perm", list(itertools.permutations(range(3)))[:3])
def test_hex_volume_under_axis_permutation(perm):
    corners = UNIT_HEX * [1.0, 2.0, 3.0]
    np.testing.assert_allclose(
        geometry.hex_volume(jnp.asarray(corners[:, list(perm)])) ** 2, 36.0, rtol=1e-6
    )
