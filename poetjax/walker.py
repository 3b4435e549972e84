"""The planar bipedal walker as a Brax generalized-backend ``System`` whose legs are data.

One MJCF template is parsed once (``template()``); ``with_morphology(sys, legs)`` is a pure,
vmappable function that replaces only the fields the leg sizes change. ``substep`` advances one
10 ms physics step: brax.generalized kinematics, bias forces, mass matrix and semi-implicit Euler
integration, with our own terrain contacts, joint limits and Box2D-like motors as constraint rows,
solved together by ``constraints.solve`` (projected Gauss-Seidel, warm-started by a solve with the
hinges at their limits welded; see docs/design.md for why each piece deviates from stock brax).

Frames: world x forward, z up; the walker moves in the x-z plane. 2D terrain points are (x, z).
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from brax import base as brax_base
from brax import kinematics
from brax import math as bmath
from brax.generalized import base as gbase
from brax.generalized import dynamics, integrator, mass
from brax.generalized.constraint import point_jacobian
from brax.io import mjcf

from poetjax import constraints, contacts, solver
from poetjax.constraints import (CONTACT_ROWS, CONTACT_SLOP, HINGE_DOFS, LIMIT_ROWS, NQ,
                                 NUM_ROWS, NUM_SLOTS)
from poetjax.morphology import DEFAULT_LEGS, SCALE

# ---- constants of the original walker (docs/spec.md §1), SI units unless stated -----------------
FPS = 50
DT = 0.01  # physics time step (Box2D original: one 20 ms step per frame)
SUBSTEPS = 2  # physics steps per env step: 2 x 10 ms = 20 ms
GRAVITY = 10.0
HULL_POLY_PX = np.array([(-30, 9), (6, 9), (34, 1), (34, -8), (-30, -8)], np.float64)[::-1]
HULL_POLY = (HULL_POLY_PX / SCALE).astype(np.float32)  # CCW in (x, z), metres
HULL_DENSITY = 5.0
LEG_DENSITY = 1.0
HIP_ANCHOR_Z = -8.0 / SCALE
HIP_LIMIT = (-0.8, 1.1)
# Box2D creates leg i (i = -1, +1) at angle i * 0.05 and its hip joint keeps that as its reference
# angle: hip angle 0 (and the limits, and the observation) mean a thigh splayed by -0.05 / +0.05 rad
# from the hull. The thigh frames carry the same rotation here (knees: reference 0).
HIP_REFERENCE = (-0.05, 0.05)
KNEE_LIMIT = (-1.6, -0.1)
SPEED_HIP, SPEED_KNEE = 4.0, 6.0
MOTOR_TORQUE = 80.0
FRICTION = float(np.sqrt(2.5 * 0.2))  # Box2D mixes frictions by geometric mean: terrain 2.5, legs 0.2
SPECULATIVE_MARGIN = 0.25  # m
CONTACT_SKIN = 0.02  # m: Box2D's polygon radius + edge radius; contact acts within it
SWEEP_TOL = 0.005  # m: a predicted contact this much deeper than the linear one replaces it
SWEEP_ANGLE = 0.1  # rad: ... when its normal differs by more (another feature of the terrain)
SPECULATIVE_DEPTH = 0.001  # m inside the skin a speculative row lets its corner land (< CONTACT_SLOP)
LIMIT_MARGIN = 0.1  # rad: a limit this close may not be crossed within a substep (speculative)
# Box2D's split: the rows are velocity constraints (a touching corner may not close in further, a
# violated limit may not be violated further); overlaps and violated limits are corrected in
# positions after the step (constraints.position_correction), not by velocity added to the rows

LIMIT_LO = np.array([HIP_LIMIT[0], KNEE_LIMIT[0], HIP_LIMIT[0], KNEE_LIMIT[0]], np.float32)
LIMIT_HI = np.array([HIP_LIMIT[1], KNEE_LIMIT[1], HIP_LIMIT[1], KNEE_LIMIT[1]], np.float32)
MOTOR_SPEED = np.array([SPEED_HIP, SPEED_KNEE, SPEED_HIP, SPEED_KNEE], np.float32)
# Each leg segment (links 1..4 = thigh_l, shin_l, thigh_r, shin_r) collides as its Box2D box w x h:
# its contact candidates are the box's four corners (top -w/2, top +w/2, bottom -w/2, bottom +w/2)
# against the terrain polyline and the two convex terrain corners deepest in (or nearest to) the box
# (a stump's edge against a shin's side). The NUM_SLOTS deepest of the NUM_CAND candidates get
# constraint rows each substep.
SEG_LINK = np.array([1, 2, 3, 4])
CAND_PER_SEG = 6  # 4 box corners, then 2 terrain corners
NUM_CAND = 4 * CAND_PER_SEG
CAND_LINK = np.repeat(SEG_LINK, CAND_PER_SEG)
CORNER_U = np.array([-0.5, 0.5, -0.5, 0.5], np.float32)  # times w, along the segment's x axis
CORNER_T = np.array([0.0, 0.0, -1.0, -1.0], np.float32)  # times h, along its z axis (joint at 0)
# stored forces (warm start): two pyramid rows per candidate, then the limit and motor rows
NUM_LAM = 2 * NUM_CAND + 8
CORNER_CANDS = np.flatnonzero(np.arange(NUM_CAND) % CAND_PER_SEG < 4)  # (16,) box corners
VERTEX_CANDS = np.flatnonzero(np.arange(NUM_CAND) % CAND_PER_SEG >= 4)  # (8,) terrain corners
SHIN_CANDS = np.stack([np.arange(CAND_PER_SEG, 2 * CAND_PER_SEG),  # (2, CAND_PER_SEG) per shin
                       np.arange(3 * CAND_PER_SEG, 4 * CAND_PER_SEG)])


def _polygon_mass(poly: np.ndarray, density: float):
    """Mass, centroid (2,) and moment of inertia about the centroid of a 2D polygon lamina."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    area = cr.sum() / 2
    cx = ((x + xn) * cr).sum() / (6 * area)
    cy = ((y + yn) * cr).sum() / (6 * area)
    i_origin = density * (cr * (x * x + x * xn + xn * xn + y * y + y * yn + yn * yn)).sum() / 12
    m = density * abs(area)
    return m, np.array([cx, cy]), abs(i_origin) - m * (cx * cx + cy * cy)


