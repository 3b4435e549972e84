"""Terrain generator (docs/spec.md §3): geometry read back from the polyline, metadata, params."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import terrain as T

TS = T.TERRAIN_STEP
H0 = np.float32(T.TERRAIN_HEIGHT)
B = 8  # every generate call uses this batch size, so GEN compiles once
GEN = jax.jit(jax.vmap(T.generate))
HEIGHT_AT = jax.jit(T.height_at)
KEYS = jax.random.split(jax.random.key(0), B)


def gen(params_list, keys=KEYS):
    """Generate B terrains (params_list: one EnvParams or B of them) -> numpy Terrain."""
    if not isinstance(params_list, (list, tuple)):
        params_list = [params_list] * B
    return jax.tree.map(np.asarray, GEN(keys, T.stack(params_list)))


def one(t, b):
    return jax.tree.map(lambda a: a[b], t)


def walls(x, y):
    """Vertical walls of one polyline: (x position, signed jump) after merging repeated points."""
    keep = np.ones(len(x), bool)
    keep[1:] = (x[1:] != x[:-1]) | (y[1:] != y[:-1])
    x, y = x[keep], y[keep]
    k = np.nonzero(x[1:] == x[:-1])[0]
    return x[k], (y[k + 1] - y[k]).astype(np.float64)


ALL = T.make(roughness=1.5, pit_gap=(0.3, 4.0), stump_height=(0.2, 1.5), stair_height=(0.2, 0.8),
             stair_steps=3)


def test_flat_is_exactly_flat():
    for p in (T.flat(), T.make(), T.make(roughness=5.0, check=False).replace(has_roughness=False)):
        t = gen(p)
        assert t.x.shape == (B, T.NUM_POINTS) and t.x.dtype == np.float32
        assert np.all(t.y == H0)
        np.testing.assert_array_equal(t.x, np.broadcast_to(np.repeat(T.GRID_X, T.POINTS_PER_STEP),
                                                           t.x.shape))
        assert not t.obs_kind.any() and not t.slot_kind.any() and not t.obs_complete.any()


def test_polyline_sorted_finite_and_covers_grid():
    t = gen(ALL)
    assert np.all(np.isfinite(t.x)) and np.all(np.isfinite(t.y))
    assert np.all(np.diff(t.x, axis=1) >= 0)
    assert np.all(t.x[:, 0] == 0.0) and np.all(t.x[:, -1] == np.float32(T.TERRAIN_END))
    # slot i owns points [4i, 4i+4), x in [x_i, x_{i+1}), first point exactly at x_i
    xs = t.x.reshape(B, T.TERRAIN_LENGTH, T.POINTS_PER_STEP)
    assert np.all(xs[..., 0] == T.GRID_X)
    assert np.all(xs[:, :-1, -1] < T.GRID_X[1:])
    assert t.obs_mask.sum(-1).min() > 5


def test_start_pad_flat_and_first_obstacle_at_pad_end():
    t = gen(ALL)
    pad = T.TERRAIN_STARTPAD * T.POINTS_PER_STEP
    assert np.all(t.y[:, : pad + 1] == H0)
    assert np.all(t.slot_kind[:, : T.TERRAIN_STARTPAD] == 0)
    assert np.all(t.slot_kind[:, T.TERRAIN_STARTPAD] > 0)
    np.testing.assert_allclose(t.obs_x0[:, 0], T.TERRAIN_STARTPAD * TS, rtol=1e-6)
    # with no obstacles, rough grass leaves H0 right after the pad
    g = gen(T.make(roughness=2.0))
    assert np.all(g.y[:, :pad] == H0) and np.all(np.abs(g.y[:, -1] - H0) > 0)


def test_deterministic_per_key_and_different_across_keys():
    a, b = gen(ALL), gen(ALL)
    for leaf_a, leaf_b in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(leaf_a, leaf_b)
    for i in range(B):
        for j in range(i):
            assert not np.array_equal(a.y[i], a.y[j])
    rough = gen(T.make(roughness=1.0))
    assert len({rough.y[i].tobytes() for i in range(B)}) == B


def test_grass_stretches_5_to_9_slots():
    t = gen(ALL)
    lengths = []
    for b in range(B):
        k = t.slot_kind[b]
        grass = np.concatenate([[False], k == 0, [False]]).astype(int)
        starts, ends = np.nonzero(np.diff(grass) == 1)[0], np.nonzero(np.diff(grass) == -1)[0]
        inner = [(s, e) for s, e in zip(starts, ends) if s > 0 and e < T.TERRAIN_LENGTH]
        lengths += [e - s for s, e in inner]
    assert set(lengths) == set(range(5, 10))


def test_pits_width_depth_and_flat_bottom():
    lo, hi = 0.3, 6.0
    t = gen(T.make(roughness=1.0, pit_gap=(lo, hi)))
    widths = []
    for b in range(B):
        tb = one(t, b)
        assert set(np.unique(tb.obs_kind[tb.obs_mask])) == {T.PIT}
        wx, dy = walls(tb.x, tb.y)
        down, up = wx[dy < 0], wx[dy > 0]
        assert np.all(dy[0::2] < 0) and np.all(dy[1::2] > 0)  # alternate: near wall, far wall
        np.testing.assert_allclose(np.abs(dy), 4 * TS, rtol=1e-5)
        n = len(up)  # complete pits
        assert n == tb.obs_complete.sum() and len(down) - n in (0, 1)
        w = (up - down[:n]) / TS
        assert np.all(w >= lo - 1e-4) and np.all(w <= hi + 1e-4)
        widths += list(w)
        np.testing.assert_array_equal(down, tb.obs_x0[: len(down)])
        np.testing.assert_array_equal(up, tb.obs_x1[:n])
        np.testing.assert_allclose(tb.obs_dy[: len(down)], -4 * TS, rtol=1e-6)
        for a, e in zip(down[:n], up):  # bottom flat, 4 TS below the rim
            inside = (tb.x > a) & (tb.x < e)
            rim = tb.y[np.searchsorted(tb.x, a)]
            assert np.all(tb.y[inside] == np.float32(rim - np.float32(4 * TS)))
        # ground resumes at the far wall at the pre-pit height (first grass slot keeps it)
        for a, e in zip(down[:n], up):
            i_a, i_e = np.searchsorted(tb.x, a), np.searchsorted(tb.x, e, side="right") - 1
            assert tb.y[i_e] == tb.y[i_a]
            nxt = np.searchsorted(tb.x, e, side="right")
            assert nxt == len(tb.x) or tb.y[nxt] == tb.y[i_a]
    widths = np.array(widths)
    assert widths.min() < lo + 1.0 and widths.max() > hi - 1.0
    assert np.mean(np.abs(widths - np.round(widths)) > 1e-3) > 0.9  # continuous, not grid-snapped


def test_stumps_width_one_step_height_in_range():
    lo, hi = 0.5, 2.0
    t = gen(T.make(roughness=0.5, stump_height=(lo, hi)))
    heights = []
    for b in range(B):
        tb = one(t, b)
        assert set(np.unique(tb.obs_kind[tb.obs_mask])) == {T.STUMP}
        wx, dy = walls(tb.x, tb.y)
        up, down = wx[0::2], wx[1::2]
        assert np.all(dy[0::2] > 0) and np.all(dy[1::2] < 0)
        n = len(down)
        np.testing.assert_allclose(down - up[:n], TS, atol=1e-5)
        np.testing.assert_allclose(dy[1::2], -dy[0::2][:n], atol=1e-5)
        h = dy[0::2] / TS
        assert np.all(h >= lo - 1e-4) and np.all(h <= hi + 1e-4)
        heights += list(h)
        np.testing.assert_allclose(tb.obs_dy[: len(h)] / TS, h, atol=1e-4)
        np.testing.assert_array_equal(up, tb.obs_x0[: len(up)])
        for a, e in zip(up[:n], down):  # flat top; the ground continues at the base height
            i_a = np.searchsorted(tb.x, a)
            on_top = (tb.x > a) & (tb.x < e)
            assert np.all(tb.y[on_top] == tb.y[i_a + 1])
            nxt = np.searchsorted(tb.x, e, side="right")
            assert tb.y[nxt - 1] == tb.y[i_a]
            assert nxt == len(tb.x) or tb.y[nxt] == tb.y[i_a]
    assert min(heights) < lo + 0.3 and max(heights) > hi - 0.3


def test_stairs_count_riser_height_step_width_and_direction():
    lo, hi = 0.2, 0.8
    steps = [2, 3, 5, 9, 2, 3, 5, 9]
    t = gen([T.make(roughness=1.0, stair_height=(lo, hi), stair_steps=n) for n in steps])
    directions, staircase_heights = set(), []
    for b, n in enumerate(steps):
        tb = one(t, b)
        assert set(np.unique(tb.obs_kind[tb.obs_mask])) == {T.STAIR}
        wx, dy = walls(tb.x, tb.y)
        assert np.all(np.abs(dy) / TS >= lo - 1e-4) and np.all(np.abs(dy) / TS <= hi + 1e-4)
        for k in np.nonzero(tb.obs_mask)[0]:
            x0, x1 = tb.obs_x0[k], tb.obs_x1[k]
            sel = (wx >= x0) & ((wx < x1) | ~tb.obs_complete[k])  # truncated: to the end
            rx, rdy = wx[sel], dy[sel]
            assert rx[0] == x0 and len(set(np.sign(rdy))) == 1
            directions.add(np.sign(rdy[0]))
            # one riser height per staircase (the original draws it once per staircase); the
            # heights are float32 differences of accumulated levels, hence the tolerance
            np.testing.assert_allclose(np.abs(rdy), abs(rdy[0]), rtol=0, atol=2e-5)
            staircase_heights.append(abs(float(rdy[0])) / TS)
            np.testing.assert_allclose(np.diff(rx), 4 * TS, atol=1e-5)
            if tb.obs_complete[k]:
                assert len(rx) == n
                np.testing.assert_allclose(x1 - x0, 4 * n * TS, atol=1e-4)
                np.testing.assert_allclose(tb.obs_dy[k], rdy.sum(), atol=1e-5)
                # the ground continues at the new height over the last tread
                i1 = np.searchsorted(tb.x, x1)
                assert tb.y[i1] == tb.y[np.searchsorted(tb.x, rx[-1], side="right") - 1]
            else:
                assert len(rx) <= n
        assert tb.obs_complete.sum() >= 1
    assert directions == {-1.0, 1.0}
    # a fresh height for every staircase, spread over [lo, hi]
    assert len(staircase_heights) >= 20
    assert len(np.unique(np.round(staircase_heights, 4))) == len(staircase_heights)
    assert min(staircase_heights) < lo + 0.15 and max(staircase_heights) > hi - 0.15


def test_only_enabled_obstacles_and_uniform_choice():
    combos = {
        (T.PIT, T.STAIR): T.make(pit_gap=(0.5, 1.0), stair_height=(0.2, 0.4), stair_steps=2),
        (T.STUMP,): T.make(stump_height=(0.2, 0.4)),
        (T.PIT, T.STUMP, T.STAIR): ALL,
    }
    for kinds, p in combos.items():
        t = gen(p)
        seen = t.obs_kind[t.obs_mask]
        assert set(np.unique(seen)) == set(kinds)
        assert set(np.unique(t.slot_kind)) == {0, *kinds}
        frac = np.array([np.mean(seen == k) for k in kinds])
        assert np.all(np.abs(frac - 1 / len(kinds)) < 0.12), frac
        # obstacle metadata agrees with the per-slot kinds
        for b in range(B):
            starts = np.nonzero(np.diff(np.concatenate([[0], t.slot_kind[b]])) != 0)[0]
            starts = starts[t.slot_kind[b][starts] > 0]
            n = t.obs_mask[b].sum()
            np.testing.assert_array_equal(t.obs_kind[b, :n], t.slot_kind[b][starts])
            np.testing.assert_allclose(t.obs_x0[b, :n], T.GRID_X[starts])


def test_parameter_changes_do_not_recompile():
    g = jax.jit(jax.vmap(T.generate))
    for p in (T.flat(), ALL, T.make(roughness=9.0, pit_gap=(5.0, 9.0), stair_height=(3.0, 4.5),
                                    stair_steps=9)):
        jax.block_until_ready(g(KEYS, T.stack([p] * B)))
    assert g._cache_size() == 1
    assert GEN._cache_size() == 1


def test_height_at_walls_interpolation_and_shapes():
    t = one(gen(T.make(roughness=1.0, pit_gap=(2.0, 3.0))), 0)
    assert HEIGHT_AT(t, 1.0).shape == ()
    assert HEIGHT_AT(t, jnp.zeros((3, 2))).shape == (3, 2)
    wx, dy = walls(t.x, t.y)
    a, e = wx[0], wx[1]  # first pit: near wall, far wall
    rim = t.y[np.searchsorted(t.x, a)]
    far = t.y[np.searchsorted(t.x, e, side="right") - 1]
    h = np.asarray(HEIGHT_AT(t, jnp.array([a, e, 0.5 * (a + e)], jnp.float32)))
    np.testing.assert_array_equal(h[:2], [rim, far])  # on a wall: its top
    assert h[2] == np.float32(rim - np.float32(4 * TS))
    # on grass between grid points: linear interpolation
    i = np.nonzero((t.slot_kind[30:-1] == 0) & (t.slot_kind[31:] == 0))[0][0] + 30
    xq = np.float32((i + 0.25) * TS)
    y0, y1 = t.y[4 * i], t.y[4 * (i + 1)]
    assert y0 != y1
    np.testing.assert_allclose(HEIGHT_AT(t, xq), 0.75 * y0 + 0.25 * y1, atol=1e-5)
    # clamped outside [0, end]
    np.testing.assert_array_equal(HEIGHT_AT(t, jnp.array([-5.0, 500.0])), [t.y[0], t.y[-1]])
    flat = one(gen(T.flat()), 0)
    assert np.all(np.asarray(HEIGHT_AT(flat, jnp.linspace(0, 100, 57))) == H0)


@pytest.mark.parametrize("kwargs, field", [
    (dict(roughness=-0.5), "roughness"),
    (dict(roughness=10.5), "roughness"),
    (dict(pit_gap=(0.05, 0.8)), r"pit_gap\[0\]"),
    (dict(pit_gap=(0.5, 0.6)), r"pit_gap\[1\]"),
    (dict(pit_gap=(0.5, 11.0)), r"pit_gap\[1\]"),
    (dict(pit_gap=(3.0, 2.0)), "pit_gap"),
    (dict(stump_height=(0.1, 5.5)), r"stump_height\[1\]"),
    (dict(stair_height=(0.0, 0.4), stair_steps=2), r"stair_height\[0\]"),
    (dict(stair_height=(0.1, 0.4), stair_steps=10), "stair_steps"),
    (dict(stair_height=(0.1, 0.4), stair_steps=1), "stair_steps"),
])
def test_make_and_validate_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        T.make(**kwargs)
    p = T.make(**kwargs, check=False)
    with pytest.raises(ValueError, match=field):
        T.validate(p)


def test_make_misc_validation():
    with pytest.raises(ValueError, match="together"):
        T.make(stair_height=(0.1, 0.4))
    with pytest.raises(ValueError, match="non-finite"):
        T.validate(T.make(check=False).replace(pit_gap=jnp.array([np.nan, 1.0], jnp.float32)))
    # absent features are not range-checked; bounds themselves are valid
    T.validate(T.make(check=False).replace(pit_gap=jnp.array([50.0, 60.0], jnp.float32)))
    T.make(roughness=10.0, pit_gap=(10.0, 10.0), stump_height=(0.1, 0.4), stair_height=(5.0, 5.0),
           stair_steps=9)


def test_feature_vector_layout_and_describe():
    p = T.make(roughness=1.5, pit_gap=(0.2, 0.9), stair_height=(0.3, 0.6), stair_steps=4)
    fv = np.asarray(T.feature_vector(p))
    assert fv.shape == (8,) and len(T.FEATURE_NAMES) == 8
    np.testing.assert_allclose(fv, [1.5, 0.2, 0.9, 0.0, 0.0, 0.3, 0.6, 4.0], rtol=1e-6)
    batched = T.feature_vector(T.stack([p, T.flat(), T.make()]))
    assert batched.shape == (3, 8)
    np.testing.assert_array_equal(np.asarray(batched[1:]), 0.0)
    assert T.describe(p) == {"roughness": 1.5, "pit_gap": pytest.approx([0.2, 0.9]),
                             "stump_height": None, "stair_height": pytest.approx([0.3, 0.6]),
                             "stair_steps": 4}
