"""Quasi-static implicit total-Lagrangian FE solver (JAX for element kernels, scipy for LU).

The state holds the nodal displacements followed by the incompatible-mode amplitudes of the
hex8 cells; the modes are condensed per element (Schur complement on device) in every
evaluation, so the sparse LU (fixed pattern, built once per mesh) sees nodal unknowns only.
`build_system(problem)` gets two jitted kernels, shared by all meshes of one padded size:
`evaluate` (residual, condensed element and contact tangents from the autodiff material
tangent, contact gaps) and `commit` (history update and per-vertex von Mises / PEEQ).
`solve_path` walks a load path frame by frame: linear predictor from the last tangent for the
prescribed increment, Newton with backtracking line search, augmented-Lagrangian contact
updates, and automatic cutbacks; a frame that still fails raises `StepFailed` with a record
instead of returning a bad frame.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from data_tools.fem.contact import contact_energy, signed_distance, update_multiplier
from data_tools.fem.elements import ElementSet, hex_elements, tet_elements
from data_tools.fem.linalg3 import solve_spd
from data_tools.fem.materials import Material, initial_history, material_update
from maven_jax.scene import bucket_size


def float64(fn):
    """Run `fn` with float64 enabled (scoped: the caller's JAX dtype setting is left as it is,
    so the solver can share a process with float32 model code)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return wrapped


class RigidBody(NamedTuple):
    """A rigid obstacle: SDF kind, deformable vertices that may touch it, penalty stiffness."""

    kind: str
    nodes: np.ndarray
    stiffness: float


class Problem(NamedTuple):
    """Mesh, material, constrained dofs (3 v + component) and rigid bodies of one scene."""

    x0: np.ndarray
    material: Material
    tets: np.ndarray
    hexes: np.ndarray
    fixed_dofs: np.ndarray
    bodies: tuple = ()
    incompatible: bool = True


class Options(NamedTuple):
    """Newton / contact / cutback settings."""

    rtol: float = 1e-4
    max_iter: int = 25
    reuse: float = 0.25
    line_search: int = 4
    max_cutbacks: int = 4
    pen_tol: float = 0.005
    max_al: int = 8


class StepFailed(RuntimeError):
    """A load step did not converge after all cutbacks; `record` says where and why."""

    def __init__(self, record: dict):
        super().__init__(f"load step failed: {record}")
        self.record = record


class State(NamedTuple):
    """Converged state: unknowns u [ndof], per-set history, contact multipliers per body."""

    u: np.ndarray
    hist: tuple
    lam: tuple


class System(NamedTuple):
    """Compiled kernels and assembly maps of one problem."""

    problem: Problem
    sets: tuple
    ndof: int
    free: np.ndarray
    free_nodal: np.ndarray
    fixed: np.ndarray
    mode_dofs: tuple
    evaluate: Callable
    commit: Callable
    ff: tuple
    fp: tuple
    h: float
    f_floor: float
    num_vertices: int
    user_slots: np.ndarray
    body_sizes: tuple


def _element_dofs(es: ElementSet, mode_offset: int) -> np.ndarray:
    c, n = es.conn.shape
    node = (3 * es.conn[:, :, None] + np.arange(3)).reshape(c, 3 * n)
    m = 3 * es.num_modes
    modes = mode_offset + np.arange(c * m).reshape(c, m)
    return np.concatenate([node, modes], axis=1)


def element_kernel(mat: Material, ue, dndx, modes, weight, hist):
    """Internal force r and tangent K of one element, plus the updated point history/outputs.

    ue [(n + M) * 3]: nodal displacements then mode amplitudes. F = I + sum_A U_A (x) g_A with
    g_A the shape or mode gradients; r_Ai = sum_g w P_ij g_Aj and
    K_AiBk = sum_g w g_Aj dP_ij/dF_kl g_Bl with dP/dF the consistent material tangent (autodiff).
    """
    grads = jnp.concatenate([dndx, modes], axis=1)
    un = ue.reshape(grads.shape[1], 3)
    f = jnp.eye(3) + jnp.einsum("ai,gaj->gij", un, grads)

    def point(fg, hg):
        p_of = lambda ff: material_update(mat, ff, hg)[0]
        p, tangent = p_of(fg), jax.jacfwd(p_of)(fg)
        return p, tangent

    p, tangent = jax.vmap(point)(f, hist)
    pw = p * weight[:, None, None]
    r = jnp.einsum("gij,gaj->ai", pw, grads).ravel()
    k = jnp.einsum("gaj,gijkl,gbl->aibk", grads, tangent * weight[:, None, None, None, None], grads)
    nd = r.shape[0]
    return r, k.reshape(nd, nd)


