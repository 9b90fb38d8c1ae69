"""Reference data of tet4 and hex8 elements (numpy, host side, computed once per mesh).

Every element type becomes an `ElementSet`: connectivity, shape-function gradients dN/dX and
quadrature weights at each Gauss point, and the gradients `G` of the incompatible modes.
hex8 uses the Wilson-Taylor incompatible modes M_k = 1 - xi_k^2 (C3D8I-like), with Taylor's
correction G_k = (j0 / j) J0^-T grad_xi M_k, so that the modes integrate to zero over any
element and the patch test holds, while the element can bend with two elements through the
thickness without shear locking and carries nearly incompressible flow without volumetric
locking. tet4 has one Gauss point and no modes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

HEX_XI = np.array(
    [
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    dtype=np.float64,
)
_GP = 1.0 / np.sqrt(3.0)
HEX_GAUSS = HEX_XI * _GP


class ElementSet(NamedTuple):
    """Cells of one element type with their reference gradients.

    conn [C,n] vertex ids, dndx [C,G,n,3] shape gradients in the reference frame,
    weight [C,G] quadrature weight x |J|, modes [C,G,M,3] incompatible-mode gradients (M = 0
    for tets).
    """

    conn: np.ndarray
    dndx: np.ndarray
    weight: np.ndarray
    modes: np.ndarray

    @property
    def num_modes(self) -> int:
        return self.modes.shape[2]


def hex_shape_grad(xi: np.ndarray) -> np.ndarray:
    """dN_a/dxi [..., 8, 3] of the trilinear hex at local points xi [..., 3]."""
    xi = np.asarray(xi, dtype=np.float64)[..., None, :]
    s = HEX_XI
    f = 1.0 + s * xi
    g = np.stack(
        [
            s[:, 0] * f[..., 1] * f[..., 2],
            f[..., 0] * s[:, 1] * f[..., 2],
            f[..., 0] * f[..., 1] * s[:, 2],
        ],
        axis=-1,
    )
    return g / 8.0


def hex_elements(x: np.ndarray, conn: np.ndarray, incompatible: bool = True) -> ElementSet:
    """Reference data of hex8 cells (VTK node order), 2x2x2 Gauss, optional incompatible modes."""
    conn = np.asarray(conn, dtype=np.int64)
    xe = np.asarray(x, dtype=np.float64)[conn]
    dnxi = hex_shape_grad(HEX_GAUSS)
    jac = np.einsum("cai,gaj->cgij", xe, dnxi)
    jinv = np.linalg.inv(jac)
    detj = np.linalg.det(jac)
    if np.any(detj <= 0):
        raise ValueError("hex8 element with non-positive Jacobian (check node order)")
    dndx = np.einsum("gak,cgkj->cgaj", dnxi, jinv)
    weight = detj
    if not incompatible:
        return ElementSet(conn, dndx, weight, np.zeros(dndx.shape[:2] + (0, 3)))
    jac0 = np.einsum("cai,aj->cij", xe, hex_shape_grad(np.zeros(3)))
    j0inv = np.linalg.inv(jac0)
    det0 = np.linalg.det(jac0)
    grad_m = np.zeros((8, 3, 3))
    for k in range(3):
        grad_m[:, k, k] = -2.0 * HEX_GAUSS[:, k]
    modes = np.einsum("gkl,clj->cgkj", grad_m, j0inv) * (det0[:, None] / detj)[..., None, None]
    return ElementSet(conn, dndx, weight, modes)


def tet_elements(x: np.ndarray, conn: np.ndarray) -> ElementSet:
    """Reference data of linear tets (one Gauss point, exact for constant strain)."""
    conn = np.asarray(conn, dtype=np.int64)
    xe = np.asarray(x, dtype=np.float64)[conn]
    dnxi = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    jac = np.einsum("cai,aj->cij", xe, dnxi)
    detj = np.linalg.det(jac)
    if np.any(detj <= 0):
        raise ValueError("tet4 element with non-positive volume (check node order)")
    dndx = np.einsum("ak,ckj->caj", dnxi, np.linalg.inv(jac))[:, None]
    return ElementSet(conn, dndx, (detj / 6.0)[:, None], np.zeros((len(conn), 1, 0, 3)))
