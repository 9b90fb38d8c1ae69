"""Written-out small dense linear algebra (batched `jnp.linalg` calls are slow on CPU)."""

import jax.numpy as jnp


def det3(a):
    """Determinant of [..., 3, 3] by cofactor expansion."""
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def cofactor3(a):
    """Cofactor matrix of [..., 3, 3]: cof(A) = det(A) A^-T."""
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c10 = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c11 = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c12 = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c20 = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c21 = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c22 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    row0 = jnp.stack([c00, c01, c02], axis=-1)
    row1 = jnp.stack([c10, c11, c12], axis=-1)
    row2 = jnp.stack([c20, c21, c22], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2)


def inv3(a):
    """Inverse of [..., 3, 3] as cof(A)^T / det(A)."""
    return jnp.swapaxes(cofactor3(a), -1, -2) / det3(a)[..., None, None]


def inv_transpose3(a):
    """A^-T of [..., 3, 3] (the first Piola stresses need it)."""
    return cofactor3(a) / det3(a)[..., None, None]


def solve_spd(a, b):
    """Solve a [C,n,n] x = b [C,n,k] by Gauss-Jordan without pivoting, unrolled over n.

    For small symmetric positive definite blocks (the incompatible-mode stiffness): about twice
    as fast as the batched LAPACK `jnp.linalg.solve` on CPU.
    """
    for k in range(a.shape[-1]):
        piv = a[:, k, k][:, None]
        row_a, row_b = a[:, k, :] / piv, b[:, k, :] / piv
        f = a[:, :, k].at[:, k].set(0.0)[:, :, None]
        a = (a - f * row_a[:, None, :]).at[:, k, :].set(row_a)
        b = (b - f * row_b[:, None, :]).at[:, k, :].set(row_b)
    return b
