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
                pair_sign=None, reg=None, unit=(), unroll: int = 1, blocks=(),
                block_gate=None) -> jax.Array:
    """``pgs`` on a = rows @ mj + diag(reg) without forming a: rows J (R, n) or its ``entries``,
    mj = M^-1 J^T (n, R), reg (R,) or None. Keeps v = mj @ x (n,) so a row costs 2n multiply-adds
    instead of R: w_i = J_i . v + reg_i x_i + b_i, then v += mj[:, i] * (x_i' - x_i). The same
    iterates as ``pgs`` up to float32 round-off. Every entry is held as its own scalar, so under
    vmap a whole sweep is elementwise over the batch and XLA fuses it (the row-vector form
    vectorises badly on a CPU).
    ``unit`` (static ((row, col), ...)): rows that are the unit vector e_col, read as v[col]. A
    pair (u, m) shares m's J . v and moves v once by the pair's total force (row u = s row m).
    ``unroll``: sweeps per scan iteration (the same iterates; fewer loop trips, longer compile).
    ``blocks`` (static ((k0, k1), ...)): two pairs (indices into ``pairs``, both motor rows unit
    rows, unregularised) solved together, exactly (``_hinge_block``), at k0's motor row: one leg's
    hip and knee. ``block_gate`` (bool (len(blocks),), or None for always): where a block's entry
    is False, its pairs take their pairwise updates instead."""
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
    block_at, in_block = {}, set()
    for g, (k0, k1) in enumerate(blocks):
        (u0, m0), (u1, m1) = pairs[k0], pairs[k1]
        m0, m1 = int(m0), int(m1)
        if m0 not in unit or m1 not in unit or rg[m0] is not None or rg[m1] is not None:
            raise ValueError("pgs_impulse: a block's motor rows must be unit rows without reg")
        a = [[diag[m0], jdot(m0, MJ[m1])], [jdot(m1, MJ[m0]), diag[m1]]]
        gate = None if block_gate is None else block_gate[g]
        block_at[m0] = ((k0, int(u0), m0), (k1, int(u1), m1), a, _block_inverses(a), gate)
        in_block.add(m1)

    def sweep(carry, _):
        x, v = list(carry[0]), list(carry[1])

        def w_of(i, jv):
            w = jv + b[i]
            return w if rg[i] is None else w + rg[i] * x[i]

        def move(i, dx):
            for k in range(n):
                v[k] = v[k] + MJ[i][k] * dx

        def block(p0, p1, a, inv_a, gate):  # one leg's two pairs: the exact solve, else Gauss-Seidel over them
            ks, us, ms = zip(p0, p1)
            sg = [pair_sign[k] for k in ks]
            jv = [jdot(m, v) for m in ms]
            t_old = [x[m] + sg[j] * x[u] for j, (u, m) in enumerate(zip(us, ms))]
            got_m, got_u, found = _hinge_block(
                jv, a, t_old, [b[m] for m in ms], [b[u] for u in us], [lo[m] for m in ms],
                [hi[m] for m in ms], sg, [active[m] for m in ms], [active[u] for u in us], inv_a)
            if gate is not None:
                found = found & gate
            # the pairwise fallback: hinge 1 sees hinge 0's change through a[1][0] (unit rows)
            dt0 = None
            for j, (u, m) in enumerate(zip(us, ms)):
                jv_j = jv[j] if j == 0 else jv[1] + a[1][0] * dt0
                xm, xu = _pair(w_of(m, jv_j), w_of(u, sg[j] * jv_j), diag[m], lo[m], hi[m], x[m],
                               x[u], active[m], active[u], inv[m], sg[j])
                if j == 0:
                    dt0 = (xm - x[m]) + sg[j] * (xu - x[u])
                xm, xu = jnp.where(found, got_m[j], xm), jnp.where(found, got_u[j], xu)
                move(m, (xm - x[m]) + sg[j] * (xu - x[u]))
                x[m], x[u] = xm, xu

        for i in order:
            if i in skip or i in in_block:
                continue
            if i in block_at:
                block(*block_at[i])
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
    x_b = jnp.where(t_m > t_u, hi_m, lo_m)
    # where the servo and the limit ask for the same speed (a knee closing on its limit at its
    # motor's speed), round-off can make ``binds`` and ``t_m > t_u`` disagree: the bound then
    # needs x_u < 0, and clamping x_u to 0 left T at the opposite cap (the bench's lightest
    # walker: knee -80 N m, hip then -238 rad/s; docs/design.md "Non-finite physics"). There the
    # servo alone meets the limit.
    x_b = jnp.where(s * (t_u - x_b) >= 0.0, x_b, jnp.clip(t_u, lo_m, hi_m))
    xm = jnp.where(binds, x_b, xm)
    xu = jnp.where(binds, jnp.maximum(s * (t_u - xm), 0.0), 0.0)
    return jnp.where(act_m, xm, 0.0), xu


# modes of one hinge in ``_hinge_block``: servo met, motor at hi, motor at lo, limit binding
_MODES = ("servo", "hi", "lo", "limit")


