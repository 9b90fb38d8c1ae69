"""Constitutive updates at one Gauss point (jnp; vmapped by the solver, differentiated for K).

Each material is a `Material` with a static `kind` and parameters. `material_update(mat, F,
hist)` returns `(P, hist_new, von_mises, peeq)`: the first Piola stress, the updated history
and the outputs written per frame. The solver differentiates P with `jax.jacfwd`, so the
tangent is the consistent (algorithmic) one.

- `neo_hookean`: compressible Neo-Hookean, W = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2.
- `j2`: finite-strain J2 plasticity with multiplicative split F = Fe Fp, stored as Cp^-1, and
  radial return on the isochoric elastic left Cauchy-Green tensor (Simo & Hughes,
  Computational Inelasticity, Box 9.1). Isotropic hardening from a tabulated true stress vs
  equivalent plastic strain curve (piecewise linear, as Abaqus *PLASTIC), extended with the
  last slope. No eigen-decomposition, so autodiff stays finite at the undeformed state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from data_tools.fem.linalg3 import det3, inv3, inv_transpose3

_EYE = np.eye(3)
_SQ23 = float(np.sqrt(2.0 / 3.0))
_TINY = 1e-30
# Newton iterations of the scalar return-map equation (piecewise-linear hardening converges in a
# few once in the right segment).
RETURN_ITERATIONS = 12

# True stress [MPa] vs equivalent plastic strain of a 6xxx-T6 extruded aluminium profile, from the
# Voce form sigma = s0 + Q (1 - exp(-C ep)) + H ep with s0 = 190, Q = 40, C = 25, H = 30 MPa, the
# shape reported for AA6060-T6 / AA6063-T6 extrusions in the stretch-bending literature (yield
# ~190 MPa, ~230 MPa at 10 % plastic strain). Representative, not one measured specimen.
ALU_EP = np.array([0.0, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12, 0.2, 0.35, 0.6])
ALU_SIGMA = 190.0 + 40.0 * (1.0 - np.exp(-25.0 * ALU_EP)) + 30.0 * ALU_EP


class Material(NamedTuple):
    """Material law: kind ('neo_hookean' | 'j2'), elastic constants, hardening table."""

    kind: str
    young: float
    poisson: float
    ep_table: tuple = ()
    sigma_table: tuple = ()

    @property
    def mu(self) -> float:
        return self.young / (2.0 * (1.0 + self.poisson))

    @property
    def lam(self) -> float:
        return self.young * self.poisson / ((1.0 + self.poisson) * (1.0 - 2.0 * self.poisson))

    @property
    def kappa(self) -> float:
        return self.young / (3.0 * (1.0 - 2.0 * self.poisson))


def neo_hookean(young: float, poisson: float) -> Material:
    """Compressible Neo-Hookean material (needs -1 < nu < 0.5)."""
    if not -1.0 < poisson < 0.5:
        raise ValueError(f"Neo-Hookean needs -1 < nu < 0.5, got {poisson}")
    return Material("neo_hookean", float(young), float(poisson))


def j2_plastic(young: float, poisson: float, ep_table, sigma_table) -> Material:
    """Finite-strain J2 plasticity with a tabulated hardening curve (ep from 0, increasing)."""
    ep = tuple(float(v) for v in ep_table)
    sig = tuple(float(v) for v in sigma_table)
    if ep[0] != 0.0 or np.any(np.diff(ep) <= 0) or len(ep) != len(sig) or len(ep) < 2:
        raise ValueError("hardening table: ep must start at 0 and increase, same length as sigma")
    return Material("j2", float(young), float(poisson), ep, sig)


def aluminium_profile() -> Material:
    """E = 69000 MPa, nu = 0.37 (paper, Metal Bending) with the 6xxx-T6 hardening table."""
    return j2_plastic(69000.0, 0.37, ALU_EP, ALU_SIGMA)


def initial_history(mat: Material, shape: tuple) -> dict:
    """History at the undeformed state for Gauss points of the given leading shape."""
    if mat.kind == "j2":
        return {
            "cp_inv": jnp.broadcast_to(jnp.eye(3), shape + (3, 3)),
            "peeq": jnp.zeros(shape),
        }
    return {"peeq": jnp.zeros(shape)}


def yield_stress(mat: Material, ep):
    """Tabulated yield stress at plastic strain ep, linear beyond the last point."""
    ept = jnp.asarray(mat.ep_table)
    sgt = jnp.asarray(mat.sigma_table)
    slope = (sgt[-1] - sgt[-2]) / (ept[-1] - ept[-2])
    return jnp.where(ep > ept[-1], sgt[-1] + slope * (ep - ept[-1]), jnp.interp(ep, ept, sgt))


def _von_mises_from_dev(dev, jdet):
    return jnp.sqrt(1.5 * jnp.sum(dev * dev) + _TINY) / jdet


def _neo_hookean(mat: Material, f, hist):
    jdet = det3(f)
    fit = inv_transpose3(f)
    lnj = jnp.log(jdet)
    p = mat.mu * (f - fit) + mat.lam * lnj * fit
    b = f @ f.T
    tau_dev = mat.mu * (b - jnp.trace(b) / 3.0 * _EYE)
    return p, hist, _von_mises_from_dev(tau_dev, jdet), hist["peeq"]


def _j2(mat: Material, f, hist):
    mu, kappa = mat.mu, mat.kappa
    jdet = det3(f)
    bbar = jdet ** (-2.0 / 3.0) * (f @ hist["cp_inv"] @ f.T)
    ibar = jnp.trace(bbar) / 3.0
    s_tr = mu * (bbar - ibar * _EYE)
    q_tr = jnp.sqrt(jnp.sum(s_tr * s_tr) + _TINY)
    mubar = mu * ibar
    ep_n = hist["peeq"]
    f_tr = q_tr - _SQ23 * yield_stress(mat, ep_n)

    def g(dg, q, mb):
        """Consistency condition of the return map in the plastic multiplier dg."""
        return q - 2.0 * mb * dg - _SQ23 * yield_stress(mat, ep_n + _SQ23 * dg)

    dg_dg = jax.grad(g, argnums=0)
    q_c, mb_c = jax.lax.stop_gradient(q_tr), jax.lax.stop_gradient(mubar)

    def newton(_, dg):
        return jnp.maximum(dg - g(dg, q_c, mb_c) / dg_dg(dg, q_c, mb_c), 0.0)

    dg0 = jnp.maximum(jax.lax.stop_gradient(f_tr), 0.0) / (2.0 * mb_c)
    dg = jax.lax.stop_gradient(jax.lax.fori_loop(0, RETURN_ITERATIONS, newton, dg0))
    # One differentiable Newton step from the converged value: exact implicit derivative.
    dg = dg - g(dg, q_tr, mubar) / dg_dg(dg, q_c, mb_c)
    plastic = f_tr > 0.0
    dg = jnp.where(plastic, dg, 0.0)
    s = s_tr * (1.0 - 2.0 * mubar * dg / q_tr)
    tau = 0.5 * kappa * (jdet * jdet - 1.0) * _EYE + s
    p = tau @ inv_transpose3(f)
    bbar_new = s / mu + ibar * _EYE
    finv = inv3(f)
    cp_inv = jdet ** (2.0 / 3.0) * (finv @ bbar_new @ finv.T)
    new = {"cp_inv": cp_inv, "peeq": ep_n + _SQ23 * dg}
    return p, new, _von_mises_from_dev(s, jdet), new["peeq"]


def material_update(mat: Material, f, hist):
    """(P, hist_new, von Mises Cauchy stress, PEEQ) at one point for deformation gradient f."""
    if mat.kind == "neo_hookean":
        return _neo_hookean(mat, f, hist)
    if mat.kind == "j2":
        return _j2(mat, f, hist)
    raise ValueError(f"unknown material kind {mat.kind!r}")
