"""The constraint solve of one physics substep of the walker: the rows' layout, the welded warm
start and full projected Gauss-Seidel (``solve``), and the position correction after the step.

``walker.substep`` builds the rows (R = NUM_ROWS, each a (NQ,) row of J): 2 per contact slot
(pyramid edges n +- mu t, or one speculative row), one limit and one motor row per hinge; this
module turns them into forces, Box2D's split of velocity and position iterations (docs/design.md).
The constants here are the physics, not switches: nothing overrides them at run time, and a change
is a source edit, which changes the traced program and so the compilation cache's key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import solver

# ---- generalised coordinates and row layout ---------------------------------------------------
NQ = 7  # rootx, rootz, rooty, hip_l, knee_l, hip_r, knee_r
HINGE_DOFS = np.array([3, 4, 5, 6])
NUM_SLOTS = 8
NUM_ROWS = 2 * NUM_SLOTS + 4 + 4  # contact pyramid edges, joint limits, motors
CONTACT_ROWS = slice(0, 2 * NUM_SLOTS)
LIMIT_ROWS = slice(2 * NUM_SLOTS, 2 * NUM_SLOTS + 4)
MOTOR_ROWS = slice(2 * NUM_SLOTS + 4, NUM_ROWS)
_ROW = range(NUM_ROWS)
# Gauss-Seidel visiting order: motors, then limits, then contacts (the last visited hold best)
ROW_ORDER = tuple(_ROW[MOTOR_ROWS]) + tuple(_ROW[LIMIT_ROWS]) + tuple(_ROW[CONTACT_ROWS])
# each hinge's limit row is colinear with its motor row: solved as exact pairs (solver._pair)
PAIRS = tuple(zip(_ROW[LIMIT_ROWS], _ROW[MOTOR_ROWS]))
UNIT_ROWS = tuple(zip(_ROW[MOTOR_ROWS], HINGE_DOFS))  # a motor row is the unit vector of its dof
# each leg's (hip, knee) pairs, as indices into PAIRS, solved together and exactly
# (solver._hinge_block) while none of that leg's contact rows is active: in the air a light
# leg's two rows are nearly colinear in M^-1 and pairwise Gauss-Seidel does not converge in 8
# sweeps; a leg on the ground keeps the pairwise update, which its contacts, visited after the
# hinges, can answer within the sweeps (design.md, "Non-finite physics")
HINGE_BLOCKS = ((0, 1), (2, 3))

# ---- solver settings: sweeps, and Box2D's slops and position-correction limits ----------------
SOLVER_SWEEPS = 8  # projected Gauss-Seidel sweeps of every pass of ``solve`` (welded and full)
LOCK_PASSES = 2  # welded solves before the full one: the second without the welds the first found pulling
POSITION_SWEEPS = 8  # sweeps of the position correction's projected solve
SWEEP_UNROLL = 2  # sweeps per loop trip of every PGS scan: bit-identical, fewer trips (design.md)
CONTACT_SLOP = 0.0025  # m of skin overlap left uncorrected (Box2D's feet rest 1.75 cm up)
LIMIT_SLOP = 2.0 * np.pi / 180.0  # rad past a limit left uncorrected (Box2D's angular slop)
LIMIT_MAX_CORRECTION = 8.0 * np.pi / 180.0  # rad per substep (Box2D's b2_maxAngularCorrection)
CONTACT_POSITION_FACTOR = 0.5  # of the skin overlap past CONTACT_SLOP corrected per substep
CONTACT_MAX_CORRECTION = 0.05  # m per substep (Box2D's b2_maxLinearCorrection is 0.2 per iteration)


# the largest position change one correction may make per dof (x, z, pitch, hinges: m / rad):
# a bound against an unconverged solve on a light leg (a knee once spun 166 rad without it)
MAX_DQ = np.array([CONTACT_MAX_CORRECTION] * 2 + [LIMIT_MAX_CORRECTION] * 5, np.float32)


def limit_rows(side):
    """The hinges' limit rows (4, NQ): +-e_dof, signed by ``side`` (4,) towards the range."""
    return jnp.eye(NQ)[HINGE_DOFS] * side[:, None]


def position_correction(minv, row_n, dist, side, pos_l, qd, dt):
    """Position change (NQ,) that pushes the contacts' skin overlap past CONTACT_SLOP out by
    CONTACT_POSITION_FACTOR of its depth and rotates a hinge past its limit by more than LIMIT_SLOP
    back (at most LIMIT_MAX_CORRECTION), in one projected solve over the normal and limit rows
    (mass-weighted, as Box2D's position iterations): a correction moves positions only, so it
    adds no velocity. Errors are linearised at the end of the step (dist + dt * row . qd), dt the
    substep (s)."""
    gap = dist + dt * solver.matvec(row_n, qd)  # (NUM_SLOTS,)
    lim = pos_l + dt * side * qd[HINGE_DOFS]  # (4,) signed distance inside the range
    t_c = jnp.minimum(-CONTACT_POSITION_FACTOR * jnp.minimum(gap + CONTACT_SLOP, 0.0),
                      CONTACT_MAX_CORRECTION)
    t_l = jnp.minimum(-jnp.minimum(lim + LIMIT_SLOP, 0.0), LIMIT_MAX_CORRECTION)
    rows = jnp.concatenate([row_n, limit_rows(side)])
    target = jnp.concatenate([t_c, t_l])
    mj = minv @ rows.T
    active = jnp.concatenate([gap < 0.0, lim < 0.0])  # touching contacts hold even at no error
    lam = solver.pgs_impulse(rows, mj, -target, jnp.zeros_like(target),
                             jnp.full_like(target, jnp.inf), jnp.zeros_like(target), active,
                             POSITION_SWEEPS, unroll=SWEEP_UNROLL)
    return jnp.clip(solver.matvec(mj, lam), -MAX_DQ, MAX_DQ)


