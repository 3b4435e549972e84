"""The exact solve of one leg's hip and knee (``solver._hinge_block``, ``pgs_impulse(blocks=)``):
Gauss-Seidel on the two (limit, motor) pairs of a light leg creeps, since their rows are nearly
colinear in M^-1 (docs/design.md, "Non-finite physics"); the 2x2 block solve is exact."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import solver


def _instances(n, seed=0):
    """n random two-hinge problems: SPD 2x2 blocks up to |rho| = 0.995, caps, targets, signs."""
    rng = np.random.default_rng(seed)
    rho = rng.uniform(-0.995, 0.995, n)
    d = rng.uniform(0.5, 50.0, (n, 2))
    off = rho * np.sqrt(d[:, 0] * d[:, 1])
    a = np.stack([np.stack([d[:, 0], off], -1), np.stack([off, d[:, 1]], -1)], -2)
    act_m = rng.random((n, 2)) < 0.9
    act_u = (rng.random((n, 2)) < 0.6) & act_m  # the physics has no limit row without its motor
    return dict(a=a, c=rng.normal(0, 500, (n, 2)), b_m=rng.normal(0, 200, (n, 2)),
                b_u=rng.normal(0, 200, (n, 2)), cap=rng.uniform(0.5, 80.0, (n, 2)),
                s=rng.choice([-1.0, 1.0], (n, 2)), act_m=act_m, act_u=act_u)


def _kkt_error(p, x_m, x_u):
    """Largest violation (n,) of each hinge's law at (x_m, x_u) (n, 2): servo residual inside the
    caps, its sign at a cap, the limit's complementarity; relative to the problem's scale."""
    t = x_m + p["s"] * x_u
    y = p["c"] + np.einsum("njl,nl->nj", p["a"], t)
    w_m, w_u = y + p["b_m"], p["s"] * y + p["b_u"]
    cap = np.where(p["act_m"], p["cap"], 0.0)
    tol = 1e-4 * (1.0 + cap)
    interior = (x_m > -cap + tol) & (x_m < cap - tol)
    e_m = np.where(interior, np.abs(w_m), np.where(x_m >= cap - tol, np.maximum(w_m, 0.0),
                                                      np.maximum(-w_m, 0.0)))
    e_m = np.where(p["act_m"], e_m, np.abs(x_m))
    e_u = np.where(p["act_u"], np.maximum(-w_u, 0.0) + np.abs(x_u * w_u) / (1.0 + np.abs(x_u)),
                   np.abs(x_u))
    scale = 1.0 + np.abs(p["c"]) + np.abs(p["b_m"]) + np.abs(p["b_u"])
    return (np.maximum(e_m, e_u) / scale).max(-1)


def _block(p):
    f = lambda k: jnp.asarray(p[k], jnp.float32) if p[k].dtype != bool else jnp.asarray(p[k])

    def one(a, c, b_m, b_u, cap, s, act_m, act_u):
        z = jnp.zeros(())
        pair = lambda v: [v[0], v[1]]
        got_m, got_u, found = solver._hinge_block(
            pair(c), [pair(a[0]), pair(a[1])], [z, z], pair(b_m), pair(b_u), pair(-cap),
            pair(cap), pair(s), pair(act_m), pair(act_u))
        return jnp.stack(got_m), jnp.stack(got_u), found

    out = jax.jit(jax.vmap(one))(*(f(k) for k in ("a", "c", "b_m", "b_u", "cap", "s", "act_m",
                                                   "act_u")))
    return [np.asarray(o, np.float64) for o in out]


def test_hinge_block_solves_every_two_hinge_problem_exactly():
    p = _instances(400)
    x_m, x_u, found = _block(p)
    assert found.all()
    err = _kkt_error(p, x_m, x_u)
    assert err.max() < 1e-4, (err.max(), int(err.argmax()))
    # not a trivial answer: limits bind, motors saturate and servos are met, all in the sample
    assert (x_u > 0).mean() > 0.1 and (np.abs(x_m) >= p["cap"] - 1e-3).mean() > 0.1
    assert ((np.abs(x_m) < p["cap"] - 1e-3) & p["act_m"]).mean() > 0.05


@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_blocks_make_eight_sweeps_exact_on_a_light_leg():
    """An airborne light leg (hip and knee rows 0.99-colinear in M^-1), both hinges' limits and
    motors active: 8 sweeps with the leg as one block meet every hinge's law; 8 pairwise sweeps
    do not (the failure the blocks are for). A false ``block_gate`` gives the pairwise answer."""
    rng = np.random.default_rng(3)
    n = 4  # the hinge dofs of a 4-dof toy: left hip, knee, right hip, knee
    minv = np.eye(n) * 0.2
    for i, j in ((0, 1), (2, 3)):
        minv[i, i], minv[j, j] = 40.0, 30.0
        minv[i, j] = minv[j, i] = 0.99 * np.sqrt(40.0 * 30.0)
    minv[0, 2] = minv[2, 0] = 0.5  # the legs couple a little through the hull
    minv = jnp.asarray(minv, jnp.float32)
    side = jnp.asarray([1.0, -1.0, -1.0, 1.0])
    motors, limits = jnp.eye(n), jnp.eye(n) * side[:, None]
    rows = jnp.concatenate([limits, motors])  # limit rows 0-3, motor rows 4-7
    mj = minv @ rows.T
    b = jnp.asarray(np.concatenate([rng.normal(0, 300, n), rng.normal(0, 300, n)]), jnp.float32)
    cap = 20.0
    lo = jnp.concatenate([jnp.zeros(n), -cap * jnp.ones(n)])
    hi = jnp.concatenate([jnp.full(n, jnp.inf), cap * jnp.ones(n)])
    pairs = tuple((i, n + i) for i in range(n))
    unit = tuple((n + i, i) for i in range(n))
    order = tuple(range(n, 2 * n)) + tuple(range(n))
    solve = lambda blocks, gate=None: np.asarray(solver.pgs_impulse(
        rows, mj, b, lo, hi, jnp.zeros(2 * n), jnp.ones(2 * n, bool), 8, order, pairs, side,
        None, unit, blocks=blocks, block_gate=gate), np.float64)
    a = np.asarray(rows @ mj, np.float64)

    def worst(x):
        w = a @ x + np.asarray(b, np.float64)
        wm, xm, wu, xu = w[n:], x[n:], w[:n], x[:n]
        interior = np.abs(xm) < cap - 1e-3
        e_m = np.where(interior, np.abs(wm), np.where(xm > 0, np.maximum(wm, 0), np.maximum(-wm, 0)))
        e_u = np.maximum(-wu, 0) + np.abs(xu * wu) / (1 + xu)
        return float(np.maximum(e_m, e_u).max() / (1 + np.abs(np.asarray(b)).max()))

    assert worst(solve(((0, 1), (2, 3)))) < 5e-3  # measured 5.7e-4 (the legs couple through the hull)
    assert worst(solve(())) > 5e-2  # measured 0.58
    # the gate (the physics': no contact row active) picks the block or the pairwise update
    np.testing.assert_array_equal(solve(((0, 1), (2, 3)), [jnp.asarray(True)] * 2), solve(((0, 1), (2, 3))))
    np.testing.assert_array_equal(solve(((0, 1), (2, 3)), [jnp.asarray(False)] * 2), solve(()))


def test_a_leg_is_airborne_when_none_of_its_active_contact_rows_acts_on_its_hinges():
    """``constraints.legs_airborne``: a contact row on the left shin has entries in the left
    hinges' columns (3, 4) only; the right leg stays airborne, and inactive rows count for none."""
    from poetjax import constraints as c

    rows = jnp.zeros((c.NUM_ROWS, c.NQ))
    rows = rows.at[0].set(jnp.asarray([1.0, 0.5, 0.2, 0.3, -0.1, 0.0, 0.0]))  # left shin contact
    rows = rows.at[2].set(jnp.asarray([1.0, 0.5, 0.2, 0.0, 0.0, 0.4, 0.2]))  # right leg contact
    active = jnp.zeros(c.NUM_ROWS, bool).at[0].set(True)
    assert [bool(x) for x in c.legs_airborne(rows, active)] == [False, True]
    assert [bool(x) for x in c.legs_airborne(rows, active.at[2].set(True))] == [False, False]
    assert [bool(x) for x in c.legs_airborne(rows, jnp.zeros(c.NUM_ROWS, bool))] == [True, True]


