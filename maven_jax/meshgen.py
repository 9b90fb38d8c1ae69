"""Structured meshes of boxes (hex8 or Kuhn tet4): test scenes, examples and generator meshes."""

from __future__ import annotations

import itertools

import numpy as np

_KUHN = [p for p in itertools.permutations(range(3))]


def box_points(shape, size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Grid points of a box with `shape` = (nx, ny, nz) cells, x fastest, [(nx+1)(ny+1)(nz+1),3]."""
    nx, ny, nz = shape
    axes = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, shape)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=-1)


def _corner_ids(shape) -> np.ndarray:
    """[nx*ny*nz, 8] grid point ids of each cell's corners in VTK hex order."""
    nx, ny, nz = shape
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = (a.transpose(2, 1, 0).ravel() for a in (i, j, k))
    pid = lambda a, b, c: a + (nx + 1) * (b + (ny + 1) * c)
    corners = [
        (0, 0, 0),
        (1, 0, 0),
        (1, 1, 0),
        (0, 1, 0),
        (0, 0, 1),
        (1, 0, 1),
        (1, 1, 1),
        (0, 1, 1),
    ]
    return np.stack([pid(i + a, j + b, k + c) for a, b, c in corners], axis=-1)


def hex_box(shape, size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    """(points [P,3], hex cells [nx*ny*nz, 8]) of a structured box, positive orientation."""
    return box_points(shape, size, origin), _corner_ids(shape).astype(np.int32)


def tet_box(shape, size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    """(points, tet cells [6*nx*ny*nz, 4]): conforming Kuhn split of each cube, positive volume."""
    pts = box_points(shape, size, origin)
    corners = _corner_ids(shape)
    local = {
        (a, b, c): n
        for n, (a, b, c) in enumerate(
            [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
        )
    }
    tets = []
    for perm in _KUHN:
        p = np.zeros(3, int)
        path = [local[tuple(p)]]
        for axis in perm:
            p[axis] = 1
            path.append(local[tuple(p)])
        tets.append(path)
    cells = corners[:, np.array(tets)].reshape(-1, 4)
    x = pts[cells]
    vol = np.einsum("ni,ni->n", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))
    cells[vol < 0] = cells[vol < 0][:, [0, 2, 1, 3]]
    return pts, cells.astype(np.int32)
