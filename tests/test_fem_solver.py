"""Verification of the ground-truth FE solver against analytic truths and finite differences."""

import jax
import numpy as np
import pytest

from data_tools.fem.elements import hex_elements
from data_tools.fem.materials import aluminium_profile, neo_hookean, yield_stress
from data_tools.fem.meshes import box_hex, hex_to_tets
from data_tools.fem.solver import Options, Problem, build_system, element_kernel, solve_path

NO_TETS = np.zeros((0, 4), np.int64)
NO_HEX = np.zeros((0, 8), np.int64)


def _dofs(nodes, comps=(0, 1, 2)):
    return (3 * np.asarray(nodes)[:, None] + np.asarray(comps)).ravel()


def _distorted_grid():
    pts, hexes = box_hex((1.0, 1.0, 1.0), (3, 3, 3))
    rng = np.random.default_rng(0)
    inner = np.all((pts > 1e-9) & (pts < 1 - 1e-9), axis=1)
    pts = pts.copy()
    pts[inner] += rng.uniform(-0.08, 0.08, (inner.sum(), 3))
    return pts, hexes, np.nonzero(~inner)[0], np.nonzero(inner)[0]


@pytest.mark.parametrize("element", ["tet4", "hex8"])
def test_patch_test_homogeneous_deformation_is_exact(element):
    """Affine boundary displacement on a distorted mesh: interior nodes follow to round-off."""
    pts, hexes, boundary, inner = _distorted_grid()
    tets = hex_to_tets(hexes) if element == "tet4" else NO_TETS
    hexes = hexes if element == "hex8" else NO_HEX
    grad = np.array([[0.08, 0.02, -0.03], [0.01, -0.05, 0.04], [0.03, 0.02, 0.06]])
    system = build_system(
        Problem(pts, neo_hookean(1000.0, 0.3), tets, hexes, _dofs(boundary), (), True)
    )
    target = pts @ grad.T
    out = solve_path(
        system, lambda t: t * target[boundary].ravel(), lambda t: (), 1, Options(rtol=1e-12)
    )
    err = np.abs(out["x"][-1][inner] - (pts + target)[inner]).max()
    assert err < 1e-10
    vm = out["von_mises"][-1]
    assert np.ptp(vm) < 1e-8 * vm.max()


def _cantilever(poisson, incompatible, length=200.0, divisions=(40, 4, 2), width=12.0, delta=0.1):
    """Tip reaction of a cantilever (bending through the 2 mm thickness) -> stiffness ratio."""
    young = 69000.0
    pts, hexes = box_hex((length, width, 2.0), divisions)
    root = np.nonzero(pts[:, 0] < 1e-9)[0]
    mid = root[np.abs(pts[root, 2] - 1.0) < 1e-9]
    tip = np.nonzero(pts[:, 0] > length - 1e-9)[0]
    # Root: axial fixity everywhere, shear carried on the neutral line, one lateral pin, so that
    # Poisson contraction is free (a fully clamped root adds a nu-dependent local stiffening).
    fixed = np.concatenate([_dofs(root, (0,)), _dofs(mid, (2,)), _dofs(mid[:1], (1,)),
                            _dofs(tip, (2,))])
    mat = neo_hookean(young, poisson)
    system = build_system(Problem(pts, mat, NO_TETS, hexes, fixed, (), incompatible))
    values = np.concatenate([np.zeros(len(fixed) - len(tip)), -delta * np.ones(len(tip))])
    out = solve_path(system, lambda t: t * values, lambda t: (), 1, Options(rtol=1e-9))
    force = -out["reaction"][-1][_dofs(tip, (2,))].sum()
    inertia = width * 2.0**3 / 12.0
    shear = young / (2 * (1 + poisson)) * width * 2.0 * 5.0 / 6.0
    timoshenko = force * length**3 / (3 * young * inertia) + force * length / shear
    return timoshenko / delta


def test_cantilever_on_mbd_cross_section_matches_beam_theory():
    """2 hex8 through the thickness with incompatible modes: within 3 % of Timoshenko."""
    ratio = _cantilever(0.37, True)
    assert abs(ratio - 1.0) < 0.03
    assert _cantilever(0.37, False) > 2.0  # plain trilinear hexes lock on this mesh


