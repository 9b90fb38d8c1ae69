"""Ground-truth finite-element solver (float64 JAX kernels + scipy sparse LU).

`materials` (Neo-Hookean, finite-strain J2), `elements` (tet4, hex8 with incompatible modes),
`contact` (rigid SDF bodies, augmented Lagrangian), `solver` (Newton, load path), `meshes`.
"""
