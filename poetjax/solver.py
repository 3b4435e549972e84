"""Small dense linear algebra for the physics step, written as plain array arithmetic.

Under vmap on CPU, LAPACK calls (``jax.scipy.linalg.solve``) dominate a substep for our 7x7
mass matrix; an unrolled Cholesky gives the same inverse as elementwise ops (docs/design.md, Physics).
``pgs`` is a fixed-sweep projected Gauss-Seidel for the box-constrained LCP of the constraint
forces: uniform cost under vmap, warm-startable, converges in a few sweeps on ~24 rows.
``pgs_impulse`` is the same iteration on A = J M^-1 J^T without forming A (Box2D's sequential
impulses): the physics step's form, ≈ 3x cheaper under vmap on a CPU (docs/design.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def spd_inverse(m: jax.Array) -> jax.Array:
    """Inverse of a small symmetric positive-definite matrix (n, n) via an unrolled Cholesky."""
    n = m.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = m[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(jnp.maximum(s, 1e-12))
        L[j][j] = d
        for i in range(j + 1, n):
            s = m[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / d
    # inverse of lower-triangular L by forward substitution: Linv[i][j] for j <= i
    Li = [[None] * n for _ in range(n)]
    for i in range(n):
        Li[i][i] = 1.0 / L[i][i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s = s + L[i][k] * Li[k][j]
            Li[i][j] = -s / L[i][i]
    # M^-1 = L^-T L^-1
    rows = []
    for i in range(n):
        row = []
        for j in range(n):
            s = 0.0
            for k in range(max(i, j), n):
                s = s + Li[k][i] * Li[k][j]
            row.append(s)
        rows.append(jnp.stack(row))
    return jnp.stack(rows)


def matvec(a: jax.Array, x: jax.Array) -> jax.Array:
    """a (m, n) @ x (n,) as n column multiply-adds: under vmap one fused elementwise kernel, where
    XLA's batched dot of such tiny matrices is several times slower on a CPU (docs/design.md)."""
    s = a[:, 0] * x[0]
    for k in range(1, a.shape[1]):
        s = s + a[:, k] * x[k]
    return s


def entries(a: jax.Array) -> list:
    """The entries of a (m, n) as nested lists of scalars ([i][k] = a[i, k]): ``pgs_impulse``'s
    form, extracted once where several solves share one matrix."""
    return [[a[i, k] for k in range(a.shape[1])] for i in range(a.shape[0])]


def pgs(a: jax.Array, b: jax.Array, lo: jax.Array, hi: jax.Array, x0: jax.Array,
        active: jax.Array, sweeps: int, order=None, pairs=(), pair_sign=None) -> jax.Array:
    """Projected Gauss-Seidel for: find lo <= x <= hi with w = a x + b complementary to the bounds.

    a (R, R) symmetric PSD with positive diagonal on active rows, b/lo/hi/x0/active (R,).
    Inactive rows are held at 0. ``sweeps`` full passes over the rows (static), visiting rows in
    ``order`` (a static sequence; default 0..R-1): rows visited last are satisfied best.
    ``pairs`` (static ((u, m), ...)) are colinear row pairs, row u = pair_sign (P,) * row m, with
    u unilateral (lo 0, hi inf) and m boxed: a limit and a servo on one joint. Each pair is solved
    exactly at m's place in ``order`` (u's place is skipped): Gauss-Seidel on two colinear rows
    only creeps (both forces grow by the same step each sweep).
    """
    r = b.shape[0]
    order = range(r) if order is None else [int(i) for i in order]
    by_m = {int(m): (k, int(u)) for k, (u, m) in enumerate(pairs)}
    skip = {u for _, u in by_m.values()}
    diag = jnp.diagonal(a)
    inv_diag = jnp.where(active, 1.0 / jnp.maximum(diag, 1e-12), 0.0)
    x = jnp.where(active, jnp.clip(x0, lo, hi), 0.0)

    def sweep(x, _):
        for i in order:
            if i in skip:
                continue
            w = a[i] @ x + b[i]
            if i in by_m:
                k, u = by_m[i]
                xm, xu = _pair(w, a[u] @ x + b[u], diag[i], lo[i], hi[i], x[i], x[u], active[i],
                               active[u], inv_diag[i], pair_sign[k])
                x = x.at[i].set(xm).at[u].set(xu)
                continue
            xi = jnp.clip(x[i] - w * inv_diag[i], lo[i], hi[i])
            x = x.at[i].set(jnp.where(active[i], xi, 0.0))
        return x, None

    x, _ = jax.lax.scan(sweep, x, None, length=sweeps)
    return x