def _pair_instances(n, seed=0):
    """n (limit, motor) pairs whose servo asks, up to float32 round-off, for exactly the limit's
    speed: t_target is both the servo's optimum and the limit's binding force (a knee closing on
    its limit at its motor's speed, as the bench's lightest walker did), from arbitrary warm starts."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(1e3, 1e4, n)  # a light leg's hinge diagonal (9 654 on that walker's knee)
    s = rng.choice([-1.0, 1.0], n)
    cap = rng.uniform(1.0, 80.0, n)
    t = rng.uniform(-1.0, 1.0, n) * cap  # inside the caps
    eps = rng.normal(0.0, 1e-6, (2, n)) * d * (1.0 + np.abs(t))
    c_m, c_u = -d * t + eps[0], -s * d * t + eps[1]
    x_m = rng.uniform(-1.0, 1.0, n) * cap
    x_u = rng.uniform(0.0, 100.0, n)
    t_old = x_m + s * x_u
    return dict(d=d, s=s, cap=cap, t=t, c_m=c_m, c_u=c_u, x_m=x_m, x_u=x_u,
                w_m=c_m + d * t_old, w_u=c_u + s * d * t_old)


def test_pair_meets_both_laws_where_servo_and_limit_ask_for_the_same_speed():
    """``solver._pair`` where the servo's optimum equals the limit's binding force: round-off can
    call the limit binding and still compare the two the other way; the pair must not then put
    the motor at its opposite cap (the bench's lightest walker had its knee at -80 N m against
    a +6 rad/s target, its hip at -238 rad/s a substep later). The total force stays at the
    common answer, the motor inside its caps, the limit's force non-negative."""
    p = _pair_instances(20000)
    f = lambda k: jnp.asarray(p[k], jnp.float32)
    one = lambda w_m, w_u, d, cap, x_m, x_u, s: solver._pair(
        w_m, w_u, d, -cap, cap, x_m, x_u, jnp.asarray(True), jnp.asarray(True), 1.0 / d, s)
    x_m, x_u = jax.jit(jax.vmap(one))(*(f(k) for k in ("w_m", "w_u", "d", "cap", "x_m", "x_u", "s")))
    x_m, x_u = np.asarray(x_m, np.float64), np.asarray(x_u, np.float64)
    total = x_m + p["s"] * x_u
    assert (x_u >= 0.0).all() and (np.abs(x_m) <= p["cap"] + 1e-4).all()
    err = np.abs(total - p["t"]) / (1.0 + np.abs(p["t"]))
    assert err.max() < 1e-3, (err.max(), int(err.argmax()))
    # the sample reaches the edge: some pairs call the limit binding (x_u > 0 or motor at a cap)
    assert ((x_u > 0.0) | (np.abs(x_m) >= p["cap"] - 1e-3)).mean() > 0.01