def _condense(ke, re, nn: int, weight):
    """Static condensation of the mode unknowns of [C] elements (Schur complement).

    ke [C,n,n], re [C,n] with the first nn rows nodal. Returns the condensed tangent
    K* = Kuu - Kua Kaa^-1 Kau [C,nn,nn], residual r* = ru - Kua Kaa^-1 ra [C,nn] and
    X = Kaa^-1 [Kau | ra] [C,M,nn+1], from which a nodal correction du gives the mode
    correction da = -(X[..., nn] + X[..., :nn] du). Pad cells (zero weight) get Kaa = I.
    """
    if ke.shape[1] == nn:
        return ke, re, jnp.zeros((ke.shape[0], 0, nn + 1))
    pad = (weight.sum(1) <= 0.0)[:, None, None]
    kaa = ke[:, nn:, nn:] + pad * jnp.eye(ke.shape[1] - nn)
    rhs = jnp.concatenate([ke[:, nn:, :nn], re[:, nn:, None]], axis=2)
    x = solve_spd(kaa, rhs)
    kua = ke[:, :nn, nn:]
    kcond = ke[:, :nn, :nn] - jnp.einsum("cim,cmj->cij", kua, x[..., :nn])
    rcond = re[:, :nn] - jnp.einsum("cim,cm->ci", kua, x[..., nn])
    return kcond, rcond, x


def _element_outputs(mat: Material, ue, dndx, modes, hist):
    """Updated history, von Mises and PEEQ at the Gauss points of one element."""
    grads = jnp.concatenate([dndx, modes], axis=1)
    f = jnp.eye(3) + jnp.einsum("ai,gaj->gij", ue.reshape(grads.shape[1], 3), grads)
    _, new, vm, peeq = jax.vmap(lambda fg, hg: material_update(mat, fg, hg))(f, hist)
    return new, vm, peeq