HULL_MASS, HULL_COM, HULL_INERTIA = _polygon_mass(HULL_POLY.astype(np.float64), HULL_DENSITY)


def _segment(w_px, h_px):
    w, h = w_px / SCALE, h_px / SCALE
    m = LEG_DENSITY * w * h
    return m, m * (w * w + h * h) / 12.0, w, h


def _xml() -> str:
    """MJCF of the default walker: a planar root (slide x, slide z, hinge y) and four hinges."""
    legs = DEFAULT_LEGS
    parts = []
    for side, off, ref in (("l", 0, HIP_REFERENCE[0]), ("r", 4, HIP_REFERENCE[1])):
        mu, iu, wu, hu = _segment(legs[off], legs[off + 1])
        ml, il, wl, hl = _segment(legs[off + 2], legs[off + 3])
        parts.append(f"""
      <body name="thigh_{side}" pos="0 0 {HIP_ANCHOR_Z}" axisangle="0 -1 0 {ref}">
        <joint name="hip_{side}" type="hinge" axis="0 -1 0" range="{HIP_LIMIT[0]} {HIP_LIMIT[1]}"/>
        <inertial pos="0 0 {-hu / 2}" mass="{mu}" diaginertia="{iu} {iu} {iu}"/>
        <geom name="thigh_{side}" type="capsule" size="{wu / 2} {max(hu / 2 - wu / 2, 1e-3)}"
              pos="0 0 {-hu / 2}" contype="0" conaffinity="0"/>
        <body name="shin_{side}" pos="0 0 {-hu}">
          <joint name="knee_{side}" type="hinge" axis="0 -1 0" range="{KNEE_LIMIT[0]} {KNEE_LIMIT[1]}"/>
          <inertial pos="0 0 {-hl / 2}" mass="{ml}" diaginertia="{il} {il} {il}"/>
          <geom name="shin_{side}" type="capsule" size="{wl / 2} {max(hl / 2 - wl / 2, 1e-3)}"
                pos="0 0 {-hl / 2}" contype="0" conaffinity="0"/>
        </body>
      </body>""")
    hx = (HULL_POLY[:, 0].max() - HULL_POLY[:, 0].min()) / 2
    hz = (HULL_POLY[:, 1].max() - HULL_POLY[:, 1].min()) / 2
    return f"""
<mujoco model="poetjax_walker">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{DT}" gravity="0 0 {-GRAVITY}"/>
  <default><joint armature="0" damping="0" limited="true"/></default>
  <worldbody>
    <body name="hull" pos="0 0 0">
      <joint name="rootx" type="slide" axis="1 0 0" limited="false"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false"/>
      <joint name="rooty" type="hinge" axis="0 -1 0" limited="false"/>
      <inertial pos="{HULL_COM[0]} 0 {HULL_COM[1]}" mass="{HULL_MASS}"
                diaginertia="{HULL_INERTIA} {HULL_INERTIA} {HULL_INERTIA}"/>
      <geom name="hull" type="box" size="{hx} 0.1 {hz}" pos="{HULL_COM[0]} 0 {HULL_COM[1]}"
            contype="0" conaffinity="0"/>{''.join(parts)}
    </body>
  </worldbody>
  <actuator>
    <motor joint="hip_l"/><motor joint="knee_l"/><motor joint="hip_r"/><motor joint="knee_r"/>
  </actuator>
</mujoco>"""