def test_no_volumetric_locking_at_poisson_049():
    """Nearly incompressible Neo-Hookean (nu = 0.49) bending of a square 2 x 2 mm beam (no plate
    effect), 1 x 1 x 5 mm hexes: with incompatible modes within 3 %, plain hex8 locks."""
    beam = {"length": 60.0, "divisions": (12, 2, 2), "width": 2.0}
    assert abs(_cantilever(0.49, True, **beam) - 1.0) < 0.03
    assert _cantilever(0.49, False, **beam) > 2.0


def test_uniaxial_tension_reproduces_hardening_curve():
    """One hex in uniaxial tension to 12 % strain: true stress follows the tabulated curve."""
    mat = aluminium_profile()
    pts, hexes = box_hex((1.0, 1.0, 1.0), (1, 1, 1))
    x0 = np.nonzero(pts[:, 0] < 0.5)[0]
    x1 = np.nonzero(pts[:, 0] > 0.5)[0]
    y0 = np.nonzero(pts[:, 1] < 0.5)[0]
    z0 = np.nonzero(pts[:, 2] < 0.5)[0]
    fixed = np.concatenate([_dofs(x0, (0,)), _dofs(y0, (1,)), _dofs(z0, (2,)), _dofs(x1, (0,))])
    stretch = 0.12
    steps = 30
    values = np.concatenate([np.zeros(len(x0) + len(y0) + len(z0)), np.ones(len(x1))])

    def pres(t):
        return values * stretch * t / steps

    system = build_system(Problem(pts, mat, NO_TETS, hexes, fixed, (), True))
    out = solve_path(system, pres, lambda t: (), steps, Options(rtol=1e-8))
    for frame in range(1, steps + 1):
        x = out["x"][frame]
        area = np.ptp(x[:, 1]) * np.ptp(x[:, 2])
        force = out["reaction"][frame][_dofs(x1, (0,))].sum()
        sigma = force / area
        peeq = out["peeq"][frame].mean()
        assert abs(out["von_mises"][frame].mean() - sigma) < 1e-3 * sigma
        if peeq > 0:
            expected = float(yield_stress(mat, peeq))
            assert abs(sigma - expected) < 0.01 * expected
            log_strain = np.log(np.ptp(x[:, 0]))
            assert abs(peeq - (log_strain - sigma / mat.young)) < 0.01 * peeq + 1e-5
    assert out["peeq"][-1].mean() > 0.1


def test_tangent_matches_finite_differences_in_plastic_state():
    """Element tangent (autodiff material tangent) vs central differences of the element
    residual: J2 with plastic history, hex8 with incompatible modes, distorted deformed state."""
    mat = aluminium_profile()
    pts, hexes = box_hex((2.0, 1.0, 1.0), (2, 1, 1))
    left = np.nonzero(pts[:, 0] < 1e-9)[0]
    right = np.nonzero(pts[:, 0] > 2 - 1e-9)[0]
    fixed = np.concatenate([_dofs(left), _dofs(right)])
    system = build_system(Problem(pts, mat, NO_TETS, hexes, fixed, (), True))
    pull = np.concatenate([np.zeros(3 * len(left)), np.tile([0.03, 0.01, 0.0], len(right))])
    out = solve_path(system, lambda t: t * pull, lambda t: (), 2, Options(rtol=1e-10))
    assert out["peeq"][-1].max() > 0.005
    node_dofs, mode_dofs = system.mode_dofs[0]
    rng = np.random.default_rng(1)
    ue = np.concatenate([out["state"].u[node_dofs[0]], out["state"].u[mode_dofs[0]]])
    ue = ue + 1e-3 * rng.standard_normal(ue.shape)
    es = hex_elements(pts, hexes)
    with jax.enable_x64(True):
        hist = jax.tree_util.tree_map(lambda a: a[0], out["state"].hist[0])
        kernel = jax.jit(lambda v: element_kernel(mat, v, es.dndx[0], es.modes[0], es.weight[0],
                                                  hist))
        _, k = map(np.asarray, kernel(ue))
        h = 1e-6
        fd = np.stack([
            (np.asarray(kernel(ue + h * e)[0]) - np.asarray(kernel(ue - h * e)[0])) / (2 * h)
            for e in np.eye(len(ue))
        ], axis=1)
    assert np.linalg.norm(k - fd) < 1e-6 * np.linalg.norm(k)
