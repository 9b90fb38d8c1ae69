"""Contact search on device: facet-facet pairs within r_F and vertex world edges within r_W.

Rules: a receiver is a contact-eligible element of a deformable body (a boundary facet,
or a vertex on one that is not OBSTACLE); a sender is any contact-eligible element of a
*different* body (kinematic surfaces included). Deformable-deformable pairs therefore appear in
both directions; kinematic elements only send. Self-contact is not searched.

Facet distance is the exact closest-point distance between the two polygons (a quad is split into
two triangles along its 0-2 diagonal, exact for planar quads): 0 when they intersect, else the
minimum over vertex-triangle and edge-edge distances. Centroid distance would miss almost every
pair on coarse meshes (MBD facets are 3x5 mm, r_F = 0.3 mm).

Pipeline, all static shapes: broad phase on axis-aligned boxes grown by r (conservative), the
first `candidates` survivors in (receiver, sender) order, the exact test on those, the first
`capacity` pairs in the same order. Who may receive and who may send is static, so the scene
carries host-built tables of both (`maven_jax.scene.search_tables`). Two broad phases agree
exactly: `dense` (every receiver against every sender of the tables: [R, S] boxes) and `grid`
(spatial hash of box centres on cells of size max-box-extent + r, 27 neighbour cells,
`cell_slots` entries per cell). Anything that does not fit
(candidates, pairs, grid cell entries) is counted in `overflow`, never silently dropped.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from maven_jax.geometry import cross
from maven_jax.xla import jit

METHODS = ("dense", "grid")
_TINY = 1e-30
_HASH = np.array([73856093, 19349663, 83492791], np.uint32)
_OFFSETS = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)],
                    np.int32)


class ContactPairs(NamedTuple):
    """Fixed-capacity pairs, sorted by (receiver, sender); padded entries point at 0."""

    receivers: jnp.ndarray  # [K] int32
    senders: jnp.ndarray  # [K] int32
    mask: jnp.ndarray  # [K] bool
    count: jnp.ndarray  # [] int32 pairs found (may exceed K)
    overflow: jnp.ndarray  # [] int32 pairs or candidates that did not fit (0 = exact result)
    candidates: jnp.ndarray  # [] int32 broad-phase survivors (K x candidate_factor slots)


class SearchConfig(NamedTuple):
    """Static search settings: broad phase, candidate capacity per pair slot, grid cell entries."""

    method: str = "dense"
    candidate_factor: int = 2
    cell_slots: int = 16


DEFAULT_SEARCH = SearchConfig()

# ---------------------------------------------------------------- exact polygon distance
# Points are component-first ([3, ...]): every helper is then plain elementwise arithmetic over
# wide arrays, which XLA fuses and vectorises (a trailing size-3 axis does not vectorise on CPU).


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _point_segment_sq(p, a, b):
    ab = b - a
    t = jnp.clip(_dot(p - a, ab) / jnp.maximum(_dot(ab, ab), _TINY), 0.0, 1.0)
    d = p - a - t * ab
    return _dot(d, d)


def _inside(p, a, b, c, n):
    """p (on the plane of abc) lies in the closed triangle abc with normal n."""
    side = lambda u, v, w: _dot(cross(v - u, w - u, axis=0), n) >= 0
    return side(a, b, p) & side(b, c, p) & side(c, a, p)


def _point_triangle_sq(p, a, b, c):
    """Squared distance from points p to triangles abc (degenerate triangles: their edges)."""
    n = cross(b - a, c - a, axis=0)
    nn = _dot(n, n)
    h = _dot(p - a, n)
    plane = h * h / jnp.maximum(nn, _TINY)
    foot = p - (h / jnp.maximum(nn, _TINY)) * n
    inside = (nn > _TINY) & _inside(foot, a, b, c, n)
    edges = jnp.minimum(jnp.minimum(_point_segment_sq(p, a, b), _point_segment_sq(p, b, c)),
                        _point_segment_sq(p, c, a))
    return jnp.where(inside, plane, edges)


def _segment_segment_sq(p1, q1, p2, q2):
    """Squared distance between segments: an endpoint case or the interior line-line case."""
    ends = jnp.minimum(
        jnp.minimum(_point_segment_sq(p1, p2, q2), _point_segment_sq(q1, p2, q2)),
        jnp.minimum(_point_segment_sq(p2, p1, q1), _point_segment_sq(q2, p1, q1)),
    )
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, b = _dot(d1, d1), _dot(d2, d2), _dot(d1, d2)
    c, f = _dot(d1, r), _dot(d2, r)
    den = a * e - b * b
    ok = den > 1e-10 * jnp.maximum(a * e, _TINY)
    s = (b * f - c * e) / jnp.where(ok, den, 1.0)
    t = (a * f - b * c) / jnp.where(ok, den, 1.0)
    ok = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    w = r + s * d1 - t * d2
    return jnp.where(ok, jnp.minimum(_dot(w, w), ends), ends)


def _pierces(p, q, a, b, c):
    """Segment pq crosses the interior of triangle abc (strict sign change across its plane)."""
    n = cross(b - a, c - a, axis=0)
    dp, dq = _dot(p - a, n), _dot(q - a, n)
    cut = dp * dq < 0
    t = dp / jnp.where(cut, dp - dq, 1.0)
    x = p + t * (q - p)
    return cut & (_dot(n, n) > _TINY) & _inside(x, a, b, c, n)


_TRIS = np.array([[0, 1, 2], [0, 2, 3]])
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])


def facet_distance(xa: jnp.ndarray, xb: jnp.ndarray) -> jnp.ndarray:
    """Closest-point distance between facets xa, xb [...,4,3] (width-4 rows, see module doc)."""
    chex.assert_equal_shape((xa, xb))
    xa, xb = jnp.moveaxis(xa, -1, 0), jnp.moveaxis(xb, -1, 0)  # [3,...,4]
    lead = xa.shape[:-1]
    # each facet's 4 vertices and 4 edges against the other's 2 triangles, both directions at once
    pts = jnp.concatenate([xa, xb], axis=-1)[..., None]  # [3,...,8,1]
    tri = jnp.concatenate([jnp.broadcast_to(xb[..., None, _TRIS], (*lead, 4, 2, 3)),
                           jnp.broadcast_to(xa[..., None, _TRIS], (*lead, 4, 2, 3))], axis=-3)
    a, b, c = tri[..., 0], tri[..., 1], tri[..., 2]  # [3,...,8,2]
    d_pt = jnp.min(_point_triangle_sq(pts, a, b, c), axis=(-2, -1))
    edges = jnp.concatenate([xa[..., _EDGES], xb[..., _EDGES]], axis=-2)[..., None, :]
    cut = jnp.any(_pierces(edges[..., 0], edges[..., 1], a, b, c), axis=(-2, -1))
    ea, eb = xa[..., _EDGES][..., :, None, :], xb[..., _EDGES][..., None, :, :]  # [3,...,4,4,2]
    d_ee = jnp.min(_segment_segment_sq(ea[..., 0], ea[..., 1], eb[..., 0], eb[..., 1]),
                   axis=(-2, -1))
    d2 = jnp.minimum(d_pt, d_ee)
    return jnp.where(cut, 0.0, jnp.sqrt(jnp.maximum(d2, 0.0)))


# ---------------------------------------------------------------- broad phase


class _Candidates(NamedTuple):
    receivers: jnp.ndarray
    senders: jnp.ndarray
    mask: jnp.ndarray
    count: jnp.ndarray
    overflow: jnp.ndarray


def _pair_ok(lo, hi, body, recv_ok, send_ok, r, s, radius):
    box = jnp.all((lo[r] <= hi[s] + radius) & (lo[s] <= hi[r] + radius), axis=-1)
    return recv_ok[r] & send_ok[s] & (body[r] != body[s]) & box


_BLOCK = 64
_EXACT_F32 = 2**24  # every integer below this is a float32


def _nonzero(flags, size):
    """Indices of the first `size` True entries of a 1-D bool array, 0-filled: a float32 `top_k`
    over descending positions (2-4x faster on CPU than `jnp.nonzero`'s prefix sum and scatter;
    integer `top_k` takes a slow generic sort), `jnp.nonzero` where positions exceed float32."""
    n = flags.shape[0]
    if n >= _EXACT_F32:
        return jnp.nonzero(flags, size=size, fill_value=0)[0]
    if n < size:
        flags, n = jnp.pad(flags, (0, size - n)), size
    top, idx = jax.lax.top_k(jnp.where(flags, (n - jnp.arange(n)).astype(jnp.float32), 0.0), size)
    return jnp.where(top > 0, idx, 0)


def _first(valid_flat, size):
    """Indices of the first `size` True entries in order, their mask and the total count.

    Two levels, because a prefix sum over millions of pair flags is slow on CPU: the first
    `size` non-empty blocks of _BLOCK flags (each holds >= 1 hit, so no hit among the first
    `size` is lost), then the hits inside those blocks.
    """
    count = jnp.sum(valid_flat, dtype=jnp.int32)
    n = valid_flat.shape[0]
    if n <= 4 * _BLOCK * size:
        return _nonzero(valid_flat, size), jnp.arange(size) < count, count
    blocks = jnp.pad(valid_flat, (0, -n % _BLOCK)).reshape(-1, _BLOCK)
    bid = _nonzero(jnp.any(blocks, axis=1), size)
    nonempty = jnp.arange(size) < jnp.sum(jnp.any(blocks, axis=1))
    sub = blocks[bid] & nonempty[:, None]
    k = _nonzero(sub.reshape(-1), size)
    idx = bid[k // _BLOCK] * _BLOCK + k % _BLOCK
    mask = jnp.arange(size) < count
    return jnp.where(mask, idx, 0), mask, count


class Tables(NamedTuple):
    """The scene's host-built receiver and sender ids with their masks (`scene.search_tables`)."""

    receivers: jnp.ndarray  # [R] int32
    receiver_mask: jnp.ndarray  # [R] bool
    senders: jnp.ndarray  # [S] int32
    sender_mask: jnp.ndarray  # [S] bool