def _sparse_map(rows, cols, row_index, col_index, nr, nc):
    """Pattern of the (row_index, col_index) block: CSC arrays + the entry -> slot map."""
    ri, ci = row_index[rows], col_index[cols]
    take = np.nonzero((ri >= 0) & (ci >= 0))[0]
    key = ci[take].astype(np.int64) * nr + ri[take]
    uniq, inv = np.unique(key, return_inverse=True)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(uniq // nr, minlength=nc))])
    return take, inv, (uniq % nr).astype(np.int32), indptr.astype(np.int32), len(uniq), (nr, nc)


def _assemble(block, kvals):
    take, inv, indices, indptr, nnz, shape = block
    data = np.bincount(inv, weights=kvals[take], minlength=nnz)
    return sp.csc_matrix((data, indices, indptr), shape=shape)


def _pad_set(es: ElementSet, n: int, pad_vertex: int) -> ElementSet:
    """Pad an element set to n cells: extra cells sit on the pad vertex with zero weight."""
    extra = n - len(es.conn)
    if extra == 0:
        return es
    z = lambda a: np.zeros((extra,) + a.shape[1:], a.dtype)
    conn = np.concatenate([es.conn, np.full((extra, es.conn.shape[1]), pad_vertex)])
    return ElementSet(conn, *(np.concatenate([a, z(a)]) for a in es[1:]))


_KERNELS: dict = {}


def _kernels(kind: str, kinds: tuple, nv: int, ndof: int):
    """Jitted (evaluate, commit) for a material kind, body kinds and padded sizes.

    Mesh data, material constants and body parameters are arguments, so every scene of the same
    padded shape reuses one compilation (a compile costs seconds, a dp/cg trajectory ~a minute).
    """
    key = (kind, kinds, nv, ndof)
    if key in _KERNELS:
        return _KERNELS[key]

    @jax.jit
    def evaluate(u, hist, params, lam, mesh):
        mat = Material(kind, *mesh["material"])
        r = jnp.zeros(ndof)
        fabs = jnp.zeros(ndof)
        kv = []
        rc_lin = jnp.zeros(ndof)
        recover = []
        for (d, dndx, modes, w), h in zip(mesh["sets"], hist):
            kernel = jax.vmap(lambda a, b, c, e, hh: element_kernel(mat, a, b, c, e, hh))
            re, ke = kernel(u[d], dndx, modes, w, h)
            r = r.at[d].add(re)
            fabs = fabs.at[d].add(jnp.abs(re))
            kcond, rcond, x = _condense(ke, re, 3 * dndx.shape[2], w)
            rc_lin = rc_lin.at[d[:, : kcond.shape[1]]].add(rcond)
            kv.append(kcond.ravel())
            recover.append(x)
        gaps = []
        xall = mesh["x0"] + u[: 3 * nv].reshape(nv, 3)
        for kind_b, k, nodes, prm, lm in zip(kinds, mesh["stiffness"], mesh["nodes"], params, lam):
            def energy(x, prm, lm, kind_b=kind_b, k=k):
                return contact_energy(signed_distance(kind_b, x, prm), lm, k)

            xs = xall[nodes]
            rc = jax.vmap(jax.grad(energy), in_axes=(0, None, 0))(xs, prm, lm)
            kc = jax.vmap(jax.hessian(energy), in_axes=(0, None, 0))(xs, prm, lm)
            nd = (3 * nodes[:, None] + jnp.arange(3)).ravel()
            r = r.at[nd].add(rc.ravel())
            rc_lin = rc_lin.at[nd].add(rc.ravel())
            fabs = fabs.at[nd].add(jnp.abs(rc.ravel()))
            kv.append(kc.ravel())
            gaps.append(jax.vmap(signed_distance, in_axes=(None, 0, None))(kind_b, xs, prm))
        return r, jnp.concatenate(kv), fabs, tuple(gaps), rc_lin, tuple(recover)

    @jax.jit
    def commit(u, hist, mesh):
        mat = Material(kind, *mesh["material"])
        new_hist, vm_v, pe_v = [], jnp.zeros(nv), jnp.zeros(nv)
        for (d, dndx, modes, w), h, (conn, wv) in zip(mesh["sets"], hist, mesh["cells"]):
            out = jax.vmap(lambda a, b, c, hh: _element_outputs(mat, a, b, c, hh))
            nh, vm, pe = out(u[d], dndx, modes, h)
            new_hist.append(nh)
            wg = w / jnp.maximum(w.sum(1, keepdims=True), 1e-300)
            vm_c = (vm * wg).sum(1) * wv
            pe_c = (pe * wg).sum(1) * wv
            vm_v = vm_v.at[conn].add(jnp.broadcast_to(vm_c[:, None], conn.shape))
            pe_v = pe_v.at[conn].add(jnp.broadcast_to(pe_c[:, None], conn.shape))
        return tuple(new_hist), vm_v * mesh["inv_vol"], pe_v * mesh["inv_vol"]

    _KERNELS[key] = (evaluate, commit)
    return evaluate, commit


@float64
def build_system(problem: Problem) -> System:
    """Element reference data, kernels and sparsity maps for one mesh.

    Vertices, cells and contact nodes are padded to `maven_jax.scene.bucket_size` buckets (pad
    vertices are constrained and far away, pad cells have zero weight), so scenes of similar
    size share compiled kernels.
    """
    x0 = np.asarray(problem.x0, dtype=np.float64)
    chex.assert_shape(x0, (None, 3))
    chex.assert_shape(np.asarray(problem.tets), (None, 4))
    chex.assert_shape(np.asarray(problem.hexes), (None, 8))
    nv_real = len(x0)
    nv = bucket_size(nv_real + 1)
    far = x0.max(axis=0) + 1e3 * max(float(np.ptp(x0, axis=0).max()), 1.0)
    xp = np.concatenate([x0, np.tile(far, (nv - nv_real, 1))])
    pad_v = nv_real
    real_sets = []
    if len(problem.tets):
        real_sets.append(tet_elements(x0, problem.tets))
    if len(problem.hexes):
        real_sets.append(hex_elements(x0, problem.hexes, problem.incompatible))
    sets = [_pad_set(es, bucket_size(len(es.conn)), pad_v) for es in real_sets]
    offset = 3 * nv
    dofs, pad_dofs = [], [np.arange(3 * nv_real, 3 * nv)]
    for es, es_real in zip(sets, real_sets):
        dofs.append(_element_dofs(es, offset))
        pad_dofs.append(dofs[-1][len(es_real.conn):, 3 * es.conn.shape[1]:].ravel())
        offset += 3 * es.num_modes * len(es.conn)
    ndof = offset
    mat = problem.material

    nodes = []
    for body in problem.bodies:
        real = np.asarray(body.nodes, dtype=np.int64)
        nodes.append(np.concatenate([real, np.full(bucket_size(len(real)) - len(real), pad_v)]))
    # The linear system holds nodal unknowns only: mode unknowns are condensed per element.
    node_dofs = [d[:, : 3 * es.conn.shape[1]] for d, es in zip(dofs, sets)]
    rows = [np.repeat(d, d.shape[1], axis=1).ravel() for d in node_dofs]
    cols = [np.tile(d, (1, d.shape[1])).ravel() for d in node_dofs]
    for nb in nodes:
        nd = 3 * nb[:, None] + np.arange(3)
        rows.append(np.repeat(nd, 3, axis=1).ravel())
        cols.append(np.tile(nd, (1, 3)).ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    user_fixed = np.asarray(problem.fixed_dofs, dtype=np.int64)
    if len(np.unique(user_fixed)) != len(user_fixed):
        raise ValueError("fixed_dofs has duplicates")
    fixed = np.unique(np.concatenate([user_fixed, *pad_dofs]))
    is_fixed = np.zeros(ndof, bool)
    is_fixed[fixed] = True
    free = np.nonzero(~is_fixed)[0]
    free_nodal = free[free < 3 * nv]
    fidx = -np.ones(ndof, np.int64)
    fidx[free_nodal] = np.arange(len(free_nodal))
    pidx = -np.ones(ndof, np.int64)
    pidx[fixed] = np.arange(len(fixed))
    ff = _sparse_map(rows, cols, fidx, fidx, len(free_nodal), len(free_nodal))
    fp = _sparse_map(rows, cols, fidx, pidx, len(free_nodal), len(fixed))

    vol = np.zeros(nv)
    for es in sets:
        np.add.at(vol, es.conn, (es.weight.sum(1) / es.conn.shape[1])[:, None])
    mesh = {
        "x0": jnp.asarray(xp),
        "sets": tuple(
            (jnp.asarray(d), jnp.asarray(es.dndx), jnp.asarray(es.modes), jnp.asarray(es.weight))
            for d, es in zip(dofs, sets)
        ),
        "cells": tuple(
            (jnp.asarray(es.conn), jnp.asarray(es.weight.sum(1) / es.conn.shape[1]))
            for es in sets
        ),
        "inv_vol": jnp.asarray(np.where(vol > 0, 1.0 / np.maximum(vol, 1e-300), 0.0)),
        "nodes": tuple(jnp.asarray(nb) for nb in nodes),
        "stiffness": tuple(jnp.asarray(float(b.stiffness)) for b in problem.bodies),
        "material": tuple(
            jnp.asarray(v) for v in (mat.young, mat.poisson, mat.ep_table, mat.sigma_table)
        ),
    }
    evaluate, commit = _kernels(mat.kind, tuple(b.kind for b in problem.bodies), nv, ndof)
    # Element size for the contact tolerance: the shortest edge at local vertex 0, averaged.
    sizes = []
    for es in real_sets:
        xe = x0[es.conn]
        far_ends = (1, 2, 3) if es.conn.shape[1] == 4 else (1, 3, 4)
        sizes.append(np.min([np.linalg.norm(xe[:, k] - xe[:, 0], axis=-1) for k in far_ends], 0))
    h = float(np.mean(np.concatenate(sizes)))
    return System(
        problem=problem,
        sets=tuple(sets),
        ndof=ndof,
        free=free,
        free_nodal=free_nodal,
        fixed=fixed,
        mode_dofs=tuple(
            (d[:, : 3 * es.conn.shape[1]], d[:, 3 * es.conn.shape[1]:]) for d, es in zip(dofs, sets)
        ),
        evaluate=float64(lambda u, hist, params, lam: evaluate(u, hist, params, lam, mesh)),
        commit=float64(lambda u, hist: commit(u, hist, mesh)),
        ff=ff,
        fp=fp,
        h=h,
        f_floor=1e-9 * mat.young * h * h,
        num_vertices=nv_real,
        user_slots=np.searchsorted(fixed, user_fixed),
        body_sizes=tuple(len(nb) for nb in nodes),
    )


@float64
def initial_state(system: System) -> State:
    """Undeformed state: zero unknowns, virgin history, zero contact multipliers."""
    hist = tuple(initial_history(system.problem.material, es.weight.shape) for es in system.sets)
    lam = tuple(np.zeros(n) for n in system.body_sizes)
    return State(np.zeros(system.ndof), hist, lam)


class _Eval(NamedTuple):
    r: np.ndarray
    kvals: np.ndarray
    fabs: np.ndarray
    gaps: tuple
    r_lin: np.ndarray
    recover: tuple


def _evaluate(system: System, u, hist, params, lam) -> _Eval:
    lam = tuple(map(jnp.asarray, lam))
    r, kv, fabs, gaps, r_lin, rec = system.evaluate(jnp.asarray(u), hist, params, lam)
    return _Eval(
        np.asarray(r), np.asarray(kv), np.asarray(fabs), tuple(np.asarray(g) for g in gaps),
        np.asarray(r_lin), tuple(np.asarray(x) for x in rec),
    )


def _correction(system: System, ev: _Eval, du_nodal_free, du_fixed=None):
    """Full correction [ndof] from the condensed nodal solve: nodal part, then the modes."""
    du = np.zeros(system.ndof)
    du[system.free_nodal] = du_nodal_free
    if du_fixed is not None:
        du[system.fixed] = du_fixed
    for (nd, md), x in zip(system.mode_dofs, ev.recover):
        if x.shape[1]:
            du[md] = -(x[..., -1] + np.einsum("cmn,cn->cm", x[..., :-1], du[nd]))
    return du


def _norm_ok(ev: _Eval, system: System) -> float:
    rf = ev.r[system.free]
    return float(np.linalg.norm(rf)) if np.all(np.isfinite(rf)) else np.inf


def _factor(system: System, ev: _Eval, stats: dict):
    stats["factorizations"] = stats.get("factorizations", 0) + 1
    try:
        return spla.splu(
            _assemble(system.ff, ev.kvals), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
    except RuntimeError:
        return None


def _newton(system: System, u, hist, params, lam, opts: Options, stats: dict, lu=None):
    """Newton from u; returns (u, last evaluation, lu) or None when it does not converge.

    With `opts.reuse` > 0 the LU factor of K_ff is reused while it still contracts the residual
    by that ratio per iteration (on a 3D tet mesh a factorisation costs ~10 evaluations);
    otherwise the current tangent is factored; `reuse` <= 0 is full Newton. A backtracking line
    search guards steps taken with a fresh factor.
    """
    ev = _evaluate(system, u, hist, params, lam)
    prev, fresh = None, False
    for _ in range(opts.max_iter + 1):
        rn = _norm_ok(ev, system)
        if not np.isfinite(rn):
            return None
        f_ref = max(float(np.linalg.norm(ev.fabs)), system.f_floor)
        if rn <= opts.rtol * f_ref:
            return u, ev, lu
        stats["iterations"] += 1
        slow = not fresh and prev is not None and rn > opts.reuse * prev
        if lu is None or opts.reuse <= 0.0 or slow:
            lu, fresh = _factor(system, ev, stats), True
            if lu is None:
                return None
        du = _correction(system, ev, -lu.solve(ev.r_lin[system.free_nodal]))
        if not np.all(np.isfinite(du)):
            return None
        if np.max(np.abs(du)) <= 1e-12 * max(np.max(np.abs(u)), system.h):
            return u + du, _evaluate(system, u + du, hist, params, lam), lu
        trial = _evaluate(system, u + du, hist, params, lam)
        tn = _norm_ok(trial, system)
        if not tn < (1.0 - 1e-4) * rn and not fresh:
            lu, prev = None, None
            continue
        best, s = (tn, 1.0, trial), 1.0
        for _ls in range(opts.line_search - 1):
            if best[0] < (1.0 - 1e-4 * best[1]) * rn:
                break
            s *= 0.5
            trial = _evaluate(system, u + s * du, hist, params, lam)
            tn = _norm_ok(trial, system)
            if tn < best[0]:
                best = (tn, s, trial)
        if not np.isfinite(best[0]):
            return None
        u = u + best[1] * du
        ev = best[2]
        prev, fresh = rn, False
    return None


def _increment(system, state, pres_old, pres_new, params, opts, stats, last):
    """One increment: predictor, Newton, AL updates; (state, last, outputs, eval) or None."""
    u = state.u.copy()
    lu = None
    if last is None:
        u[system.fixed] = pres_new
    else:
        lu, kfp, ev_last = last
        dp = pres_new - pres_old
        u += _correction(system, ev_last, -lu.solve(kfp @ dp), dp)
    lam = state.lam
    for _al in range(opts.max_al + 1):
        out = _newton(system, u, state.hist, params, lam, opts, stats, lu)
        if out is None:
            return None
        u, ev, lu = out
        pen = max((float(np.max(-g, initial=0.0)) for g in ev.gaps), default=0.0)
        if pen <= opts.pen_tol * system.h:
            break
        lam = tuple(
            update_multiplier(g, lm, b.stiffness)
            for g, lm, b in zip(ev.gaps, lam, system.problem.bodies)
        )
    else:
        return None
    stats["penetration"] = max(stats.get("penetration", 0.0), pen / system.h)
    if lu is None:
        lu = _factor(system, ev, stats)
        if lu is None:
            return None
    hist, vm, peeq = system.commit(jnp.asarray(u), state.hist)
    new = State(u, hist, lam)
    return new, (lu, _assemble(system.fp, ev.kvals), ev), (np.asarray(vm), np.asarray(peeq)), ev


@float64
def solve_path(
    system: System,
    prescribed: Callable[[float], np.ndarray],
    bodies: Callable[[float], tuple],
    num_frames: int,
    opts: Options | None = None,
    progress=None,
):
    """Solve frames t = 1..num_frames of a load path (t = 0 is the undeformed state).

    prescribed(t) -> displacements of `problem.fixed_dofs` (same order) at pseudo-time t (float,
    fractional during cutbacks); bodies(t) -> tuple of SDF parameter dicts, one per rigid body.
    Returns dict with x [T+1,V,3], von_mises [T+1,V], peeq [T+1,V], reaction [T+1, ndof] (the
    internal force vector; rows of fixed dofs are reactions), iterations [T], seconds [T],
    max_penetration (over the element size). Raises StepFailed.
    """
    opts = Options() if opts is None else opts
    chex.assert_shape(prescribed(0.0), (len(system.problem.fixed_dofs),))
    user_prescribed = prescribed

    def prescribed(t: float) -> np.ndarray:
        full = np.zeros(len(system.fixed))
        full[system.user_slots] = user_prescribed(t)
        return full

    state = initial_state(system)
    nv = system.num_vertices
    x0 = np.asarray(system.problem.x0, dtype=np.float64)
    xs, vms, pes, reac = [x0.copy()], [np.zeros(nv)], [np.zeros(nv)], [np.zeros(system.ndof)]
    iters, secs = [], []
    stats = {"iterations": 0, "penetration": 0.0, "cutbacks": 0, "factorizations": 0}
    last = None
    for frame in range(1, num_frames + 1):
        t0 = time.perf_counter()
        it0 = stats["iterations"]
        todo = [(float(frame - 1), float(frame), 0)]
        out = None
        while todo:
            ta, tb, depth = todo.pop()
            params = _device_params(bodies(tb))
            res = _increment(
                system, state, prescribed(ta), prescribed(tb), params, opts, stats, last
            )
            if res is None:
                if depth >= opts.max_cutbacks:
                    raise StepFailed(
                        {"frame": frame, "t": tb, "cutbacks": depth, "reason": "newton/contact"}
                    )
                stats["cutbacks"] += 1
                mid = 0.5 * (ta + tb)
                todo.extend([(mid, tb, depth + 1), (ta, mid, depth + 1)])
                continue
            state, last, out, ev = res
        xs.append(x0 + state.u[: 3 * nv].reshape(nv, 3))
        vms.append(out[0][:nv])
        pes.append(out[1][:nv])
        reac.append(ev.r)
        iters.append(stats["iterations"] - it0)
        secs.append(time.perf_counter() - t0)
        if progress is not None:
            progress.update(1)
    return {
        "x": np.stack(xs),
        "von_mises": np.stack(vms),
        "peeq": np.stack(pes),
        "reaction": np.stack(reac),
        "iterations": np.asarray(iters),
        "seconds": np.asarray(secs),
        "max_penetration": stats["penetration"],
        "cutbacks": stats["cutbacks"],
        "factorizations": stats["factorizations"],
        "state": state,
    }


def _device_params(params: tuple) -> tuple:
    return tuple({k: jnp.asarray(v) for k, v in p.items()} for p in params)