@functools.lru_cache(maxsize=1)
def template() -> brax_base.System:
    """The default walker System (parsed once). ``matrix_inv_iterations=1`` makes brax's integrator
    use the inverse mass matrix we supply instead of a LAPACK solve."""
    with jax.ensure_compile_time_eval():  # safe to call first from inside a trace
        sys = mjcf.loads(_xml())
        sys = jax.tree.map(np.asarray, sys)  # host constants, never tracers
    return sys.replace(matrix_inv_iterations=1, solver_iterations=constraints.SOLVER_SWEEPS)


def _morph_fields(legs: jax.Array) -> dict:
    """The System fields that depend on legs (8,) pixels, keyed by tree_replace paths."""
    legs = jnp.asarray(legs, jnp.float32)
    w = legs[0::2] / SCALE  # (4,) segment widths, metres: thigh_l, shin_l, thigh_r, shin_r
    h = legs[1::2] / SCALE
    m = LEG_DENSITY * w * h
    inr = m * (w * w + h * h) / 12.0
    z3 = jnp.zeros(4)
    com = jnp.stack([z3, z3, -h / 2], -1)  # (4, 3) segment centre in its link frame
    hip = jnp.array([0.0, 0.0, HIP_ANCHOR_Z])
    # link frames: hull at origin; thighs at the hip anchor; shins at the bottom of their thigh
    link_pos = jnp.stack([jnp.zeros(3), hip, jnp.array([0.0, 0.0, -1.0]) * h[0], hip,
                          jnp.array([0.0, 0.0, -1.0]) * h[2]])
    sys = template()
    masses = jnp.concatenate([jnp.array([HULL_MASS], jnp.float32), m])
    inertia = jnp.concatenate([sys.link.inertia.i[:1], inr[:, None, None] * jnp.eye(3)[None]])
    ipos = jnp.concatenate([sys.link.inertia.transform.pos[:1], com])
    half = jnp.maximum(h / 2 - w / 2, 1e-3)
    geom_size = jnp.stack([w / 2, half, jnp.zeros(4)], -1)
    g = jnp.asarray(sys.geom_size)
    return {
        "link.transform.pos": link_pos,
        "link.inertia.mass": masses,
        "link.inertia.i": inertia,
        "link.inertia.transform.pos": ipos,
        "body_pos": jnp.concatenate([jnp.zeros((1, 3)), link_pos]),
        "body_mass": jnp.concatenate([jnp.zeros(1), masses]),
        "body_ipos": jnp.concatenate([jnp.zeros((1, 3)), ipos]),
        "body_inertia": jnp.concatenate([jnp.zeros((1, 3)), jnp.diagonal(inertia, 0, 1, 2)]),
        "geom_size": jnp.concatenate([g[:1], geom_size]),
        "geom_pos": jnp.concatenate([jnp.asarray(sys.geom_pos)[:1], com]),
        "geom_rbound": jnp.concatenate([jnp.asarray(sys.geom_rbound)[:1], half + w / 2]),
    }