def _block_inverses(a):
    """(1 / a00, 1 / a11, 1 / det a) of a 2x2 hinge block, guarded: constant over the sweeps, so
    ``pgs_impulse`` takes them once and every mode's solve in ``_hinge_block`` is multiply-adds."""
    guard = lambda d: 1.0 / jnp.where(jnp.abs(d) > 1e-20, d, 1e-20)
    return guard(a[0][0]), guard(a[1][1]), guard(a[0][0] * a[1][1] - a[0][1] * a[1][0])


def _hinge_block(jv, a, t_old, b_m, b_u, lo, hi, s, act_m, act_u, inv=None):
    """Exact update of one leg's two (limit u, motor m) pairs, each row pair acting along one
    hinge dof (row u = s * row m = s * e_dof), with the other rows' forces held: Gauss-Seidel on
    the hip and knee of a light leg creeps (in M^-1 their rows are nearly colinear), a 2x2 solve
    does not. Per hinge j the total force is T_j = x_m + s x_u and the law is Box2D's servo with
    a limit: w_m = 0 with lo < x_m < hi, or x_m at a bound, and x_u >= 0 complementary to
    w_u >= 0. ``jv`` [2]: J_m . v with the current forces; ``a`` [2][2]: a[j][l] = J_mj M^-1 J_ml^T;
    all others [2] per hinge, as in ``_pair``. The problem is a strictly convex QP in T, so one of
    the 16 combinations of the hinges' modes (``_MODES``) holds; each is a 2x2 linear system, and
    the first that satisfies its inequalities (float32 tolerance) is taken. Returns the new
    (x_m [2], x_u [2], found ()); where none is found (round-off at a mode's edge), x is 0 and
    the caller takes its pairwise update instead. ``inv``: ``_block_inverses(a)``, or None to
    take them here."""
    inv_a0, inv_a1, inv_det = _block_inverses(a) if inv is None else inv
    lo = [jnp.where(act_m[j], lo[j], 0.0) for j in range(2)]  # an inactive motor holds 0
    hi = [jnp.where(act_m[j], hi[j], 0.0) for j in range(2)]
    c = [jv[j] - a[j][0] * t_old[0] - a[j][1] * t_old[1] for j in range(2)]  # jv without them
    # the motor's residual while the limit binds (the velocity is then the limit's): a constant
    w_lim = [b_m[j] - s[j] * b_u[j] for j in range(2)]
    x_lim = [jnp.where(w_lim[j] < 0.0, hi[j], lo[j]) for j in range(2)]
    scale = [1.0 + jnp.abs(c[j]) + jnp.abs(b_m[j]) + jnp.abs(b_u[j]) for j in range(2)]
    f_tol = [1e-5 * (1.0 + hi[j] - lo[j]) for j in range(2)]

    def rhs(j, mode):  # a bound mode fixes T_j; servo and limit fix a[j] . T
        if mode in ("hi", "lo"):
            return hi[j] if mode == "hi" else lo[j]
        return -b_m[j] - c[j] if mode == "servo" else -s[j] * b_u[j] - c[j]

    def solve(m0, m1):  # T of the 2x2 system of modes (m0, m1)
        q0, q1 = rhs(0, m0), rhs(1, m1)
        fix0, fix1 = m0 in ("hi", "lo"), m1 in ("hi", "lo")
        if fix0 and fix1:
            return [q0, q1]
        if fix0:
            return [q0, (q1 - a[1][0] * q0) * inv_a1]
        if fix1:
            return [(q0 - a[0][1] * q1) * inv_a0, q1]
        return [(q0 * a[1][1] - a[0][1] * q1) * inv_det, (a[0][0] * q1 - a[1][0] * q0) * inv_det]

    found = jnp.zeros_like(jv[0], bool)
    out_m = [jnp.zeros_like(jv[0]), jnp.zeros_like(jv[0])]
    out_u = [jnp.zeros_like(jv[0]), jnp.zeros_like(jv[0])]
    for m0 in _MODES:
        for m1 in _MODES:
            t = solve(m0, m1)
            ok = ~found
            xm, xu = [], []
            for j, mode in enumerate((m0, m1)):
                y = c[j] + a[j][0] * t[0] + a[j][1] * t[1]
                w_m, w_u = y + b_m[j], s[j] * y + b_u[j]
                tol = 1e-5 * scale[j]
                free_u = ~act_u[j] | (w_u >= -tol)
                if mode == "servo":
                    ok = ok & act_m[j] & (t[j] >= lo[j] - f_tol[j]) & (t[j] <= hi[j] + f_tol[j]) & free_u
                    xm.append(jnp.clip(t[j], lo[j], hi[j]))
                    xu.append(jnp.zeros_like(t[j]))
                elif mode in ("hi", "lo"):
                    ok = ok & ((w_m <= tol) if mode == "hi" else (w_m >= -tol)) & free_u
                    xm.append(t[j])
                    xu.append(jnp.zeros_like(t[j]))
                else:
                    xl = jnp.where(jnp.abs(w_lim[j]) <= tol, jnp.clip(t[j], lo[j], hi[j]), x_lim[j])
                    push = s[j] * (t[j] - xl)
                    ok = ok & act_u[j] & (push >= -f_tol[j])
                    xm.append(xl)
                    xu.append(jnp.maximum(push, 0.0))
            for j in range(2):
                out_m[j] = jnp.where(ok, xm[j], out_m[j])
                out_u[j] = jnp.where(ok, xu[j], out_u[j])
            found = found | ok
    return out_m, out_u, found
