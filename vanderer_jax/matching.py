"""Patch matching between latent maps and the visual-curiosity novelty (VCM), as jitted kernels.

A latent map is (h, w, c): h*w patches, each a c-vector, flat index y*w + x. The query `a` is a
(predicted) latent, `b` a database entry. Nearest neighbours are Euclidean with argmin
tie-breaking (lowest index wins). Everything has fixed shapes: variable-size match sets are a
fixed-length index array plus a validity mask, so the kernels jit, vmap and never recompile for
new values.

Costs (lower = more similar; novelty = min over the database, higher = more novel), see
DESIGN.md section 1.5 and REFERENCES.md "Does visual novelty track unvisited places?":

- "paper": mean Euclidean distance of the `top_k` most distant mutually matched pairs (the
  paper's VCM as written; the mean over all matched pairs when fewer than top_k match).
- "match_fraction": 1 - (number of mutual matches) / (number of query patches).
- "unmatched_far": every query patch counts, matched ones at their pair distance, unmatched ones
  at their nearest-neighbour distance; top_k mean of the largest.
- "aligned_l2": index-aligned per-patch L2 (patch i vs patch i), top_k mean of the largest
  (the "w/o fast reciprocal matching" ablation).
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vanderer_jax.vocabulary import COSTS, DESCRIPTORS, MATCHING_KERNELS

POSITION_WEIGHT = 2.0  # "position" descriptor: (row, col) / (h, w) * this, beside unit-variance channels

# Working-set budgets of one batch of (query, entry) pairs in `novelty` (their P x Q distance
# matrices): pairs go through `lax.map` in chunks of this size, so that 32 candidates x 256
# entries of 784 patches (the paper's sizes: 20 GB of distances) fit on a GPU, and on CPU the
# chunk stays in cache.
PAIR_BATCH_BYTES = 1 << 30
# 2 MiB = 8 pairs at the cpu preset: in the whole guided step on the 2-core AMD EPYC VM (Zen 3),
# 8 pairs take 0.931x the time of 1 MiB's 4, and 16 are no better (docs/performance.md); the
# novelty is bit-identical at every tile size
CPU_PAIR_BATCH_BYTES = 2 << 20


# ---------------------------------------------------------------- boundary checks (outside jit)
def _check_map(x, name: str) -> None:
    if jnp.ndim(x) != 3:
        raise ValueError(f"{name} must be a latent map (h, w, c), got shape {jnp.shape(x)}")


def _check_pair(a, b) -> None:
    _check_map(a, "a")
    _check_map(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a and b must have one shape (h, w, c), got {a.shape} and {b.shape}")


def _check_stride(stride, max_iter=10, shape=None) -> None:
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    if shape is not None and stride // 2 >= min(shape[0], shape[1]):
        raise ValueError(f"stride {stride} leaves no seed on a {shape[0]}x{shape[1]} map "
                         f"(seeds start at stride // 2 = {stride // 2})")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")


def _check_top_k(top_k, num_patches: int) -> None:
    if not (isinstance(top_k, (int, np.integer)) and 1 <= top_k <= num_patches):
        raise ValueError(f"top_k must be an int in [1, {num_patches}] (the number of patches), got {top_k!r}")


def _check_cost(cost) -> None:
    if cost not in COSTS:
        raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")


# ---------------------------------------------------------------- distances and neighbours
def patch_descriptors(x: jax.Array, descriptor: str = "patch") -> jax.Array:
    """Per-patch descriptors of latent maps x (..., h, w, c) for the matching (config.DESCRIPTORS).

    "patch": x itself. "neighbourhood": each patch's 3x3 neighbourhood, edge-padded, as
    (..., h, w, 9c) (row-major offsets), so that a patch is matched with its context, as a ViT's
    descriptor would be. "position": x with the patch's (row / h, col / w) * POSITION_WEIGHT
    appended, (..., h, w, c + 2), so that matching a patch to one far across the image costs more.
    Pure and jittable; the costs then treat the result as any other map.
    """
    if descriptor not in DESCRIPTORS:
        raise ValueError(f"descriptor must be one of {DESCRIPTORS}, got {descriptor!r}")
    if jnp.ndim(x) < 3:
        raise ValueError(f"x must be (..., h, w, c), got shape {jnp.shape(x)}")
    if descriptor == "patch":
        return x
    h, w = x.shape[-3], x.shape[-2]
    if descriptor == "neighbourhood":
        pad = [(0, 0)] * (x.ndim - 3) + [(1, 1), (1, 1), (0, 0)]
        p = jnp.pad(x, pad, mode="edge")
        return jnp.concatenate([p[..., i:i + h, j:j + w, :] for i in range(3) for j in range(3)], axis=-1)
    rows, cols = jnp.meshgrid(jnp.arange(h) / h, jnp.arange(w) / w, indexing="ij")
    pos = jnp.broadcast_to(POSITION_WEIGHT * jnp.stack([rows, cols], -1).astype(x.dtype), x.shape[:-1] + (2,))
    return jnp.concatenate([x, pos], axis=-1)


def descriptors_for_cost(x: jax.Array, cost: str, descriptor: str) -> jax.Array:
    """`patch_descriptors(x, descriptor)` for a matching cost; "aligned_l2" compares patches in
    place, where a descriptor would only add constants or blur, so it gets x itself."""
    return x if cost == "aligned_l2" else patch_descriptors(x, descriptor)


def pairwise_sq_dists(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared Euclidean distances (..., P, Q) of (..., P, C) and (..., Q, C) in matmul form
    ||a||^2 + ||b||^2 - 2 a.b (one GEMM instead of a P x Q x C difference tensor), clamped at 0
    against cancellation. The matmul runs at full float32 precision: TF32 (a GPU default) would
    perturb distances by ~1e-3 relative and flip close nearest neighbours."""
    if jnp.ndim(a) < 2 or jnp.ndim(b) < 2 or a.shape[-1] != b.shape[-1]:
        raise ValueError(f"a (..., P, C) and b (..., Q, C) need one C, got {jnp.shape(a)} and {jnp.shape(b)}")
    aa = jnp.sum(a * a, axis=-1)[..., :, None]
    bb = jnp.sum(b * b, axis=-1)[..., None, :]
    ab = jnp.einsum("...pc,...qc->...pq", a, b, precision=lax.Precision.HIGHEST)
    return jnp.maximum(aa + bb - 2.0 * ab, 0.0)