def _invweights(sys: brax_base.System):
    """MuJoCo's invweight0 quantities at q = 0 (mj_setConst): dof = diag(M^-1); link = mean
    translational diagonal of J M^-1 J^T at the link's centre of mass."""
    q = jnp.zeros(NQ)
    x, xd = kinematics.forward(sys, q, q)
    st = dynamics.transform_com(sys, gbase.State.init(q, q, x, xd))
    minv = solver.spd_inverse(mass.matrix(sys, st))
    xi = x.vmap().do(sys.link.inertia.transform)
    jac = jax.vmap(point_jacobian, in_axes=(None, None, None, 0, 0))(
        sys, st.root_com, st.cdof, xi.pos, jnp.arange(sys.num_links()))
    lin = jnp.einsum("lia,ij,lja->l", jac.vel, minv, jac.vel) / 3.0
    return jnp.diagonal(minv), lin


def with_morphology(sys: brax_base.System, legs: jax.Array) -> brax_base.System:
    """A copy of the template ``sys`` with the body defined by legs (8,) pixels.

    Replaces segment geometry, knee offsets, masses, inertias and the derived invweights; no MJCF
    parse, so it jits and vmaps (``jax.vmap(with_morphology, (None, 0))`` batches bodies).
    """
    new = sys.tree_replace(_morph_fields(legs))
    dof_iw, link_iw = _invweights(new)
    return new.tree_replace({"dof.invweight": dof_iw, "link.invweight": link_iw})


def body_system(legs: jax.Array) -> brax_base.System:
    """The System for one body (legs (8,)) used inside the physics step: fields are replaced on
    the template constant, so under vmap only these small arrays are batched."""
    return template().tree_replace(_morph_fields(legs))


def segment_sizes(legs: jax.Array):
    """Widths and heights (4,) in metres of thigh_l, shin_l, thigh_r, shin_r."""
    legs = jnp.asarray(legs, jnp.float32)
    return legs[0::2] / SCALE, legs[1::2] / SCALE


def segment_frames(x: brax_base.Transform):
    """World (x, z) joint origins and unit axes ex, ez (4, 2 each) of the four segments."""
    rot = x.rot[SEG_LINK]
    pick = jnp.array([0, 2])
    ex = jax.vmap(bmath.rotate, (None, 0))(jnp.array([1.0, 0.0, 0.0]), rot)[:, pick]
    ez = jax.vmap(bmath.rotate, (None, 0))(jnp.array([0.0, 0.0, 1.0]), rot)[:, pick]
    return x.pos[SEG_LINK][:, pick], ex, ez


def box_corners(legs: jax.Array, x: brax_base.Transform) -> jax.Array:
    """World (x, z) corners (4 segments, 4 corners, 2) of the leg boxes, in CORNER_U/T order."""
    w, h = segment_sizes(legs)
    o, ex, ez = segment_frames(x)
    u = CORNER_U[None, :] * w[:, None]
    t = CORNER_T[None, :] * h[:, None]
    return o[:, None] + u[..., None] * ex[:, None] + t[..., None] * ez[:, None]


