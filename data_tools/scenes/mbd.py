"""Metal Bending (paper appendix): stretch bending of an aluminium bar over a rigid die.

Bar 2 x 12 x L mm (L = 200) along x, thickness along z, hex8 mesh 1 x 3 x 5 mm (2 x 4 x 40
cells). The end x = 0 is clamped; the clamp at x = L first stretches the bar beyond yield and
then wraps it over the die. Die: the guide curve is the ellipse x^2/a^2 + z^2/b^2 = 1 near the
end of its minor axis, apex radius a^2/b, with a ~ U[170,190] mm and b/a ~ U[0.1,0.3] (paper);
the paper's third parameter c/a ~ U[0.1,0.3] (its "focal point (c, 0)", which cannot be an
ellipse focus for these b/a) places the apex at distance c from the clamped end, so bars wrap
over 143..183 mm of die. The die is extruded across the width (the paper's second, XY-plane arc
is not modelled). Clamp path: the involute of the guide curve (the path of the end of a taut
string unwound from the curve, "evolute algorithm"): the clamp face stays normal to the free
straight part of the bar, which is tangent to the die at the wrap point, so the path is one a
wrapped, stretched bar can follow. Material: `aluminium_profile()`.
"""

from __future__ import annotations

import numpy as np

from data_tools.families import OUTPUTS
from data_tools.fem.materials import aluminium_profile
from data_tools.fem.meshes import box_hex
from data_tools.fem.solver import Options, Problem, RigidBody
from data_tools.scenes.common import SceneSpec

PRESETS = {
    # Full paper geometry: 615 bar vertices, 320 hex8, 75..125 steps.
    "small": {"length": 200.0, "divisions": (40, 4, 2), "frames": (75, 125)},
    "paper": {"length": 200.0, "divisions": (40, 4, 2), "frames": (75, 125)},
    # Test preset: 60 mm bar, 12 x 2 x 2 cells, 10 steps.
    "tiny": {"length": 60.0, "divisions": (12, 2, 2), "frames": (10, 10)},
}
WIDTH, THICK = 12.0, 2.0
DIE_ROWS = 5


def sample_params(rng: np.random.Generator, preset: str = "small") -> dict:
    """Random die and clamp-path parameters (paper distributions, lengths scaled with L)."""
    cfg = PRESETS[preset]
    scale = cfg["length"] / 200.0
    a = rng.uniform(170.0, 190.0)
    lo, hi = cfg["frames"]
    return {
        "preset": preset,
        "a": a * scale,
        "b_over_a": rng.uniform(0.1, 0.3),
        "c_over_a": rng.uniform(0.1, 0.3),
        "stretch": rng.uniform(0.006, 0.012),
        "wrap_stretch": rng.uniform(0.0, 0.004),
        "wrap_fraction": rng.uniform(0.75, 0.95),
        "stretch_frames_fraction": rng.uniform(0.15, 0.25),
        "frames": int(rng.integers(lo, hi + 1)),
    }


class _Curve:
    """Arc-length table of the die guide curve x = x0 + a sin(phi), z = -b + b cos(phi)."""

    def __init__(self, a: float, b: float, x0: float):
        self.a, self.b, self.x0 = a, b, x0
        phi = np.linspace(-np.arcsin(min(x0 / a, 0.99)), 0.49 * np.pi, 4001)
        dx, dz = a * np.cos(phi), -b * np.sin(phi)
        seg = np.hypot(dx, dz)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (seg[1:] + seg[:-1]) * np.diff(phi))])
        self.phi, self.s = phi, s - np.interp(0.0, phi, s)

    def frame(self, s):
        """Point, unit tangent, outward unit normal in the x-z plane at arc length s."""
        phi = np.interp(s, self.s, self.phi)
        p = np.stack([self.x0 + self.a * np.sin(phi), self.b * (np.cos(phi) - 1.0)], -1)
        t = np.stack([self.a * np.cos(phi), -self.b * np.sin(phi)], -1)
        n = np.stack([np.sin(phi) / self.a, np.cos(phi) / self.b], -1)
        return (p, t / np.linalg.norm(t, axis=-1, keepdims=True),
                n / np.linalg.norm(n, axis=-1, keepdims=True))


def divisions(params: dict) -> tuple[int, int, int]:
    """The bar's hex cells along its length, width and thickness: `params["divisions"]` when
    given (the same scene on a finer or coarser bar, e.g. the scaling study's), else the
    preset's."""
    return tuple(int(n) for n in (params.get("divisions") or
                                  PRESETS[params["preset"]]["divisions"]))