# Up to this many channels, `_nn` builds the distance matrix from per-channel differences: one
# fused elementwise pass, as fast as the GEMM on CPU for c = 4 (measured), and exact (identical
# patches are at distance 0, no cancellation). Wider features use the matmul form.
DIRECT_MAX_CHANNELS = 16


def _sq_dists_nn(a: jax.Array, b: jax.Array) -> jax.Array:
    C = a.shape[-1]
    if C > DIRECT_MAX_CHANNELS:
        return pairwise_sq_dists(a, b)
    d = jnp.square(a[:, None, 0] - b[None, :, 0])
    for c in range(1, C):  # unrolled over the few channels: XLA fuses it into one pass
        d = d + jnp.square(a[:, None, c] - b[None, :, c])
    return d


def _flat(x: jax.Array) -> jax.Array:
    return x.reshape(-1, x.shape[-1])


def _first_equal(x: jax.Array, m: jax.Array, axis: int) -> jax.Array:
    """Smallest index along `axis` where x == m (m broadcast), as a plain min-reduction."""
    n = x.shape[axis]
    idx = jnp.arange(n, dtype=jnp.float32).reshape((n,) + (1,) * (x.ndim - 1 - axis))  # exact < 2**24
    return jnp.min(jnp.where(x == m, idx, float(n)), axis=axis).astype(jnp.int32)


