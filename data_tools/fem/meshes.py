"""Structured meshes (numpy): hex8 box grids and their split into tet4."""

from __future__ import annotations

import numpy as np

# Six tets per hex (Kuhn split along the 0-6 diagonal), positive volume in VTK hex order.
_KUHN = np.array(
    [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]]
)


def box_hex(lengths, divisions, origin=(0.0, 0.0, 0.0)):
    """Hex8 grid of a box: (points [V,3], hexes [C,8]); vertex (i,j,k) has id (i*ny+j)*nz+k."""
    nx, ny, nz = (int(d) for d in divisions)
    axes = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, lengths, (nx, ny, nz))]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    vid = np.arange(len(pts)).reshape(nx + 1, ny + 1, nz + 1)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = [
        vid[i, j, k], vid[i + 1, j, k], vid[i + 1, j + 1, k], vid[i, j + 1, k],
        vid[i, j, k + 1], vid[i + 1, j, k + 1], vid[i + 1, j + 1, k + 1], vid[i, j + 1, k + 1],
    ]
    return pts, np.stack(corners, axis=1).astype(np.int64)


def hex_to_tets(hexes: np.ndarray) -> np.ndarray:
    """Split hex8 cells [C,8] into six tet4 each [6C,4] (conforming on a structured grid)."""
    return np.asarray(hexes)[:, _KUHN].reshape(-1, 4)