def bar_vertices(cells) -> int:
    """Vertices of a bar of `cells` = (nx, ny, nz) hexes: (nx+1)(ny+1)(nz+1)."""
    return int(np.prod(np.asarray(cells) + 1))


def build(params: dict) -> SceneSpec:
    """Scene of one trajectory from sampled parameters; an optional `params["divisions"]`
    (`divisions`) refines the bar and the die along it, the load path staying the preset's."""
    cfg = PRESETS[params["preset"]]
    length = cfg["length"]
    div = divisions(params)
    pts, hexes = box_hex((length, WIDTH, THICK), div)
    a = params["a"]
    b = a * params["b_over_a"]
    c = a * params["c_over_a"]
    curve = _Curve(a, b, c)
    frames = params["frames"]
    n_stretch = max(1, round(frames * params["stretch_frames_fraction"]))
    eps = params["stretch"]
    d0 = length * (1.0 + eps) - c
    # the clamp stops 3 of the preset's cells short of the die's end, whatever the bar's cells
    s_max = params["wrap_fraction"] * (d0 - 3.0 * length / cfg["divisions"][0])
    s_max = min(s_max, curve.s[-1])

    tol = 1e-9 * length
    clamped = np.nonzero(pts[:, 0] < tol)[0]
    moving = np.nonzero(pts[:, 0] > length - tol)[0]
    bottom = np.nonzero(pts[:, 2] < tol)[0]
    fixed = (3 * np.concatenate([clamped, moving])[:, None] + np.arange(3)).ravel()
    yz = pts[moving][:, 1:]

    def clamp_position(t: float) -> np.ndarray:
        if t <= n_stretch:
            s, stretch = 0.0, eps * t / n_stretch
            d = length * (1.0 + stretch) - c
        else:
            w = (t - n_stretch) / (frames - n_stretch)
            w = w * w * (3.0 - 2.0 * w)
            s = w * s_max
            d = d0 + params["wrap_stretch"] * s
        p, tan, nrm = curve.frame(s)
        xz = p + (d - s) * tan + yz[:, 1:2] * nrm
        return np.stack([xz[:, 0], yz[:, 0], xz[:, 1]], axis=-1)

    def prescribed(t: float) -> np.ndarray:
        disp = np.zeros((len(clamped) + len(moving), 3))
        disp[len(clamped):] = clamp_position(t) - pts[moving]
        return disp.ravel()

    die_params = {"a": a, "b": b, "x0": c, "z0": 0.0}
    mat = aluminium_profile()
    hx = length / div[0]
    hy = WIDTH / div[1]
    body = RigidBody("die", bottom, stiffness=mat.young * np.sqrt(hx * hy))
    problem = Problem(pts, mat, np.zeros((0, 4), np.int64), hexes, fixed, (body,), True)

    nx = div[0] + 1
    s_die = np.linspace(curve.s[0], min(curve.s[-1], length * 1.1), nx)
    p_die, _, _ = curve.frame(s_die)
    ys = np.linspace(-2.0, WIDTH + 2.0, DIE_ROWS)
    die_v = np.stack(
        [np.repeat(p_die[:, 0], DIE_ROWS), np.tile(ys, nx), np.repeat(p_die[:, 1], DIE_ROWS)], -1
    )
    vid = np.arange(nx * DIE_ROWS).reshape(nx, DIE_ROWS)
    # Counter-clockwise seen from +z: normals point up, towards the bar.
    quads = np.stack(
        [vid[:-1, :-1], vid[1:, :-1], vid[1:, 1:], vid[:-1, 1:]], axis=-1
    ).reshape(-1, 4)
    return SceneSpec(
        problem=problem,
        prescribed=prescribed,
        bodies=lambda t: (die_params,),
        num_frames=frames,
        handle_nodes=np.concatenate([clamped, moving]),
        obstacle_pos=lambda t: die_v,
        obstacle_facets=quads,
        # a refined bar is another mesh: its own compiled system (`common.system_for`)
        key=f"mbd-{params['preset']}" + ("" if div == tuple(cfg["divisions"])
                                         else "-{}x{}x{}".format(*div)),
        params=params,
        outputs=OUTPUTS["mbd"],
        options=Options(rtol=1e-4, reuse=0.0),
    )

ELEMENT_TYPES = ("hex8",)