def _first_argmin(d: jax.Array, axis: int, block: int) -> jax.Array:
    """argmin of a 2-d `d` along axis 0 or 1 with lowest-index tie-breaking, hierarchically: the
    minimum of each block of `block` consecutive entries (one full min pass), the first block
    attaining the overall minimum, then the first entry of that block attaining it. XLA's own
    argmin (a variadic reduction) is ~3x slower on CPU. `d` must be materialised (see `_nn`) so
    every pass sees bitwise the same values."""
    n = d.shape[axis]
    if block <= 1 or n % block:
        return _first_equal(d, jnp.min(d, axis=axis, keepdims=True), axis)
    if axis == 1:
        blocks = d.reshape(d.shape[0], n // block, block)
        bmin = jnp.min(blocks, axis=2)  # (P, nb)
        m = jnp.min(bmin, axis=1, keepdims=True)
        blk = _first_equal(bmin, m, 1)
        vals = jnp.take_along_axis(blocks, blk[:, None, None], axis=1)[:, 0, :]  # (P, block)
        return blk * block + _first_equal(vals, m, 1)
    blocks = d.reshape(n // block, block, d.shape[1])
    bmin = jnp.min(blocks, axis=1)  # (nb, Q)
    m = jnp.min(bmin, axis=0, keepdims=True)
    blk = _first_equal(bmin, m, 0)
    vals = jnp.take_along_axis(blocks, blk[None, None, :], axis=0)[0]  # (block, Q)
    return blk * block + _first_equal(vals, m, 0)


def _nn(a: jax.Array, b: jax.Array, both: bool = True, block: int = 0):
    """Nearest neighbours both ways from one distance matrix: (nn_ab (P,), nn_ba (Q,) or None).
    `block`: a divisor of P and Q for the hierarchical argmin (the map width)."""
    # the barrier keeps XLA from re-deriving d inside each reduction: the "d == min" tests need
    # the very values the minima were taken over
    d = lax.optimization_barrier(_sq_dists_nn(a, b))
    nn_ab = _first_argmin(d, 1, block)
    nn_ba = _first_argmin(d, 0, block) if both else None
    return nn_ab, nn_ba


def _seeds(h: int, w: int, stride: int) -> np.ndarray:
    """MASt3R's seed grid: rows/cols stride//2, stride//2 + stride, ...; flat y*w + x, ascending."""
    ys = np.arange(stride // 2, h, stride)
    xs = np.arange(stride // 2, w, stride)
    return (ys[:, None] * w + xs[None, :]).reshape(-1).astype(np.int32)


def _hop(nn_ab: jax.Array, nn_ba: jax.Array, seeds: np.ndarray, max_iter: int):
    """A->B->A nearest-neighbour hops from every seed at once (fixed shape, masked updates) until
    no seed moves or after max_iter rounds. Returns (xy1, xy2, converged), each (S,)."""
    xy1 = jnp.asarray(seeds)
    xy2 = jnp.full_like(xy1, -1)
    notyet = jnp.ones(xy1.shape, bool)

    def cond(c):
        _, _, notyet, it = c
        return jnp.any(notyet) & (it < max_iter)

    def body(c):
        xy1, xy2, notyet, it = c
        new2 = jnp.where(notyet, nn_ab[xy1], xy2)
        notyet = notyet & (new2 != xy2)  # A->B image unchanged: converged
        new1 = jnp.where(notyet, nn_ba[new2], xy1)
        notyet = notyet & (new1 != xy1)  # B->A image back at the start: converged
        return new1, new2, notyet, it + 1

    xy1, xy2, notyet, _ = lax.while_loop(cond, body, (xy1, xy2, notyet, jnp.int32(0)))
    return xy1, xy2, ~notyet


def _dedup_sorted(xy1, xy2, keep, num_a: int):
    """Unique kept pairs sorted by xy1 (a mutual pair is fixed by xy1), invalid slots last (-1)."""
    key = jnp.where(keep, xy1, num_a)
    key, xy2 = lax.sort((key, xy2), num_keys=1)
    dup = jnp.concatenate([jnp.zeros((1,), bool), key[1:] == key[:-1]])
    key = jnp.where(dup, num_a, key)
    key, xy2 = lax.sort((key, xy2), num_keys=1)
    valid = key < num_a
    return jnp.where(valid, key, -1), jnp.where(valid, xy2, -1), valid


def mutual_nn(a: jax.Array, b: jax.Array):
    """All mutual nearest-neighbour pairs of maps a, b (h, w, c), directly from one distance
    matrix: (nn_ab (P,), matched (P,) bool); patch i of a is matched to nn_ab[i] where matched[i].
    This is exactly the stride-1 result of `reciprocal_nn`, without hopping."""
    _check_pair(a, b)
    return _mutual_nn(a, b)


@jax.jit
def _mutual_nn(a, b):
    nn_ab, nn_ba = _nn(_flat(a), _flat(b), block=a.shape[1])
    return nn_ab, nn_ba[nn_ab] == jnp.arange(nn_ab.shape[0], dtype=jnp.int32)


@partial(jax.jit, static_argnames=("stride", "max_iter"))
def _reciprocal_nn(a, b, stride: int, max_iter: int):
    h, w, _ = a.shape
    nn_ab, nn_ba = _nn(_flat(a), _flat(b), block=w)
    xy1, xy2, conv = _hop(nn_ab, nn_ba, _seeds(h, w, stride), max_iter)
    return _dedup_sorted(xy1, xy2, conv, h * w)


def reciprocal_nn(a: jax.Array, b: jax.Array, stride: int = 1, max_iter: int = 10):
    """MASt3R's fast reciprocal nearest neighbours between maps a, b (h, w, c).

    Seeds on the stride grid of a hop a->b->a until they stop moving (at most max_iter rounds);
    converged seeds are mutual nearest neighbours. Returns (idx_a, idx_b, valid), each of length
    = number of seeds: unique pairs sorted by idx_a first, then invalid slots (index -1). With
    stride 1 this is the set of all mutual nearest-neighbour pairs.
    """
    _check_pair(a, b)
    _check_stride(stride, max_iter, shape=a.shape)
    return _reciprocal_nn(a, b, int(stride), int(max_iter))


# ---------------------------------------------------------------- per-pair costs
def _nn_dist(a, b, nn_ab):
    return jnp.sqrt(jnp.sum(jnp.square(a - b[nn_ab]), axis=-1))


def _query_matches(a, b, stride: int, max_iter: int = 10):
    """(matched (P,) bool, nn_d (P,)) for maps (h, w, c): which query patches of a have a
    reciprocal match in b (the direct mutual test for stride 1, the hop loop otherwise), and each
    query patch's Euclidean distance to its nearest neighbour in b, which is its pair distance
    when matched (a converged pair is mutual)."""
    h, w, _ = a.shape
    af, bf = _flat(a), _flat(b)
    nn_ab, nn_ba = _nn(af, bf, block=w)
    P = h * w
    if stride == 1:
        matched = nn_ba[nn_ab] == jnp.arange(P, dtype=jnp.int32)
    else:
        xy1, _, conv = _hop(nn_ab, nn_ba, _seeds(h, w, stride), max_iter)
        matched = jnp.zeros((P,), bool).at[xy1].max(conv)
    return matched, _nn_dist(af, bf, nn_ab)


def _top_k_mean(values, mask, k: int):
    """Mean of the k largest of the non-negative `values` where mask (of all of them when fewer
    than k are masked in; 0 if none).

    Not `lax.top_k`, which costs ~40 us per 256 values on CPU (more than the matching): the n-th
    largest value t is found exactly by bisection on the float bit patterns (monotone for
    values >= 0; 31 rounds of compare-and-count), then mean = (sum of values > t + ties at t) / n.
    """
    bits = jnp.where(mask, lax.bitcast_convert_type(values, jnp.int32), -1)
    n = jnp.minimum(jnp.sum(mask), k)

    def halve(_, lo_hi):  # invariant: count(bits >= lo) >= n > count(bits >= hi)
        lo, hi = lo_hi
        mid = lo + (hi - lo) // 2
        ok = jnp.sum(bits >= mid) >= n
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = lax.fori_loop(0, 31, halve, (jnp.int32(0), jnp.int32(0x7F800001)))  # up to +inf
    t = lax.bitcast_convert_type(lo, values.dtype)
    above = bits > lo
    ties = n - jnp.sum(above)
    total = jnp.sum(jnp.where(above, values, 0.0)) + jnp.where(ties > 0, ties * t, 0.0)
    return total / jnp.maximum(n, 1).astype(values.dtype)


def _paper_from(matched, nn_d, k: int):
    # no pair matched (possible only for stride > 1: with stride 1 the globally closest pair is
    # always mutual): every query patch at its NN distance, i.e. the "unmatched_far" value, so
    # that a map with nothing in common is not scored as close
    return _top_k_mean(nn_d, matched | ~jnp.any(matched), k)


def _finite_or_nan(cost, a, b):
    """A non-finite input gives a NaN cost, whatever the matching made of it, so the guided
    step's non-finite check sees a broken prediction (a count of matches would hide it)."""
    ok = jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(b))
    return jnp.where(ok, cost, jnp.nan).astype(a.dtype)


def _paper(a, b, top_k: int, stride: int):
    matched, d = _query_matches(a, b, stride)
    return _finite_or_nan(_paper_from(matched, d, top_k), a, b)


def _match_fraction(a, b, top_k: int, stride: int):
    del top_k
    matched, _ = _query_matches(a, b, stride)
    return _finite_or_nan(1.0 - jnp.sum(matched) / matched.shape[0], a, b)


def _unmatched_far(a, b, top_k: int, stride: int):
    # matched patches at their pair distance, unmatched ones at their NN distance: a matched
    # pair's distance *is* the query's NN distance, so no matching is needed (stride is moot)
    del stride
    af, bf = _flat(a), _flat(b)
    nn_ab, _ = _nn(af, bf, both=False, block=a.shape[1])
    d = _nn_dist(af, bf, nn_ab)
    return _finite_or_nan(_top_k_mean(d, jnp.ones(d.shape, bool), top_k), a, b)


def _aligned_l2(a, b, top_k: int, stride: int):
    del stride
    d = jnp.sqrt(jnp.sum(jnp.square(_flat(a) - _flat(b)), axis=-1))
    return _finite_or_nan(_top_k_mean(d, jnp.ones(d.shape, bool), top_k), a, b)


_PAIR_COSTS = {"paper": _paper, "match_fraction": _match_fraction,
               "unmatched_far": _unmatched_far, "aligned_l2": _aligned_l2}


def _public(cost: str, doc: str):
    f = jax.jit(_PAIR_COSTS[cost], static_argnames=("top_k", "stride"))

    def pair_cost(a: jax.Array, b: jax.Array, top_k: int, stride: int = 1) -> jax.Array:
        _check_pair(a, b)
        _check_top_k(top_k, a.shape[0] * a.shape[1])
        _check_stride(stride, shape=a.shape)
        return f(a, b, top_k=int(top_k), stride=int(stride))

    pair_cost.__name__ = pair_cost.__qualname__ = {"paper": "patch_distance"}.get(cost, f"{cost}_distance")
    pair_cost.__doc__ = doc + """

    a, b: latent maps (h, w, c), a the query; top_k in [1, h*w]; stride: seed grid of the
    reciprocal matching (1 = every patch, exact mutual-NN set). Returns a float scalar, NaN if
    an input is non-finite. Jitted (top_k and stride static); vmap-able, callable in a jit."""
    return pair_cost


patch_distance = _public("paper", """The paper's VCM cost D(a, b): mean Euclidean distance of the
    top_k most distant mutually matched pairs (the mean over all matched pairs when fewer than
    top_k match). If no pair matches (possible only with stride > 1; with stride 1 the globally
    closest pair is always mutual) it is the top_k mean of all query patches' NN distances, the
    "unmatched_far" value.""")
match_fraction_distance = _public("match_fraction", """1 - (mutual matches) / (query patches), in
    [0, 1]; top_k is unused. With stride s > 1 at most one match per seed is found, so the
    fraction is at most (seeds) / (h w).""")
unmatched_far_distance = _public("unmatched_far", """Top_k mean of the largest per-query-patch
    distances, matched patches at their pair distance, unmatched ones at their nearest-neighbour
    distance. A reciprocal pair's distance is its query's NN distance, so this is the top_k mean
    of NN distances, computed without matching (stride has no effect).""")
aligned_l2_distance = _public("aligned_l2", """Index-aligned per-patch L2 (patch i of a against
    patch i of b), top_k mean of the largest: the "w/o fast reciprocal matching" ablation.""")

_PUBLIC_COSTS = {"paper": patch_distance, "match_fraction": match_fraction_distance,
                 "unmatched_far": unmatched_far_distance, "aligned_l2": aligned_l2_distance}


def pair_cost_fn(cost: str) -> Callable[..., jax.Array]:
    """The per-pair cost `f(a, b, top_k, stride=1) -> scalar` named `cost` (one of config.COSTS)."""
    _check_cost(cost)
    return _PUBLIC_COSTS[cost]


# ---------------------------------------------------------------- novelty against a database
def default_pair_batch(cost: str, h: int, w: int, c: int, backend: str | None = None) -> int:
    """How many (query, entry) pairs `novelty` processes at once by default: on CPU, as many
    distance matrices as fit in CPU_PAIR_BATCH_BYTES (2 MiB: they stay in cache; measured 2-3x
    faster per pair than one big batch); on accelerators, as many as fit in PAIR_BATCH_BYTES."""
    backend = backend or jax.default_backend()
    per_pair = 4 * (h * w * c if cost == "aligned_l2" else (h * w) ** 2)
    budget = CPU_PAIR_BATCH_BYTES if backend == "cpu" else PAIR_BATCH_BYTES
    return max(1, budget // per_pair)


@partial(jax.jit, static_argnames=("top_k", "cost", "stride", "pair_batch"))
def _novelty_reference(pred, database, valid, top_k: int, cost: str, stride: int, pair_batch: int):
    """The per-pair kernel: every (candidate, entry) pair through `_PAIR_COSTS` (direct-difference
    distance matrix, hierarchical argmins), `pair_batch` pairs at a time."""
    lead = pred.shape[:-3]
    M = database.shape[0]
    q = pred.reshape((-1,) + pred.shape[-3:])
    N = q.shape[0]
    f = _PAIR_COSTS[cost]

    def one(idx):  # pair idx = candidate * M + entry
        return f(q[idx // M], database[idx % M], top_k, stride)

    pairs = jnp.arange(N * M, dtype=jnp.int32)
    if pair_batch >= N * M:
        costs = jax.vmap(one)(pairs)
    else:
        costs = lax.map(one, pairs, batch_size=pair_batch)
    costs = jnp.where(valid[None, :], costs.reshape(N, M), jnp.inf)
    return jnp.min(costs, axis=1).reshape(lead)



# ---------------------------------------------------------------- fast novelty (GEMM + hierarchical argmin)
class PreparedDatabase(NamedTuple):
    """Database-side tensors of `novelty`, computed once per database state (`prepare_database`)
    and shared by every candidate and every CEM iteration of a guided step. A pytree of arrays."""

    entries: jax.Array  # (M, h, w, c) the raw entries (exact NN distances are taken from these)
    row_b: jax.Array  # (M*Q, c+1) [|b_j - mu|^2, b_j - mu]: query -> entry search, as one GEMM
    col_b: jax.Array  # (M*Q, c+1) [1, b_j - mu]: entry -> query search
    mu: jax.Array  # (c,) rounded mean of the valid entries (shrinks |a|^2, |b|^2: less cancellation)
    finite: jax.Array  # (M,) bool: entry is all-finite
    valid: jax.Array  # (M,) bool


@jax.jit
def _prepare_database(database, valid):
    M, h, w, c = database.shape
    flat = database.reshape(M, h * w, c)
    ok = valid[:, None, None] & jnp.isfinite(flat)
    cnt = jnp.maximum(jnp.sum(valid) * (h * w), 1).astype(flat.dtype)
    # rounded to an integer: removes a large common offset, keeps integer-valued maps integer
    # (exact GEMMs, exact ties)
    mu = jnp.round(jnp.sum(jnp.where(ok, flat, 0.0), axis=(0, 1)) / cnt)
    bc = (flat - mu).reshape(M * h * w, c)
    bb = jnp.sum(bc * bc, axis=-1, keepdims=True)
    return PreparedDatabase(entries=database, row_b=jnp.concatenate([bb, bc], -1),
                            col_b=jnp.concatenate([jnp.ones_like(bb), bc], -1), mu=mu,
                            finite=jnp.all(jnp.isfinite(flat), axis=(1, 2)), valid=valid)


def _check_valid_mask(database, valid) -> None:
    M = database.shape[0]
    if M < 1:
        raise ValueError("database needs at least one entry (mark unused slots invalid instead)")
    if jnp.shape(valid) != (M,) or jnp.result_type(valid) != jnp.bool_:
        raise ValueError(f"valid must be a ({M},) bool mask over database entries, got "
                         f"shape {jnp.shape(valid)} dtype {jnp.result_type(valid)}")


def prepare_database(database: jax.Array, valid: jax.Array) -> PreparedDatabase:
    """The database-side tensors of `novelty` (M, h, w, c) + valid (M,) bool, once per guided
    step; pass the result to `novelty_prepared` for every batch of candidates. Jitted."""
    if jnp.ndim(database) != 4:
        raise ValueError(f"database must be (M, h, w, c), got shape {jnp.shape(database)}")
    _check_valid_mask(database, valid)
    return _prepare_database(database, valid)


def _argmin_axis1(x: jax.Array, block: int) -> jax.Array:
    """First (lowest-index) argmin of a materialised (B, n, L) array along axis 1, from two
    vertical min-reductions (no select pass over x): per block of `block` consecutive rows the
    block minimum, and per in-block offset the minimum over blocks. If only one block attains a
    column's minimum, the first offset attaining it among the offset minima is its offset in that
    block (exact); columns with ties across blocks take the full first-equal pass, which runs
    only if x has such a column (`lax.cond`; under an outer vmap both branches run)."""
    B, n, L = x.shape
    if block <= 1 or n % block or n == block:
        return _first_equal(x, jnp.min(x, axis=1, keepdims=True), 1)
    nb = n // block
    x4 = x.reshape(B, nb, block, L)
    bmin, tmin = jnp.min(x4, axis=2), jnp.min(x4, axis=1)  # (B, nb, L), (B, block, L)
    bmin, tmin = lax.optimization_barrier((bmin, tmin))  # two reductions, not re-fused into users
    m = jnp.min(bmin, axis=1, keepdims=True)
    fast = _first_equal(bmin, m, 1) * block + _first_equal(tmin, m, 1)
    ambiguous = jnp.sum(bmin == m, axis=1) > 1
    return lax.cond(jnp.any(ambiguous), lambda: jnp.where(ambiguous, _first_equal(x, m, 1), fast),
                    lambda: fast)


def _tile_operands(q, a, pdb: PreparedDatabase, e0, E: int):
    """The query -> entry score array of nc queries q (nc, P, c) (a: the same, centred) against
    entries e0 .. e0+E-1, laid out (E, Q, nc*P) so that the search is a reduction over a major
    axis (vectorised): s_row = |b_j|^2 - 2 a_i.b_j (|a_i|^2 is constant along the search); also
    |a_i|^2 (nc*P, 1) and which pairs are finite (nc, E)."""
    Q = pdb.entries.shape[1] * pdb.entries.shape[2]
    nc, P, c = q.shape
    brow = lax.dynamic_slice_in_dim(pdb.row_b, e0 * Q, E * Q)  # (E*Q, c+1)
    arow = jnp.concatenate([jnp.ones((nc * P, 1), a.dtype), -2.0 * a.reshape(nc * P, c)], -1)
    s_row = lax.dot_general(brow, arow, (((1,), (1,)), ((), ())),
                            precision=lax.Precision.HIGHEST).reshape(E, Q, nc * P)
    ok = lax.dynamic_slice_in_dim(pdb.finite, e0, E)[None, :] & jnp.all(jnp.isfinite(q), axis=(1, 2))[:, None]
    af = a.reshape(nc * P, c)
    return s_row, jnp.sum(af * af, axis=-1, keepdims=True), ok


def _tile_nn_dists(q, a, pdb: PreparedDatabase, e0, E: int):
    """unmatched_far's per-query-patch NN distances (nc, E, P) of a tile, and its finite pairs
    (nc, E). Only the distances are needed, not which patch is the neighbour: |a_i - b_nn|^2 =
    |a_i|^2 + min_j s_row, one min-reduction instead of an argmin's two + a gather and an exact
    recompute. Centred, so the cancellation error is small (~sqrt(eps) |a| at 0);
    `_novelty_prepared` re-scores the best entry exactly."""
    nc, P, _ = q.shape
    s_row, aa, ok = _tile_operands(q, a, pdb, e0, E)
    nn_d = jnp.sqrt(jnp.maximum(aa[:, 0] + jnp.min(s_row, axis=1), 0.0))  # (E, nc*P)
    return nn_d.reshape(E, nc, P).transpose(1, 0, 2), ok


def _top_k_means(d, k: int):
    """`_top_k_mean` of every row of d (..., P), all rows in one batched bisection."""
    flat = d.reshape(-1, d.shape[-1])
    out = jax.vmap(lambda v: _top_k_mean(v, jnp.ones(v.shape, bool), k))(flat)
    return out.reshape(d.shape[:-1])


def _tile(q, a, pdb: PreparedDatabase, e0, E: int, top_k: int, cost: str, stride: int):
    """Costs (nc, E) of nc queries q (nc, P, c) (a: the same, centred) against entries
    e0 .. e0+E-1: both nearest-neighbour searches as GEMMs over all E entries at once."""
    _, h, w, c = pdb.entries.shape
    nc = q.shape[0]
    P = Q = h * w
    if cost == "unmatched_far":
        nn_d, ok = _tile_nn_dists(q, a, pdb, e0, E)
        return jnp.where(ok, _top_k_means(nn_d, top_k), jnp.nan).astype(q.dtype)
    s_row, aa, ok = _tile_operands(q, a, pdb, e0, E)
    af = a.reshape(nc * P, c)
    bcol = lax.dynamic_slice_in_dim(pdb.col_b, e0 * Q, E * Q)
    # entry -> query: argmin_i |a_i|^2 - 2 a_i.b_j (|b_j|^2 is constant), laid out (nc, P, E*Q)
    acol = jnp.concatenate([aa, -2.0 * af], -1)
    nn_ab = jnp.minimum(_argmin_axis1(s_row, w), Q - 1).reshape(E, nc, P).transpose(1, 0, 2)
    s_col = lax.dot_general(acol, bcol, (((1,), (1,)), ((), ())),
                            precision=lax.Precision.HIGHEST).reshape(nc, P, E * Q)
    nn_ba = jnp.minimum(_argmin_axis1(s_col, w), P - 1).reshape(nc, E, Q)
    ent = lax.dynamic_slice_in_dim(pdb.entries, e0, E).reshape(E, Q, c)

    def pair(qn, nab, nba, e):
        if cost == "paper":
            nn_d = jnp.sqrt(jnp.sum(jnp.square(qn - e[nab]), axis=-1))
        if stride == 1:
            matched = nba[nab] == jnp.arange(P, dtype=jnp.int32)
        else:
            xy1, _, conv = _hop(nab, nba, _seeds(h, w, stride), 10)
            matched = jnp.zeros((P,), bool).at[xy1].max(conv)
        if cost == "match_fraction":
            return 1.0 - jnp.sum(matched) / P
        return _paper_from(matched, nn_d, top_k)

    res = jax.vmap(jax.vmap(pair, (None, 0, 0, 0)), (0, 0, 0, None))(q, nn_ab, nn_ba, ent)
    return jnp.where(ok, res, jnp.nan).astype(q.dtype)


def _aligned_l2_all(q, pdb: PreparedDatabase, top_k: int):
    M, h, w, c = pdb.entries.shape
    ent = pdb.entries.reshape(M, h * w, c)
    d = jnp.sqrt(jnp.sum(jnp.square(q[:, None] - ent[None]), axis=-1))  # (N, M, P)
    ok = jnp.all(jnp.isfinite(q), axis=(1, 2))[:, None] & pdb.finite[None, :]
    return jnp.where(ok, _top_k_means(d, top_k), jnp.nan).astype(q.dtype)


def _tile_shape(N: int, M: int, pair_batch: int) -> tuple[int, int]:
    """(candidates, entries) per tile: whole entries first, so the GEMMs are wide."""
    E = max(1, min(M, pair_batch))
    return max(1, min(N, pair_batch // E)), E


# The kernel `novelty` takes for each cost under kernel="auto": the GEMM path (`_tile`) for
# "unmatched_far" and "aligned_l2"; "paper" and "match_fraction" keep the per-pair
# direct-difference kernel (`_novelty_reference`), which measured faster for them on the idle
# 2-core Intel Xeon VM (match_fraction 88.0 vs 100.1 ms, paper 106.3 vs 117.1 ms at the cpu
# preset's shape; docs/performance.md). On the H100 the GEMM path is faster only for
# match_fraction (5.9 vs 7.5 ms): pass kernel="gemm" there.
GEMM_BY_DEFAULT = ("unmatched_far", "aligned_l2")
_KERNEL_GEMM = {"auto": None, "gemm": True, "direct": False}  # kernel= -> the gemm flag of `_novelty`
assert set(_KERNEL_GEMM) == set(MATCHING_KERNELS)


def _use_gemm(cost: str, gemm: bool | None) -> bool:
    return cost in GEMM_BY_DEFAULT if gemm is None else gemm


def _check_kernel(kernel: str) -> bool | None:
    if kernel not in _KERNEL_GEMM:
        raise ValueError(f"kernel must be one of {tuple(_KERNEL_GEMM)}, got {kernel!r}")
    return _KERNEL_GEMM[kernel]


def _novelty_prepared(pred, pdb: PreparedDatabase, top_k: int, cost: str, stride: int, pair_batch: int,
                      gemm: bool | None = None):
    lead = pred.shape[:-3]
    M, h, w, c = pdb.entries.shape
    if not _use_gemm(cost, gemm):
        return _novelty_reference(pred, pdb.entries, pdb.valid, top_k, cost, stride, pair_batch)
    q = pred.reshape((-1, h * w, c))
    N = q.shape[0]
    if cost == "aligned_l2":
        costs = _aligned_l2_all(q, pdb, top_k)
    else:
        nc, E = _tile_shape(N, M, pair_batch)
        n_ch, n_cb = -(-M // E), -(-N // nc)
        if n_ch * E != M:  # pad with copies of entry 0 (finite, sliced off below)
            pad = n_ch * E - M
            pdb = pdb._replace(
                entries=jnp.concatenate([pdb.entries, jnp.repeat(pdb.entries[:1], pad, 0)]),
                row_b=jnp.concatenate([pdb.row_b, jnp.repeat(pdb.row_b[: h * w], pad, 0)]),
                col_b=jnp.concatenate([pdb.col_b, jnp.repeat(pdb.col_b[: h * w], pad, 0)]),
                finite=jnp.concatenate([pdb.finite, jnp.repeat(pdb.finite[:1], pad, 0)]))
        qp = jnp.concatenate([q, jnp.repeat(q[:1], n_cb * nc - N, 0)]) if n_cb * nc != N else q
        qc = (qp - pdb.mu).reshape(n_cb, nc, h * w, c)
        qp = qp.reshape(n_cb, nc, h * w, c)

        def untile(x):  # (n_cb*n_ch, nc, E, ...) -> (N, M, ...)
            x = x.reshape(n_cb, n_ch, nc, E, *x.shape[3:]).swapaxes(1, 2)
            return x.reshape(n_cb * nc, n_ch * E, *x.shape[4:])[:N, :M]

        tile_ids = jnp.arange(n_cb * n_ch, dtype=jnp.int32)  # tile t = candidate block * n_ch + entry chunk
        if cost == "unmatched_far":
            # the tiles give NN distances only; the top-k means of all N x M pairs are then one
            # batched bisection, not one small 31-round loop per tile (512 tiles at the cpu
            # preset's sizes; 0.972x the time on the 2-core Intel Xeon VM, docs/performance.md)
            d, ok = lax.map(lambda t: _tile_nn_dists(qp[t // n_ch], qc[t // n_ch], pdb, t % n_ch * E, E), tile_ids)
            costs = jnp.where(untile(ok), _top_k_means(untile(d), top_k), jnp.nan).astype(q.dtype)
        else:
            costs = untile(lax.map(lambda t: _tile(qp[t // n_ch], qc[t // n_ch], pdb, t % n_ch * E, E,
                                                   top_k, cost, stride), tile_ids))
    costs = jnp.where(pdb.valid[None, :], costs, jnp.inf)
    best = jnp.min(costs, axis=1)
    if cost == "unmatched_far":
        # `_tile` takes unmatched_far's NN distances from the GEMM's minima, which cancellation
        # puts ~sqrt(eps) |a| off near 0 (a map against itself scores ~2e-3, not 0): re-score
        # each candidate's best entry with the exact per-pair kernel (N pairs, not N*M)
        arg = jnp.argmin(costs, axis=1)
        exact = jax.vmap(lambda a, b: _unmatched_far(a, b, top_k, 1))(pred.reshape((-1, h, w, c)), pdb.entries[arg])
        best = jnp.where(jnp.isfinite(best), exact, best)  # keep +inf (nothing valid) and NaN
    return best.reshape(lead)


@partial(jax.jit, static_argnames=("top_k", "cost", "stride", "pair_batch", "gemm"))
def _novelty(pred, database, valid, top_k: int, cost: str, stride: int, pair_batch: int,
             gemm: bool | None = None):
    """`novelty` after its checks; gemm=None: the faster path for this cost (GEMM_BY_DEFAULT),
    True / False forces the GEMM path (`_tile`) / the per-pair kernel (`_novelty_reference`)."""
    if not _use_gemm(cost, gemm):
        return _novelty_reference(pred, database, valid, top_k, cost, stride, pair_batch)
    return _novelty_prepared(pred, _prepare_database(database, valid), top_k, cost, stride, pair_batch, True)


_novelty_prepared_jit = jax.jit(_novelty_prepared, static_argnames=("top_k", "cost", "stride", "pair_batch", "gemm"))


def novelty(pred: jax.Array, database: jax.Array, valid: jax.Array, top_k: int,
            cost: str = "paper", stride: int = 1, pair_batch: int | None = None,
            kernel: str = "auto") -> jax.Array:
    """Novelty n(pred) = min over valid database entries of the pair cost D(pred, entry).

    pred (..., h, w, c) with any leading candidate axes; database (M, h, w, c); valid (M,) bool.
    Returns shape pred.shape[:-3]: +inf where no entry is valid, NaN where pred (or a valid
    entry) is non-finite. All candidate x entry pairs are one computation, taken `pair_batch`
    pairs at a time (`lax.map`; default `default_pair_batch`) to bound memory.
    Jitted (top_k, cost, stride, pair_batch static); callable inside an outer jit.

    Two kernels, same values (tests/test_matching.py checks them against each other and numpy),
    chosen by `kernel` ("gemm", "direct", or "auto": GEMM for the costs in GEMM_BY_DEFAULT,
    "unmatched_far" and "aligned_l2"). The GEMM path: both nearest-neighbour searches of a
    candidate against a tile of entries as GEMMs over [|b|^2, b] / [|a|^2, a] (database side
    precomputed once, `prepare_database`), lowest-index argmins from two vertical block-min
    reductions ("unmatched_far": NN distances from the GEMM's minima, no argmin, each
    candidate's best entry re-scored exactly). "direct" is the per-pair direct-difference kernel
    (`_novelty_reference`), measured faster for "paper" and "match_fraction" on the 2-core CPU.
    """
    _check_cost(cost)
    gemm = _check_kernel(kernel)
    if jnp.ndim(pred) < 3:
        raise ValueError(f"pred must be (..., h, w, c), got shape {jnp.shape(pred)}")
    if jnp.ndim(database) != 4 or database.shape[1:] != pred.shape[-3:]:
        raise ValueError(f"database must be (M, {', '.join(map(str, pred.shape[-3:]))}) to match pred "
                         f"{pred.shape}, got {jnp.shape(database)}")
    if int(np.prod(pred.shape[:-3], dtype=np.int64)) < 1:
        raise ValueError(f"pred holds no candidate: shape {pred.shape}")
    _check_valid_mask(database, valid)
    M = database.shape[0]
    h, w, c = database.shape[1:]
    _check_top_k(top_k, h * w)
    _check_stride(stride, shape=(h, w))
    n_pairs = int(np.prod(pred.shape[:-3], dtype=np.int64)) * M
    if pair_batch is None:
        pair_batch = default_pair_batch(cost, h, w, c)
    elif not (isinstance(pair_batch, (int, np.integer)) and pair_batch >= 1):
        raise ValueError(f"pair_batch must be an int >= 1 or None, got {pair_batch!r}")
    return _novelty(pred, database, valid, int(top_k), cost, int(stride), int(min(pair_batch, n_pairs)), gemm)


def novelty_prepared(pred: jax.Array, prepared: PreparedDatabase, top_k: int, cost: str = "paper",
                     stride: int = 1, pair_batch: int | None = None, kernel: str = "auto") -> jax.Array:
    """`novelty` against a `prepare_database` result: the same values, with the database-side
    work (centring, norms, the GEMM operands, finiteness) done once for all calls that share
    the database state (e.g. every CEM iteration of one guided step). Callable inside a jit."""
    _check_cost(cost)
    gemm = _check_kernel(kernel)
    M, h, w, c = prepared.entries.shape
    if jnp.ndim(pred) < 3 or pred.shape[-3:] != (h, w, c):
        raise ValueError(f"pred must be (..., {h}, {w}, {c}) to match the database, got shape {jnp.shape(pred)}")
    n = int(np.prod(pred.shape[:-3], dtype=np.int64))
    if n < 1:
        raise ValueError(f"pred holds no candidate: shape {pred.shape}")
    _check_top_k(top_k, h * w)
    _check_stride(stride, shape=(h, w))
    if pair_batch is None:
        pair_batch = default_pair_batch(cost, h, w, c)
    elif not (isinstance(pair_batch, (int, np.integer)) and pair_batch >= 1):
        raise ValueError(f"pair_batch must be an int >= 1 or None, got {pair_batch!r}")
    return _novelty_prepared_jit(pred, prepared, int(top_k), cost, int(stride), int(min(pair_batch, n * M)), gemm)