def candidates(tx, ty, legs, x: brax_base.Transform):
    """Contact candidates of the leg boxes: (dist (NUM_CAND,), normal (NUM_CAND, 2), point
    (NUM_CAND, 2)), per segment its 4 corners then the 2 convex terrain corners deepest in (or
    nearest to) its box; dist < 0 is depth."""
    w, h = segment_sizes(legs)
    corners = box_corners(legs, x).reshape(-1, 2)
    dc, nc, pc = jax.vmap(contacts.sphere_contact, in_axes=(None, None, 0, None))(
        tx, ty, corners, 0.0)
    o, ex, ez = segment_frames(x)
    dv, nv, pv = jax.vmap(contacts.box_vertex_contact, in_axes=(None, None, 0, 0, 0, 0, 0))(
        tx, ty, o, ex, ez, w / 2, h)
    cat = lambda c, v: jnp.concatenate([c.reshape((4, 4) + c.shape[1:]), v], 1).reshape(
        (NUM_CAND,) + c.shape[1:])
    return cat(dc, dv), cat(nc, nv), cat(pc, pv)


def swept_candidates(tx, ty, legs, x: brax_base.Transform, xd: brax_base.Motion):
    """``candidates`` with Box2D's continuous collision: a box corner that the step's motion
    would carry into a terrain feature other than its nearest one (a shin swung into a stair's
    riser, a foot across a pit's wall) gets that feature instead, as a speculative contact.

    Each corner is moved on by DT times its current velocity (xd: the links' world motion). Where
    it lands deeper than its current contact's linear prediction by SWEEP_TOL, against a
    feature facing another way (normals more than SWEEP_ANGLE apart), it takes the predicted
    contact's normal, and its gap now along that normal (at least the skin: a speculative row,
    never a touching one); touching corners are kept. On flat ground every normal is the
    ground's, so nothing is replaced. The terrain corners' own candidates (a stump's edge against
    a box's side) keep their current geometry: a box side moves no faster than its corners."""
    dist, normal, point = candidates(tx, ty, legs, x)
    c = jnp.asarray(CORNER_CANDS)
    now = point[c]  # a box corner's contact point is the corner itself (radius 0)
    link = np.repeat(SEG_LINK, 4)
    r = jax.vmap(_to3)(now) - x.pos[link]
    vel = xd.vel[link] + jnp.cross(xd.ang[link], r)  # (16, 3) world velocities of the corners
    moved = now + DT * vel[:, jnp.array([0, 2])]
    dist_p, normal_p, _ = jax.vmap(contacts.sphere_contact, in_axes=(None, None, 0, None))(
        tx, ty, moved, 0.0)
    d0, n0 = dist[c], normal[c]
    lin = d0 + (n0 * (moved - now)).sum(-1)
    gap_p = jnp.maximum(dist_p - (normal_p * (moved - now)).sum(-1), CONTACT_SKIN)
    swept = ((d0 >= CONTACT_SKIN) & (dist_p < lin - SWEEP_TOL)
             & ((normal_p * n0).sum(-1) < np.cos(SWEEP_ANGLE)))
    dist = dist.at[c].set(jnp.where(swept, gap_p, d0))
    normal = normal.at[c].set(jnp.where(swept[:, None], normal_p, n0))
    return dist, normal, point


@flax.struct.dataclass
class Physics:
    """Physics state of one walker: q, qd (7,) and the previous constraint forces (NUM_LAM,):
    two pyramid rows per contact candidate, then the limit and motor rows."""

    q: jax.Array
    qd: jax.Array
    lam: jax.Array


def leg_depth(legs: jax.Array) -> jax.Array:
    """Depth (m) of the lowest leg-box corner below the hull origin with the hull level and all
    joint angles 0 (thighs at their Box2D reference angles ``HIP_REFERENCE``, knees straight)."""
    w, h = segment_sizes(legs)
    deepest = []
    for leg, ref in enumerate(HIP_REFERENCE):
        c, s = np.cos(ref), abs(np.sin(ref))
        wt, ws, ht, hs = w[2 * leg], w[2 * leg + 1], h[2 * leg], h[2 * leg + 1]
        deepest.append(jnp.maximum(ht * c + wt / 2 * s, (ht + hs) * c + ws / 2 * s))
    return -HIP_ANCHOR_Z + jnp.maximum(*deepest)