def solve(mm, minv, qf, rows, reg, aref, lo, hi, active, lam0, qd, side, target_l, welded, dt):
    """Constraint forces (NUM_ROWS,): LOCK_PASSES welded solves, then the full PGS warm-started
    from their guess, SOLVER_SWEEPS sweeps each. A welded solve (``weld_pass``) holds the hinges in ``welded``
    (4,) at their limit velocity (side * target_l) and solves by PGS in the reduced coordinates
    (their dofs eliminated from minv (7, 7)); the welds' torques become the limit forces. A leg
    welded to the hull moves with the hull's mass, which plain Gauss-Seidel at a 360:1 hull/leg
    mass ratio propagates only over many sweeps. A weld whose torque comes out pulling (< 0) is
    let go in the next pass: left to the full PGS, such a weld's contact forces, sized for a leg
    fused to the hull, once flung a 0.015 kg knee to 47 rad/s within its SOLVER_SWEEPS.
    The full solve is a welded pass with nothing welded, so the passes run as one scan: one
    compiled PGS instead of LOCK_PASSES + 1 (compile time)."""
    last = LOCK_PASSES
    none = jnp.zeros(4, bool)
    args = (mm, minv, qf, rows, reg, aref, lo, hi, active)
    ent = solver.entries(rows)  # shared by every pass: extracted once
    gate = legs_airborne(rows, active)  # contact rows only: the same in every pass

    def locks(k, locked, lim):  # pass k's welds: the first's, those still pushing, none at last
        return jnp.where(k == last, none, jnp.where(k == 0, welded, locked & (lim > 0.0)))

    def body(carry, k):
        guess, lim, locked = carry
        # a weld still pulling after the last welded pass was wrong, and so are the forces it
        # carried (a light shin's contact loaded with the hull's weight): the full solve then
        # starts from the step's own warm start instead (docs/design.md, "Non-finite physics");
        # the PGS clips and masks it as it does every start
        wrong = jnp.any(locked & (lim < 0.0))
        guess = jnp.where((k == last) & wrong, lam0, guess)
        locked = locks(k, locked, lim)
        guess, lim = weld_pass(*args, ent, gate, guess, qd, side, target_l, locked,
                               SOLVER_SWEEPS, dt)
        return (guess, lim, locked), None

    (guess, _, _), _ = jax.lax.scan(body, (lam0, jnp.zeros(4), welded), jnp.arange(last + 1))
    return guess


def legs_airborne(rows, active):
    """Per ``HINGE_BLOCKS`` block (a leg): True where none of the active contact rows acts on
    its hip or knee (a contact row on one leg has zeros in the other leg's hinge columns)."""
    rc, ac = rows[CONTACT_ROWS], active[CONTACT_ROWS]
    out = []
    for k0, k1 in HINGE_BLOCKS:
        dofs = HINGE_DOFS[[k0, k1]]
        on_leg = (rc[:, dofs[0]] != 0.0) | (rc[:, dofs[1]] != 0.0)
        out.append(~jnp.any(ac & on_leg))
    return out


def weld_pass(mm, minv, qf, rows, reg, aref, lo, hi, active, ent, gate, lam0, qd, side,
              target_l, locked, sweeps, dt):
    """One welded solve of ``solve``: (guess (NUM_ROWS,), weld torques (4,) signed so
    that > 0 pushes away from the limit). ``ent``: ``solver.entries(rows)`` and ``gate``:
    ``legs_airborne(rows, active)``, both shared by the passes (a weld changes no contact row)."""
    v_weld = side * target_l
    acc = jnp.where(locked, (v_weld - qd[HINGE_DOFS]) / dt, 0.0)  # prescribed hinge accelerations
    a_l = jnp.zeros(NQ).at[HINGE_DOFS].set(acc)
    minv_r = minv
    for j, dof in enumerate(HINGE_DOFS):  # eliminate each welded dof from the inverse (Schur)
        u = minv_r[:, dof]
        down = jnp.outer(u, u) / jnp.maximum(u[dof], 1e-12)
        minv_r = jnp.where(locked[j], minv_r - down, minv_r)
    f = qf - solver.matvec(mm[:, HINGE_DOFS], acc)  # qf - mm @ a_l
    mj1 = minv_r @ rows.T
    b1 = solver.matvec(rows, solver.matvec(minv_r, f) + a_l) - aref
    # a welded hinge's limit and motor rows have no effect in the reduced coordinates
    act1 = active & ~jnp.concatenate([jnp.zeros(2 * NUM_SLOTS, bool), locked, locked])
    lam1 = solver.pgs_impulse(ent, mj1, b1, lo, hi, lam0, act1, sweeps, ROW_ORDER, PAIRS, side,
                              reg, UNIT_ROWS, unroll=SWEEP_UNROLL, blocks=HINGE_BLOCKS,
                              block_gate=gate)
    q_c = solver.matvec(rows.T, lam1)
    qdd = solver.matvec(minv_r, f + q_c) + a_l
    tau = solver.matvec(mm[HINGE_DOFS], qdd) - qf[HINGE_DOFS] - q_c[HINGE_DOFS]  # weld torques
    mr = MOTOR_ROWS
    m0 = jnp.clip(lam0[mr], lo[mr], hi[mr])
    lim = side * (tau - m0)
    guess = jnp.concatenate([lam1[CONTACT_ROWS],
                             jnp.where(locked, jnp.maximum(lim, 0.0), lam1[LIMIT_ROWS]),
                             jnp.where(locked, m0, lam1[mr])])
    return guess, jnp.where(locked, lim, 0.0)