def _saved_solve(name):
    """``constraints.solve`` on a substep's saved inputs (tests/data/solve_NAME.npz, the
    bench's lightest walker at the substep its speeds blew up); returns (speeds after the
    substep (7,), the forces (NUM_ROWS,), the inputs)."""
    from pathlib import Path

    from poetjax import constraints, walker

    d = dict(np.load(Path(__file__).parent / "data" / f"solve_{name}.npz"))
    j = {k: jnp.asarray(v) for k, v in d.items()}
    lam = jax.jit(lambda *a: constraints.solve(*a[:4], None, *a[4:], walker.DT))(
        j["mm"], j["minv"], j["qf"], j["rows"], j["aref"], j["lo"], j["hi"], j["active"],
        j["lam_prev"], j["qd"], j["side"], j["target_l"], j["welded"])
    lam = np.asarray(lam, np.float64)
    f64 = {k: np.asarray(v, np.float64) for k, v in d.items()}
    qd = f64["qd"] + walker.DT * f64["minv"] @ (f64["qf"] + f64["rows"].T @ lam)
    return qd, lam, f64


def test_the_benchs_blow_ups_are_solved_at_their_saved_substeps():
    """The two substeps where the bench's throughput batches went non-finite (the lightest body,
    ``morphology.LOW``; docs/design.md, "Non-finite physics"), replayed through the solve:
    ``pair_edge`` (a knee closing on its limit at its motor's speed: hip -238 rad/s before the
    pair fix) and ``wrong_weld`` (a stair under a shin whose welds pulled: hip 203, knee -351
    rad/s before the full solve stopped starting from the wrong weld's forces). Now every speed
    stays near its motor targets (4 and 6 rad/s) and the forces keep their bounds."""
    for name in ("pair_edge", "wrong_weld"):
        qd, lam, d = _saved_solve(name)
        act = d["active"].astype(bool)
        assert np.abs(qd).max() < 10.0, (name, qd)
        assert (lam[act] >= d["lo"][act] - 1e-4).all() and (lam[act] <= d["hi"][act] + 1e-4).all()
        assert (lam[~act] == 0.0).all()
        assert np.abs(lam[:16]).max() < 400.0, (name, lam[:16])  # the shin's contact: ~200 N, not 650-1000