def initial_q(legs: jax.Array, ground_z: jax.Array, x0: float,
              clearance: float = CONTACT_SKIN + 0.01):
    """Generalised position (7,) with all joint angles 0 (legs down at Box2D's reference splay)
    and the lowest box corner ``clearance`` above ``ground_z`` (default: 1 cm above the contact
    skin): hull origin at x0."""
    z0 = ground_z + leg_depth(legs) + clearance
    return jnp.array([x0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).at[1].set(z0)


def _to3(v2):
    return jnp.array([v2[0], 0.0, v2[1]])


def _kin(sys, q, qd):
    x, xd = kinematics.forward(sys, q, qd)
    st = dynamics.transform_com(sys, gbase.State.init(q, qd, x, xd))
    return x, st


def hull_polygon(q: jax.Array) -> jax.Array:
    """World (x, z) vertices (5, 2) of the hull for generalised position q (7,)."""
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    rot = jnp.array([[c, -s], [s, c]])
    return q[:2] + jnp.asarray(HULL_POLY) @ rot.T


def substep(sys, legs, tx, ty, phys: Physics, target: jax.Array, cap: jax.Array,
            push: jax.Array):
    """One 10 ms physics step. target/cap (4,): motor speed targets and torque caps; push (): hull
    x force. Returns the new Physics and the candidates' signed distances (NUM_CAND,): before the
    step, and for the candidates that had rows the smaller of that and the distance after it
    (linearised: dist + DT * normal velocity), so no extra geometry pass is needed."""
    q, qd = phys.q, phys.qd
    x, st = _kin(sys, q, qd)
    mm = mass.matrix(sys, st)
    minv = solver.spd_inverse(mm)
    st = st.replace(mass_mx=mm, mass_mx_inv=minv)
    tau = jnp.zeros(NQ).at[0].set(push)
    qf = dynamics.forward(sys, st, tau)

    # --- terrain contacts: the NUM_SLOTS deepest candidates; two pyramid edges (n +- mu t) per
    # touching one; one within SPECULATIVE_MARGIN above the ground gets one frictionless
    # speculative row that forbids closing the gap by more than dist in this step (stops fast
    # impacts at the surface). Warm start: each candidate's own forces of the last substep.
    dist_all, normal_all, point_all = swept_candidates(tx, ty, legs, x, st.xd)
    dist_all = dist_all - CONTACT_SKIN  # gap to the contact surface (Box2D's skins)
    sel = jnp.sort(jax.lax.top_k(-dist_all, NUM_SLOTS)[1])
    dist, normal, point = dist_all[sel], normal_all[sel], point_all[sel]
    lam_c = phys.lam[: 2 * NUM_CAND].reshape(NUM_CAND, 2)
    lam_prev = jnp.concatenate([lam_c[sel].reshape(-1), phys.lam[2 * NUM_CAND:]])
    jac = jax.vmap(point_jacobian, in_axes=(None, None, None, 0, 0))(
        sys, st.root_com, st.cdof, jax.vmap(_to3)(point), jnp.asarray(CAND_LINK)[sel])
    jx, jz = jac.vel[..., 0], jac.vel[..., 2]  # (NUM_SLOTS, NQ): the planar rows of the Jacobian
    row_n = jx * normal[:, None, 0] + jz * normal[:, None, 1]
    row_t = jx * normal[:, None, 1] - jz * normal[:, None, 0]  # along (n_z, -n_x)
    touching = dist < 0.0
    spec = (~touching) & (dist < SPECULATIVE_MARGIN)
    row0 = jnp.where(spec[:, None], row_n, row_n + FRICTION * row_t)
    row1 = row_n - FRICTION * row_t
    rows_c = jnp.stack([row0, row1], 1).reshape(-1, NQ)
    pos_c = jnp.repeat(dist, 2)
    act_c = jnp.stack([touching | spec, touching], 1).reshape(-1)
    spec_r = jnp.stack([spec, jnp.zeros_like(spec)], 1).reshape(-1)
    # a speculative row lets its corner land just inside the skin, touching (with friction) and
    # left there by the position solve: stopped at the surface, a foot rested on frictionless
    # speculative rows, and random controllers fell ~30 % sooner than in Box2D
    vel_c = solver.matvec(rows_c, qd)
    aref_spec = (-(jnp.maximum(pos_c, 0.0) + SPECULATIVE_DEPTH) / DT - vel_c) / DT

    # --- joint limits on the four hinges: hard, speculative rows ----------------------------
    # a limit within LIMIT_MARGIN may not be crossed in this step; a violated one may not be
    # violated further (and is rotated back by the position solve after the step). Soft limits
    # cannot hold an 80 N m motor on a light leg.
    qh = q[HINGE_DOFS]
    pmin, pmax = qh - LIMIT_LO, LIMIT_HI - qh
    pos_l = jnp.minimum(pmin, pmax)
    side = jnp.where(pmin < pmax, 1.0, -1.0)
    rows_l = constraints.limit_rows(side)
    act_l = pos_l < LIMIT_MARGIN
    target_l = -jnp.where(pos_l >= 0.0, pos_l, 0.0 * pos_l) / DT  # a violated limit: held (signed 0)
    aref_l = (target_l - side * qd[HINGE_DOFS]) / DT  # (target_l - rows_l @ qd) / DT

    # --- hard contact rows: a touching corner may not close in further (Box2D's velocity
    # constraint), unregularised; its overlap past CONTACT_SLOP is removed by the position solve
    # (v_zero: the signed zero these rows have always had, -0.0 or +0.0 by depth; the chaotic
    # episodes carry even a zero's sign, so it is kept and the step stays bit-identical)
    v_zero = -0.0 * jnp.minimum(pos_c + CONTACT_SLOP, 0.0)
    aref_c = jnp.where(spec_r, aref_spec, (v_zero - vel_c) / DT)
    rows_s = jnp.concatenate([rows_c, rows_l])
    aref_s = jnp.concatenate([aref_c, aref_l])

    # --- motors: velocity servo with a torque cap (Box2D's motor), solved with the rest -----
    rows_m = jnp.eye(NQ)[HINGE_DOFS]
    aref_m = (target - qd[HINGE_DOFS]) / DT

    rows = jnp.concatenate([rows_s, rows_m])  # (NUM_ROWS, 7)
    reg = None  # hard rows carry no regularisation
    active = jnp.concatenate([act_c, act_l, jnp.ones(4, bool)])
    inf = jnp.full(rows_s.shape[0], jnp.inf)
    lo = jnp.concatenate([jnp.zeros(rows_s.shape[0]), -cap])
    hi = jnp.concatenate([inf, cap])
    # weld the hinges whose limit pushed in the last substep (or that are past it) unless their
    # motor now pulls away from the limit
    welded = act_l & ((lam_prev[LIMIT_ROWS] > 0) | (pos_l < 0)) & (side * target <= 0)
    lam = constraints.solve(mm, minv, qf, rows, reg, jnp.concatenate([aref_s, aref_m]), lo, hi,
                            active, lam_prev, qd, side, target_l, welded, DT)

    st = st.replace(qf_smooth=qf, qf_constraint=solver.matvec(rows.T, lam))
    st = integrator.integrate(sys, st)
    dq = DT * st.qd  # the step's own position change (linearised)
    fix = constraints.position_correction(minv, row_n, dist, side, pos_l, st.qd, DT)
    st = st.replace(q=st.q + fix)
    dq = dq + fix
    stored = jnp.zeros((NUM_CAND, 2)).at[sel].set(lam[CONTACT_ROWS].reshape(NUM_SLOTS, 2))
    after = dist + solver.matvec(row_n, dq)
    dist_out = dist_all.at[sel].set(jnp.minimum(dist, after))
    return Physics(q=st.q, qd=st.qd, lam=jnp.concatenate([stored.reshape(-1), lam[NUM_ROWS - 8:]])
                   ), dist_out


def leg_distances(sys, legs, tx, ty, q):
    """Signed ground distances (NUM_CAND,) of the leg boxes' contact candidates at position q."""
    x, _ = kinematics.forward(sys, q, jnp.zeros(NQ))
    return candidates(tx, ty, legs, x)[0]
