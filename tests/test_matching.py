"""matching against brute-force numpy references written here (float64, full distance matrices)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vanderer_jax import matching
from vanderer_jax.config import COSTS


# ---------------------------------------------------------------- numpy references
def np_sqd(a, b):
    a, b = a.reshape(-1, a.shape[-1]).astype(np.float64), b.reshape(-1, b.shape[-1]).astype(np.float64)
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def np_nn(a, b):
    d = np_sqd(a, b)
    return d.argmin(1), d.argmin(0), np.sqrt(d)  # np.argmin: lowest index on ties


def np_mutual(a, b):
    """The set of all mutual nearest-neighbour pairs, sorted by idx_a."""
    nab, nba, _ = np_nn(a, b)
    return [(i, int(nab[i])) for i in range(len(nab)) if nba[nab[i]] == i]


def np_fast_nn(a, b, stride, max_iter=10):
    """Direct transcription of MASt3R's fast_reciprocal_NNs (brute-force NN instead of a KDTree)."""
    H, W, _ = a.shape
    nab, nba, _ = np_nn(a, b)
    y1, x1 = np.mgrid[stride // 2:H:stride, stride // 2:W:stride].reshape(2, -1)
    xy1 = np.unique(x1 + W * y1)
    xy2 = np.full_like(xy1, -1)
    old1, old2 = xy1.copy(), xy2.copy()
    notyet = np.ones(len(xy1), bool)
    it = 0
    while notyet.any():
        xy2[notyet] = nab[xy1[notyet]]
        notyet &= old2 != xy2
        xy1[notyet] = nba[xy2[notyet]]
        notyet &= old1 != xy1
        it += 1
        if it >= max_iter:
            break
        old2[:] = xy2
        old1[:] = xy1
    conv = ~notyet
    return sorted(set(zip(xy1[conv].tolist(), xy2[conv].tolist()))), len(xy1)


def np_top_mean(v, k):
    v = np.sort(np.asarray(v, np.float64))[::-1]
    return v[:k].mean()


def np_cost(cost, a, b, k, stride=1):
    """Literal transcriptions of the four costs."""
    P = a.shape[0] * a.shape[1]
    pairs = np_mutual(a, b) if stride == 1 else np_fast_nn(a, b, stride)[0]
    nab, _, dist = np_nn(a, b)
    if cost == "paper":
        if not pairs:
            return np_top_mean(dist[np.arange(P), nab], k)
        return np_top_mean([dist[i, j] for i, j in pairs], k)
    if cost == "match_fraction":
        return 1 - len(pairs) / P
    if cost == "unmatched_far":
        matched = dict(pairs)
        return np_top_mean([dist[i, matched[i]] if i in matched else dist[i, nab[i]] for i in range(P)], k)
    if cost == "aligned_l2":
        fa, fb = a.reshape(P, -1).astype(np.float64), b.reshape(P, -1).astype(np.float64)
        return np_top_mean(np.sqrt(((fa - fb) ** 2).sum(-1)), k)
    raise AssertionError(cost)


def rand_maps(seed, h, w, c, n=2, integer=False):
    r = np.random.default_rng(seed)
    if integer:  # exact in float32, with many exact ties: checks lowest-index tie-breaking
        return [r.integers(0, 3, (h, w, c)).astype(np.float32) for _ in range(n)]
    return [r.standard_normal((h, w, c)).astype(np.float32) for _ in range(n)]


def got_pairs(idx_a, idx_b, valid):
    idx_a, idx_b, valid = map(np.asarray, (idx_a, idx_b, valid))
    n = int(valid.sum())
    assert valid[:n].all() and not valid[n:].any(), "valid pairs must come first"
    assert (idx_a[n:] == -1).all() and (idx_b[n:] == -1).all()
    assert (np.diff(idx_a[:n]) > 0).all(), "pairs must be unique and sorted by idx_a"
    return list(zip(idx_a[:n].tolist(), idx_b[:n].tolist()))


SIZES = [(4, 4, 3), (16, 16, 8), (8, 12, 5), (6, 6, 20)]  # c = 20: the matmul path


# ---------------------------------------------------------------- distances
def test_pairwise_sq_dists():
    a, b = rand_maps(0, 16, 16, 6)
    a, b = a.reshape(-1, 6), b.reshape(-1, 6)
    d = matching.pairwise_sq_dists(a, b)
    assert d.shape == (256, 256)
    np.testing.assert_allclose(d, np_sqd(a, b), atol=1e-5)
    self = matching.pairwise_sq_dists(a + 100.0, a + 100.0)  # large offset: heavy cancellation
    assert float(self.min()) >= 0.0
    batched = matching.pairwise_sq_dists(jnp.stack([a, b]), jnp.stack([b, a]))
    np.testing.assert_allclose(batched[1], np_sqd(b, a), atol=1e-5)
    with pytest.raises(ValueError, match="one C"):
        matching.pairwise_sq_dists(a, b[:, :3])


@pytest.mark.parametrize("block", [0, 4, 6])
def test_first_argmin_is_numpy_argmin(block):
    r = np.random.default_rng(block)
    for d in (r.random((24, 24)), r.integers(0, 3, (24, 24)), np.zeros((24, 24))):  # ties: lowest index
        d = d.astype(np.float32)
        for axis in (0, 1):
            got = jax.jit(matching._first_argmin, static_argnums=(1, 2))(d, axis, block)
            np.testing.assert_array_equal(got, d.argmin(axis))


# ---------------------------------------------------------------- reciprocal matching
@pytest.mark.parametrize("h,w,c", SIZES)
@pytest.mark.parametrize("stride", [1, 2, 4])
@pytest.mark.parametrize("integer", [False, True])
def test_reciprocal_nn_matches_numpy(h, w, c, stride, integer):
    a, b = rand_maps(h * 100 + c * 10 + stride, h, w, c, integer=integer)
    idx_a, idx_b, valid = matching.reciprocal_nn(a, b, stride)
    want, n_seeds = np_fast_nn(a, b, stride)
    assert idx_a.shape == idx_b.shape == valid.shape == (n_seeds,)
    pairs = got_pairs(idx_a, idx_b, valid)
    assert pairs == want
    nab, nba, _ = np_nn(a, b)
    for i, j in pairs:  # every converged pair is mutual
        assert nab[i] == j and nba[j] == i
    if stride == 1:
        assert pairs == np_mutual(a, b)


@pytest.mark.parametrize("h,w,c,integer", [(4, 4, 3, True), (8, 8, 5, False), (16, 16, 8, True)])
def test_direct_mutual_equals_hopping_at_stride_1(h, w, c, integer):
    a, b = rand_maps(7 + c, h, w, c, integer=integer)
    nn_ab, matched = matching.mutual_nn(a, b)
    direct = [(i, int(nn_ab[i])) for i in np.flatnonzero(np.asarray(matched))]
    assert direct == got_pairs(*matching.reciprocal_nn(a, b, 1))
    # and the costs' internal path (direct for stride 1) agrees with the hop loop run at stride 1
    m1, _ = jax.jit(matching._query_matches, static_argnums=2)(a, b, 1)

    @jax.jit
    def hop(a, b):
        return matching._hop(*matching._nn(a.reshape(-1, c), b.reshape(-1, c)), matching._seeds(h, w, 1), 10)

    hop_idx, _, conv = hop(a, b)
    m_hop = np.zeros(h * w, bool)
    m_hop[np.asarray(hop_idx)[np.asarray(conv)]] = True
    np.testing.assert_array_equal(m1, m_hop)


def test_max_iter_limits_hopping():
    a, b = rand_maps(3, 16, 16, 3)
    for it in (1, 2):
        want, _ = np_fast_nn(a, b, 2, max_iter=it)
        assert got_pairs(*matching.reciprocal_nn(a, b, 2, max_iter=it)) == want
    assert len(np_fast_nn(a, b, 2, 1)[0]) <= len(np_fast_nn(a, b, 2, 10)[0])


def _chain_maps():
    """1-d features on a 3x4 map, one seed (stride 3 -> patch 5): the seed's hops walk a chain of
    ever closer points and have not converged after 10 rounds."""
    gaps = 30.0 - np.arange(22)
    pos = np.concatenate([[0.0], np.cumsum(gaps)])[:22]  # chain: a0 b1 a2 b3 ... a20 b21
    a_idx = [5] + [i for i in range(12) if i != 5][:10]  # seed first, then 10 more a patches
    a, b = np.full(12, -1e4), np.full(12, 1e5)  # the spare a and b patches are far away
    a[a_idx] = pos[0::2]
    b[:11] = pos[1::2]
    return a.reshape(3, 4, 1).astype(np.float32), b.reshape(3, 4, 1).astype(np.float32)


def test_no_converged_seed_and_paper_fallback():
    a, b = _chain_maps()
    assert np_fast_nn(a, b, 3)[0] == []
    assert not np.asarray(matching.reciprocal_nn(a, b, 3)[2]).any()
    assert len(np_fast_nn(a, b, 3, max_iter=11)[0]) == 1  # one more round would converge
    got = matching.patch_distance(a, b, 4, stride=3)
    np.testing.assert_allclose(got, np_cost("paper", a, b, 4, stride=3), rtol=1e-5)
    np.testing.assert_allclose(got, matching.unmatched_far_distance(a, b, 4, stride=3), rtol=1e-6)
    assert float(matching.match_fraction_distance(a, b, 4, stride=3)) == 1.0


def test_reciprocal_nn_argument_errors():
    a, b = rand_maps(0, 4, 4, 3)
    with pytest.raises(ValueError, match=r"latent map \(h, w, c\)"):
        matching.reciprocal_nn(a.reshape(16, 3), b)
    with pytest.raises(ValueError, match="one shape"):
        matching.reciprocal_nn(a, b[:2])
    with pytest.raises(ValueError, match="stride"):
        matching.reciprocal_nn(a, b, 0)
    with pytest.raises(ValueError, match="no seed"):
        matching.reciprocal_nn(a, b, 10)


# ---------------------------------------------------------------- per-pair costs
@pytest.mark.parametrize("cost", COSTS)
@pytest.mark.parametrize("h,w,c,stride,k,integer", [
    (4, 4, 3, 1, 5, True), (16, 16, 4, 1, 82, False), (16, 16, 8, 4, 82, False),
    (16, 16, 4, 2, 256, True), (8, 12, 4, 1, 1, False)])
def test_costs_match_numpy(cost, h, w, c, stride, k, integer):
    a, b = rand_maps(h + c + stride + k, h, w, c, integer=integer)
    f = matching.pair_cost_fn(cost)
    got = f(a, b, k, stride=stride)
    assert got.shape == () and got.dtype == jnp.float32
    np.testing.assert_allclose(got, np_cost(cost, a, b, k, stride), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("cost", COSTS)
def test_costs_jit_vmap_and_nonfinite(cost):
    f = matching.pair_cost_fn(cost)
    a = np.stack(rand_maps(1, 8, 8, 4, n=4))
    b = np.stack(rand_maps(2, 8, 8, 4, n=4))
    a[2, 3, 3, 1] = np.nan  # a broken prediction
    b[3, 0, 0, 0] = np.inf  # a broken entry
    vm = np.asarray(jax.jit(jax.vmap(lambda x, y: f(x, y, 10, 2)))(a, b))
    np.testing.assert_allclose(vm[:2], [np_cost(cost, a[i], b[i], 10, 2) for i in range(2)], rtol=1e-5)
    assert np.isnan(vm[2:]).all()


def test_cost_argument_errors():
    a, b = rand_maps(0, 4, 4, 3)
    with pytest.raises(ValueError, match="cost must be one of"):
        matching.pair_cost_fn("cosine")
    with pytest.raises(ValueError, match=r"top_k must be an int in \[1, 16\]"):
        matching.patch_distance(a, b, 17)
    with pytest.raises(ValueError, match="top_k"):
        matching.patch_distance(a, b, 0)


# hypothesis: one map shape (one compilation), small integer values (exact, ties everywhere)
_maps = hnp.arrays(np.float32, (4, 4, 3), elements=st.integers(-2, 2).map(float))


@settings(max_examples=30, deadline=None)
@given(a=_maps, b=_maps)
def test_property_self_distance_is_minimal(a, b):
    k = 6  # static under jit: one value, one compilation per cost
    for cost in COSTS:
        f = matching.pair_cost_fn(cost)
        self_d, other = float(f(a, a, k)), float(f(a, b, k))
        assert self_d <= other + 1e-6, cost
        if cost != "match_fraction":  # duplicate patches of a leave some patches unmatched
            assert self_d == 0.0, cost
    assert 0.0 <= float(matching.match_fraction_distance(a, b, k)) <= 1.0


@settings(max_examples=30, deadline=None)
@given(a=_maps, b=_maps)
def test_property_stride1_is_all_mutual_pairs(a, b):
    assert got_pairs(*matching.reciprocal_nn(a, b, 1)) == np_mutual(a, b)
    assert got_pairs(*matching.reciprocal_nn(a, b, 2)) == np_fast_nn(a, b, 2)[0]


# ---------------------------------------------------------------- novelty
def np_novelty(cost, pred, db, valid, k, stride=1):
    lead = pred.shape[:-3]
    q = pred.reshape((-1,) + pred.shape[-3:])
    out = np.full(len(q), np.inf)
    for n in range(len(q)):
        for m in range(len(db)):
            if valid[m]:
                out[n] = min(out[n], np_cost(cost, q[n], db[m], k, stride))
    return out.reshape(lead)


@pytest.mark.parametrize("cost", COSTS)
@pytest.mark.parametrize("stride", [1, 2])
def test_novelty_matches_numpy_loop(cost, stride):
    r = np.random.default_rng(5)
    pred = r.standard_normal((2, 3, 8, 8, 4)).astype(np.float32)
    db = r.standard_normal((5, 8, 8, 4)).astype(np.float32)
    db[3] = pred[1, 2] + 0.01 * r.standard_normal((8, 8, 4))  # a near-revisit
    valid = np.array([True, False, True, True, False])
    got = matching.novelty(pred, db, valid, 16, cost, stride)
    assert got.shape == (2, 3)
    np.testing.assert_allclose(got, np_novelty(cost, pred, db, valid, 16, stride), rtol=1e-5, atol=1e-6)


def test_novelty_chunking_does_not_change_the_result():
    cost, stride = "paper", 2
    r = np.random.default_rng(6)
    pred = r.standard_normal((3, 8, 8, 4)).astype(np.float32)
    db = r.standard_normal((5, 8, 8, 4)).astype(np.float32)
    valid = np.array([True, False, True, True, True])
    full = matching.novelty(pred, db, valid, 16, cost, stride, pair_batch=1000)  # one vmap
    chunked = matching.novelty(pred, db, valid, 16, cost, stride, pair_batch=4)  # 4 does not divide 15
    np.testing.assert_allclose(chunked, full, rtol=1e-6)


def test_novelty_all_invalid_is_inf_and_single_query():
    pred, *db = rand_maps(9, 4, 4, 3, n=4)
    db = np.stack(db)
    out = matching.novelty(np.stack([pred, pred]), db, np.zeros(3, bool), 4, "match_fraction")
    assert out.shape == (2,) and np.isinf(np.asarray(out)).all() and (np.asarray(out) > 0).all()
    one = matching.novelty(pred, db, np.ones(3, bool), 4)  # no leading axes -> a scalar
    assert one.shape == ()
    np.testing.assert_allclose(one, np_novelty("paper", pred[None], db, np.ones(3, bool), 4)[0], rtol=1e-5)


def test_novelty_nonfinite_pred_is_nan_invalid_garbage_ignored():
    pred, *db = rand_maps(10, 4, 4, 3, n=3)
    db = np.stack(db)
    db[1] = np.nan  # an unused slot holding garbage
    valid = np.array([True, False])
    out = matching.novelty(np.stack([pred, np.full_like(pred, np.nan)]), db, valid, 4, "match_fraction")
    assert np.isfinite(out[0]) and np.isnan(out[1])


def test_novelty_argument_errors():
    pred, *db = rand_maps(0, 4, 4, 3, n=3)
    db = np.stack(db)
    v = np.ones(2, bool)
    with pytest.raises(ValueError, match="cost must be one of"):
        matching.novelty(pred, db, v, 4, cost="l1")
    with pytest.raises(ValueError, match="database must be"):
        matching.novelty(pred, db[:, :2], v, 4)
    with pytest.raises(ValueError, match="bool mask"):
        matching.novelty(pred, db, np.ones(2, np.float32), 4)
    with pytest.raises(ValueError, match="bool mask"):
        matching.novelty(pred, db, np.ones(3, bool), 4)
    with pytest.raises(ValueError, match="pred must be"):
        matching.novelty(pred[0], db, v, 4)
    with pytest.raises(ValueError, match="pair_batch"):
        matching.novelty(pred, db, v, 4, pair_batch=0)


def test_novelty_inside_jit_vmap_and_no_recompilation():
    r = np.random.default_rng(11)
    db = jnp.asarray(r.standard_normal((6, 8, 8, 4)).astype(np.float32))
    valid = jnp.asarray(np.array([1, 1, 0, 1, 0, 1], bool))
    traces = []

    @jax.jit
    def score(pred, db, valid):
        traces.append(1)  # runs only while tracing
        return matching.novelty(pred, db, valid, 16, "match_fraction")

    p1 = jnp.asarray(r.standard_normal((4, 8, 8, 4)).astype(np.float32))
    p2 = jnp.asarray(r.standard_normal((4, 8, 8, 4)).astype(np.float32))
    out1 = score(p1, db, valid)
    np.testing.assert_allclose(out1, matching.novelty(p1, db, valid, 16, "match_fraction"))
    before = matching._novelty._cache_size()
    score(p2, db, valid)
    matching.novelty(p2, db, valid, 16, "match_fraction")
    assert len(traces) == 1
    assert matching._novelty._cache_size() == before
    # vmap over a batch of environments, each with its own database
    dbs, valids = jnp.stack([db, db[::-1]]), jnp.stack([valid, valid[::-1]])
    vm = jax.vmap(lambda p, d, v: matching.novelty(p, d, v, 16, "paper"))(jnp.stack([p1, p2]), dbs, valids)
    np.testing.assert_allclose(vm[1], matching.novelty(p2, dbs[1], valids[1], 16, "paper"), rtol=1e-6)


# ---------------------------------------------------------------- GEMM path == per-pair kernel
@pytest.mark.parametrize("n_blocks_tie", [False, True])
def test_argmin_axis1_is_numpy_argmin(n_blocks_tie):
    r = np.random.default_rng(int(n_blocks_tie))
    x = (r.integers(0, 3, (3, 32, 40)) if n_blocks_tie else r.random((3, 32, 40))).astype(np.float32)
    x[1, :, 5] = 0.0  # a column of ties across every block
    got = jax.jit(matching._argmin_axis1, static_argnums=1)(x, 8)
    np.testing.assert_array_equal(got, x.argmin(1))


@pytest.mark.parametrize("cost", COSTS)
@pytest.mark.parametrize("stride,integer", [(1, False), (1, True), (2, False), (2, True)])
def test_gemm_novelty_equals_reference(cost, stride, integer):
    r = np.random.default_rng(stride + 2 * integer)
    if integer:  # exact, ties everywhere: the cross-block tie fallback runs
        pred = r.integers(0, 3, (5, 8, 8, 4)).astype(np.float32)
        db = r.integers(0, 3, (7, 8, 8, 4)).astype(np.float32)
    else:
        pred = r.standard_normal((5, 8, 8, 4)).astype(np.float32)
        db = r.standard_normal((7, 8, 8, 4)).astype(np.float32)
        db[2] = pred[4] + 0.01 * r.standard_normal((8, 8, 4))
    db[5] = np.nan  # garbage in an unused slot
    valid = np.array([True, True, True, False, True, False, True])
    want = matching.novelty(pred, db, valid, 16, cost, stride, pair_batch=4, kernel="direct")
    for pb in (1, 3, 1000):  # tiles of 1 entry, 3 entries (7 padded to 9), all pairs at once
        got = matching.novelty(pred, db, valid, 16, cost, stride, pair_batch=pb, kernel="gemm")
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    prepared = matching.prepare_database(db, valid)
    for kernel in ("auto", "gemm", "direct"):
        np.testing.assert_allclose(matching.novelty_prepared(pred, prepared, 16, cost, stride, kernel=kernel),
                                   matching.novelty(pred, db, valid, 16, cost, stride, kernel=kernel), rtol=1e-6)
    with pytest.raises(ValueError, match="kernel must be one of"):
        matching.novelty(pred, db, valid, 16, cost, stride, kernel="fast")
    bad = pred.copy()
    bad[1, 0, 0, 0] = np.inf
    out = np.asarray(matching.novelty(bad, db, valid, 16, cost, stride, pair_batch=4, kernel="gemm"))
    assert np.isnan(out[1]) and np.isfinite(out[[0, 2, 3, 4]]).all()


def test_unmatched_far_gemm_minima_against_exact_pairs():
    """The GEMM path takes unmatched_far's NN distances from the GEMM's minima (no argmin, no
    recompute): every pair cost within cancellation error of the exact one (numpy); `novelty`
    re-scores each candidate's best entry exactly, so it equals the exact novelty and a map
    against itself is exactly 0 (36-channel neighbourhood descriptors, as the cpu preset)."""
    r = np.random.default_rng(13)
    lat = r.standard_normal((3, 8, 8, 4)).astype(np.float32)
    dbl = (1.0 + r.standard_normal((6, 8, 8, 4))).astype(np.float32)  # mu = 1: centring at work
    dbl[1] = lat[0]  # an identical revisit
    dbl[4] = lat[2] + 0.01 * r.standard_normal((8, 8, 4))  # a near one
    pred, db = (np.asarray(matching.patch_descriptors(jnp.asarray(x), "neighbourhood")) for x in (lat, dbl))
    valid = np.array([True, True, True, False, True, True])
    pdb = matching.prepare_database(db, valid)
    q = jnp.asarray(pred.reshape(3, 64, 36))
    tile = jax.jit(matching._tile, static_argnames=("E", "top_k", "cost", "stride"))(
        q, q - pdb.mu, pdb, 0, E=6, top_k=16, cost="unmatched_far", stride=1)
    want = np.array([[np_cost("unmatched_far", pred[n], db[m], 16) for m in range(6)] for n in range(3)])
    np.testing.assert_allclose(tile, want, rtol=1e-4, atol=1e-2)  # ~sqrt(eps) |a| near 0
    got = np.asarray(matching.novelty(pred, db, valid, 16, "unmatched_far"))
    np.testing.assert_allclose(got, np_novelty("unmatched_far", pred, db, valid, 16), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got, matching.novelty(pred, db, valid, 16, "unmatched_far", pair_batch=4,
                                                     kernel="direct"), rtol=1e-6)
    assert got[0] == 0.0 and 0.0 < got[2] < 0.1


def test_prepared_database_reused_inside_jit():
    r = np.random.default_rng(12)
    db = r.standard_normal((6, 8, 8, 4)).astype(np.float32)
    valid = np.array([1, 1, 0, 1, 0, 1], bool)
    preds = r.standard_normal((2, 4, 8, 8, 4)).astype(np.float32)

    @jax.jit
    def two_iterations(preds, db, valid):  # one prepare, two CEM iterations
        pdb = matching.prepare_database(db, valid)
        return jnp.stack([matching.novelty_prepared(p, pdb, 16, "unmatched_far") for p in preds])

    got = two_iterations(preds, db, valid)
    for i in range(2):
        np.testing.assert_allclose(got[i], np_novelty("unmatched_far", preds[i], db, valid, 16), rtol=1e-5)
    with pytest.raises(ValueError, match="pred must be"):
        matching.novelty_prepared(preds[0, :, :4], matching.prepare_database(db, valid), 16)


def test_patch_descriptors_against_a_loop_reference():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 4, 5, 3)).astype(np.float32)
    got = np.asarray(matching.patch_descriptors(jnp.asarray(x), "neighbourhood"))
    assert got.shape == (2, 4, 5, 27)
    for b in range(2):
        for r in range(4):
            for c in range(5):
                ref = [x[b, min(max(r + dr, 0), 3), min(max(c + dc, 0), 4)] for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
                np.testing.assert_array_equal(got[b, r, c], np.concatenate(ref))
    pos = np.asarray(matching.patch_descriptors(jnp.asarray(x), "position"))
    assert pos.shape == (2, 4, 5, 5)
    np.testing.assert_array_equal(pos[..., :3], x)
    np.testing.assert_allclose(pos[1, 3, 2, 3:], matching.POSITION_WEIGHT * np.array([3 / 4, 2 / 5]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(matching.patch_descriptors(jnp.asarray(x), "patch")), x)
    with pytest.raises(ValueError, match="descriptor must be one of"):
        matching.patch_descriptors(jnp.asarray(x), "sift")
    with pytest.raises(ValueError, match=r"\(\.\.\., h, w, c\)"):
        matching.patch_descriptors(jnp.zeros((4, 5)), "position")


def test_neighbourhood_descriptor_tells_a_shuffled_map_from_itself():
    """Patch-level matching cannot see a spatial shuffle of the patches (every patch still has its
    exact twin); the neighbourhood descriptor can: that is what it adds."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(8, 8, 4)).astype(np.float32)
    perm = rng.permutation(64)
    b = a.reshape(64, 4)[perm].reshape(8, 8, 4)
    valid = jnp.ones((1,), bool)
    for desc, shuffled_is_novel in (("patch", False), ("neighbourhood", True), ("position", True)):
        d = lambda z: matching.patch_descriptors(jnp.asarray(z), desc)  # noqa: E731
        same = float(matching.novelty(d(a)[None], d(a)[None], valid, 16, cost="unmatched_far")[0])
        shuf = float(matching.novelty(d(b)[None], d(a)[None], valid, 16, cost="unmatched_far")[0])
        assert same == pytest.approx(0.0, abs=1e-3)
        assert (shuf > 0.5) == shuffled_is_novel, (desc, shuf)