def pgs_impulse(rows: jax.Array, mj: jax.Array, b: jax.Array, lo: jax.Array, hi: jax.Array,
                x0: jax.Array, active: jax.Array, sweeps: int, order=None, pairs=(),
                pair_sign=None, reg=None, unit=(), unroll: int = 1) -> jax.Array:
    """``pgs`` on a = rows @ mj + diag(reg) without forming a: rows J (R, n) or its ``entries``,
    mj = M^-1 J^T (n, R), reg (R,) or None. Keeps v = mj @ x (n,) so a row costs 2n multiply-adds
    instead of R: w_i = J_i . v + reg_i x_i + b_i, then v += mj[:, i] * (x_i' - x_i). The same
    iterates as ``pgs`` up to float32 round-off. Every entry is held as its own scalar, so under
    vmap a whole sweep is elementwise over the batch and XLA fuses it (the row-vector form
    vectorises badly on a CPU).
    ``unit`` (static ((row, col), ...)): rows that are the unit vector e_col, read as v[col]. A
    pair (u, m) shares m's J . v and moves v once by the pair's total force (row u = s row m).
    ``unroll``: sweeps per scan iteration (the same iterates; fewer loop trips, longer compile)."""
    J = rows if isinstance(rows, list) else entries(rows)
    r, n = len(J), len(J[0])
    order = range(r) if order is None else [int(i) for i in order]
    by_m = {int(m): (k, int(u)) for k, (u, m) in enumerate(pairs)}
    skip = {u for _, u in by_m.values()}
    unit = {int(i): int(c) for i, c in unit}
    MJ = entries(mj.T)
    rg = [None] * r if reg is None else [reg[i] for i in range(r)]

    def jdot(i, vec):  # J_i . vec
        return vec[unit[i]] if i in unit else _dot(J[i], vec)

    # a pair's unilateral row u is solved through m's diagonal: its own is never read
    diag = [None if i in skip else jdot(i, MJ[i]) + (0.0 if rg[i] is None else rg[i])
            for i in range(r)]
    inv = [None if i in skip else jnp.where(active[i], 1.0 / jnp.maximum(diag[i], 1e-12), 0.0)
           for i in range(r)]
    x = [jnp.where(active[i], jnp.clip(x0[i], lo[i], hi[i]), 0.0) for i in range(r)]
    v = [_dot([MJ[i][k] for i in range(r)], x) for k in range(n)]

    def sweep(carry, _):
        x, v = list(carry[0]), list(carry[1])

        def w_of(i, jv):
            w = jv + b[i]
            return w if rg[i] is None else w + rg[i] * x[i]

        def move(i, dx):
            for k in range(n):
                v[k] = v[k] + MJ[i][k] * dx

        for i in order:
            if i in skip:
                continue
            jv = jdot(i, v)
            if i in by_m:
                k, u = by_m[i]
                s = pair_sign[k]
                xm, xu = _pair(w_of(i, jv), w_of(u, s * jv), diag[i], lo[i], hi[i], x[i], x[u],
                               active[i], active[u], inv[i], s)
                move(i, (xm - x[i]) + s * (xu - x[u]))
                x[i], x[u] = xm, xu
                continue
            xi = jnp.where(active[i], jnp.clip(x[i] - w_of(i, jv) * inv[i], lo[i], hi[i]), 0.0)
            move(i, xi - x[i])
            x[i] = xi
        return (tuple(x), tuple(v)), None

    (x, _), _ = jax.lax.scan(sweep, (tuple(x), tuple(v)), None, length=sweeps, unroll=unroll)
    return jnp.stack(x)


def _dot(a, b):
    s = a[0] * b[0]
    for p, q in zip(a[1:], b[1:]):
        s = s + p * q
    return s


def _pair(w_m, w_u, d, lo_m, hi_m, x_m, x_u, act_m, act_u, d_inv, s):
    """Exact update of a colinear pair (u, m) with row u = s * row m and d = a_mm: both act
    through one total force T = x_m + s x_u, so w_m = c_m + d T, w_u = c_u + s d T. The servo m
    takes its clipped optimum; if that violates the unilateral row u, T is set by w_u = 0 and m
    sits at the bound it pushes towards, u carrying the rest. Returns the new (x_m, x_u)."""
    t_old = x_m + s * x_u
    c_m = w_m - d * t_old
    c_u = w_u - s * d * t_old
    t_m = -c_m * d_inv  # the servo's unconstrained optimum
    xm = jnp.clip(t_m, lo_m, hi_m)
    binds = act_u & (c_u + s * d * xm < 0.0)
    t_u = -s * c_u * d_inv  # total force that makes w_u = 0
    xm = jnp.where(binds, jnp.where(t_m > t_u, hi_m, lo_m), xm)
    xu = jnp.where(binds, jnp.maximum(s * (t_u - xm), 0.0), 0.0)
    return jnp.where(act_m, xm, 0.0), xu