def _dense_candidates(lo, hi, body, tables: Tables, radius, size) -> _Candidates:
    """Box test of every (receiver, sender) of the tables by broadcasting: [R, S] entries
    (MBD 512 x 160, not F x F), in (receiver, sender) order."""
    ri, rm, si, sm = tables
    lr, hr, ls, hs = lo[ri], hi[ri], lo[si], hi[si]
    box = jnp.all((lr[:, None, :] <= hs[None, :, :] + radius)
                  & (ls[None, :, :] <= hr[:, None, :] + radius), axis=-1)
    valid = box & rm[:, None] & sm[None, :] & (body[ri][:, None] != body[si][None, :])
    idx, mask, count = _first(valid.reshape(-1), size)
    n = si.shape[0]
    return _Candidates(jnp.where(mask, ri[idx // n], 0), jnp.where(mask, si[idx % n], 0),
                       mask, count, jnp.maximum(count - size, 0))


def _hash(cell):
    c = cell.astype(jnp.uint32) * _HASH
    return c[..., 0] ^ c[..., 1] ^ c[..., 2]


def _grid_candidates(lo, hi, body, recv_ok, send_ok, radius, size, slots) -> _Candidates:
    n = lo.shape[0]
    centre = 0.5 * (lo + hi)
    extent = jnp.where((recv_ok | send_ok)[:, None], hi - lo, 0.0)
    h = jnp.max(extent) + radius
    h = jnp.where(h > 0, h, 1.0)
    origin = jnp.min(jnp.where((recv_ok | send_ok)[:, None], centre, jnp.inf), axis=0)
    origin = jnp.where(jnp.isfinite(origin), origin, 0.0)
    cell = jnp.floor((centre - origin) / h).astype(jnp.int32)
    key = jnp.where(send_ok, _hash(cell), jnp.uint32(0xFFFFFFFF))
    order = jnp.argsort(key, stable=True)
    sorted_key = key[order]
    qkey = _hash(cell[:, None, :] + _OFFSETS)  # [n,27]
    dup = jnp.any(jnp.tril(qkey[:, :, None] == qkey[:, None, :], k=-1), axis=-1)
    start = jnp.searchsorted(sorted_key, qkey, side="left")
    cnt = jnp.where(dup | ~recv_ok[:, None],
                    0, jnp.searchsorted(sorted_key, qkey, side="right") - start)
    k = jnp.arange(slots)
    s = order[jnp.minimum(start[..., None] + k, n - 1)].reshape(n, -1)  # [n, 27*slots]
    r = jnp.broadcast_to(jnp.arange(n)[:, None], s.shape)
    valid = (k < cnt[..., None]).reshape(n, -1) & _pair_ok(lo, hi, body, recv_ok, send_ok, r, s,
                                                           radius)
    s = jnp.sort(jnp.where(valid, s, n), axis=-1)
    valid = s < n
    idx, mask, count = _first(valid.reshape(-1), size)
    grid_over = jnp.sum(jnp.maximum(cnt - slots, 0), dtype=jnp.int32)
    return _Candidates(jnp.where(mask, idx // s.shape[1], 0),
                       jnp.where(mask, s.reshape(-1)[idx], 0), mask, count,
                       jnp.maximum(count - size, 0) + grid_over)


def _search(lo, hi, body, tables: Tables, radius, capacity, config: SearchConfig, exact):
    """Broad phase -> candidates -> `exact(r, s)` distance test -> first `capacity` pairs."""
    if config.method not in METHODS:
        raise ValueError(f"unknown contact method {config.method!r}; known: {', '.join(METHODS)}")
    size = capacity * config.candidate_factor
    if config.method == "dense":
        cand = _dense_candidates(lo, hi, body, tables, radius, size)
    else:
        n = lo.shape[0]
        recv_ok = jnp.zeros(n, bool).at[tables.receivers].max(tables.receiver_mask)
        send_ok = jnp.zeros(n, bool).at[tables.senders].max(tables.sender_mask)
        cand = _grid_candidates(lo, hi, body, recv_ok, send_ok, radius, size, config.cell_slots)
    hit = cand.mask & (exact(cand.receivers, cand.senders) <= radius)
    idx, mask, count = _first(hit, capacity)
    return ContactPairs(
        receivers=jnp.where(mask, cand.receivers[idx], 0).astype(jnp.int32),
        senders=jnp.where(mask, cand.senders[idx], 0).astype(jnp.int32),
        mask=mask,
        count=count,
        overflow=(jnp.maximum(count - capacity, 0) + cand.overflow).astype(jnp.int32),
        candidates=cand.count.astype(jnp.int32),
    )


@functools.partial(jit, static_argnames=("capacity", "config"))
def find_facet_contacts(scene, pos: jnp.ndarray, radius, capacity: int,
                        config: SearchConfig = DEFAULT_SEARCH) -> ContactPairs:
    """Facet pairs (receiver deformable boundary facet, sender facet of another body) whose
    closest-point distance is <= radius, at vertex positions pos [V,3]."""
    chex.assert_shape(pos, (scene.node_type.shape[0], 3))
    x = pos[scene.facets]  # [F,4,3]; padded slots repeat a real vertex
    tables = Tables(scene.contact_receivers, scene.contact_receiver_mask, scene.contact_senders,
                    scene.contact_sender_mask)
    exact = lambda r, s: facet_distance(x[r], x[s])
    return _search(jnp.min(x, axis=1), jnp.max(x, axis=1), scene.facet_body, tables, radius,
                   capacity, config, exact)


@functools.partial(jit, static_argnames=("capacity", "config"))
def find_world_edges(scene, pos: jnp.ndarray, radius, capacity: int,
                     config: SearchConfig = DEFAULT_SEARCH) -> ContactPairs:
    """Vertex pairs (receiver: contact vertex of a deformable body, sender: contact vertex of
    another body) at Euclidean distance <= radius: the world edges of the node baselines."""
    chex.assert_shape(pos, (scene.node_type.shape[0], 3))
    tables = Tables(scene.world_receivers, scene.world_receiver_mask, scene.world_senders,
                    scene.world_sender_mask)
    exact = lambda r, s: jnp.sqrt(jnp.sum(jnp.square(pos[r] - pos[s]), axis=-1))
    return _search(pos, pos, scene.vertex_body, tables, radius, capacity, config, exact)
