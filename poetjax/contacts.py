"""Geometry against the terrain polyline: sphere contacts, hull overlap and lidar rays.

The terrain is the boundary of the solid below it, an x-sorted polyline ``(tx, ty)`` of N points
(repeated x = vertical wall), continued flat before its first point. Every query looks only at a
fixed-size window of points found with ``searchsorted``, so cost is independent of N and uniform
under vmap. 2D points are (x, height).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-9
FAR = 1e3  # the distance of a candidate that is switched off
RUN = 4  # the longest run of repeated points of a terrain polyline (terrain.POINTS_PER_STEP)


def _start(tx: jax.Array, x_lo: jax.Array, size: int, back: int = 1) -> jax.Array:
    """First index (int, in [0, N - size]) of a window of ``size`` consecutive points starting
    ``back`` points before the first point at or past ``x_lo``."""
    start = jnp.searchsorted(tx, x_lo, side="left") - back
    return jnp.clip(start, 0, tx.shape[0] - size)


def _window(tx: jax.Array, x_lo: jax.Array, size: int, back: int = 1) -> jax.Array:
    """Indices (size,) of ``_start``'s window."""
    return _start(tx, x_lo, size, back) + jnp.arange(size)


def surface_height(tx: jax.Array, ty: jax.Array, x: jax.Array) -> jax.Array:
    """Height of the ground surface at x (scalar); on a vertical wall, the top of the wall."""
    n = tx.shape[0]
    i = jnp.clip(jnp.searchsorted(tx, x, side="right"), 1, n - 1)  # tx[i-1] <= x < tx[i]
    return _height(tx[i - 1], tx[i], ty[i - 1], ty[i], x)


def _window_height(tx: jax.Array, start: jax.Array, wx: jax.Array, wy: jax.Array,
                   x: jax.Array) -> jax.Array:
    """``surface_height`` at x read from a window (wx, wy) of ``tx``'s points from ``start``,
    bit for bit, without a search: the window holds every point before it at or below x, so its
    own count of them gives the index, provided it also holds the first point past x (true for a
    ``sphere_contact`` window of radius 0, which starts RUN + 1 points before the first at x,
    where at most RUN points share one x; ``tests/test_walker.py`` checks it)."""
    # surface_height's index, counted in the window, then taken relative to it
    i = jnp.clip(start + jnp.sum(wx <= x), 1, tx.shape[0] - 1) - start
    return _height(wx[i - 1], wx[i], wy[i - 1], wy[i], x)


def _height(x0, x1, y0, y1, x):
    """The surface height at x on the segment (x0, y0)-(x1, y1); at x0 exactly, its top."""
    u = jnp.clip((x - x0) / jnp.maximum(x1 - x0, _EPS), 0.0, 1.0)
    h = y0 + u * (y1 - y0)
    # a wall at exactly x: take the highest point with that x (the wall's top)
    on_wall = jnp.abs(x - x0) < 1e-7
    return jnp.where(on_wall, jnp.maximum(h, y0), h)


def sphere_contact(tx: jax.Array, ty: jax.Array, centre: jax.Array, radius: jax.Array,
                   window: int = 12):
    """Signed contact of a sphere (centre (2,), radius ()) with the ground; radius the Python
    float 0.0 for a point (a box corner), whose inside test reads the surface off its window.

    Returns ``(dist, normal, point)``: dist < 0 means penetration depth -dist; normal (2,) points
    from the ground towards the sphere; point (2,) is the deepest point of the sphere (the contact
    position used for the Jacobian).
    """
    # back past a whole run of repeated points: a pit's wall is one slot's run (top, then its
    # bottom repeated), and a centre just past it once saw only the bottom's copies, not the wall
    start = _start(tx, centre[0] - radius, window, back=RUN + 1)
    idx = start + jnp.arange(window)
    # x and y kept apart (no trailing axis of 2): the same arithmetic vectorises ~1.5x faster
    # the ground goes on flat before the polyline's first point: without this segment a foot
    # reaching past x = tx[0] below its height measured a deep contact with that end point
    wx, wy = tx[idx], ty[idx]  # one gather of the window; its segments are its neighbours
    ax = jnp.concatenate([tx[:1] - FAR, wx[:-1]])
    ay = jnp.concatenate([ty[:1], wy[:-1]])
    bx = jnp.concatenate([tx[:1], wx[1:]])
    by = jnp.concatenate([ty[:1], wy[1:]])
    px, py = centre[0], centre[1]
    abx, aby = bx - ax, by - ay
    u = jnp.clip(((px - ax) * abx + (py - ay) * aby) / jnp.maximum(abx * abx + aby * aby, _EPS),
                 0.0, 1.0)
    cx, cy = ax + u * abx, ay + u * aby
    d2 = (px - cx) ** 2 + (py - cy) ** 2
    k = jnp.argmin(d2)
    d = jnp.sqrt(d2[k] + 1e-12)
    # radius 0 (box corners): the window holds the surface's segment (``_window_height``)
    height = (_window_height(tx, start, wx, wy, px) if isinstance(radius, float) and radius == 0.0
              else surface_height(tx, ty, px))
    inside = py < height
    sign = jnp.where(inside, -1.0, 1.0)
    sx, sy = abx[k], aby[k]
    length = jnp.sqrt(sx * sx + sy * sy)
    seg_n = jnp.stack([-sy, sx]) / jnp.maximum(length, _EPS)
    seg_n = jnp.where(length > 1e-6, seg_n, jnp.array([0.0, 1.0]))
    n = jnp.where(d > 1e-6, sign * jnp.stack([px - cx[k], py - cy[k]]) / d, seg_n)
    dist = sign * d - radius
    return dist, n, centre - radius * n


CONVEX_TURN = 0.05  # rad: a terrain vertex whose edges turn downwards by more is a corner


def _distinct(wx, wy, size: int, step: int):
    """For each of the ``size`` points at offsets RUN .. RUN + size - 1 of the window (wx, wy)
    (RUN + size + RUN points: the points themselves with RUN more on each side), the first point
    in direction ``step`` (+-1) that differs from it (repeated points pad the polyline), within
    RUN points: (x, y) arrays (size,)."""
    ox, oy = wx[RUN:RUN + size], wy[RUN:RUN + size]
    px, py = ox, oy
    for k in range(RUN, 0, -1):  # nearest distinct wins: visited last
        jx, jy = wx[RUN + step * k:RUN + step * k + size], wy[RUN + step * k:RUN + step * k + size]
        diff = (jnp.abs(jx - px) + jnp.abs(jy - py)) > _EPS
        ox, oy = jnp.where(diff, jx, ox), jnp.where(diff, jy, oy)
    return ox, oy


def convex_vertices(tx: jax.Array, ty: jax.Array, start: jax.Array, size: int):
    """For the ``size`` consecutive polyline points from index ``start`` (an int in [0, N - size]):
    whether each is a convex corner of the solid (its edges turn downwards by more than
    CONVEX_TURN: a stump's top corners, a stair's nose, a pit's rim; not flat ground), the unit
    bisector (size, 2) of its two edges' outward normals, and the points' x and y (size,). One
    gather of the points and RUN neighbours on each side (clipped at the polyline's ends) serves
    every neighbour look-up."""
    n = tx.shape[0]
    ext = jnp.clip(start - RUN + jnp.arange(size + 2 * RUN), 0, n - 1)
    wx, wy = tx[ext], ty[ext]
    ax, ay = _distinct(wx, wy, size, -1)
    bx, by = _distinct(wx, wy, size, 1)
    vx, vy = wx[RUN:RUN + size], wy[RUN:RUN + size]
    e1x, e1y, e2x, e2y = vx - ax, vy - ay, bx - vx, by - vy
    l1 = jnp.sqrt(e1x * e1x + e1y * e1y)
    l2 = jnp.sqrt(e2x * e2x + e2y * e2y)
    ok = (l1 > 1e-6) & (l2 > 1e-6)
    l1, l2 = jnp.maximum(l1, 1e-6), jnp.maximum(l2, 1e-6)
    cross = (e1x * e2y - e1y * e2x) / (l1 * l2)  # sin of the turn; < 0: clockwise (convex)
    nx, ny = -e1y / l1 - e2y / l2, e1x / l1 + e2x / l2  # outward normals (solid below) summed
    ln = jnp.maximum(jnp.sqrt(nx * nx + ny * ny), 1e-6)
    return ok & (cross < -jnp.sin(CONVEX_TURN)), jnp.stack([nx / ln, ny / ln], -1), vx, vy


def box_vertex_contact(tx: jax.Array, ty: jax.Array, origin: jax.Array, ex: jax.Array,
                       ez: jax.Array, half_w: jax.Array, h: jax.Array, window: int = 24):
    """The VERTEX_CANDS = 2 convex terrain corners deepest in (or nearest to) a leg segment's box.

    The box is ``[-half_w, half_w] x [-h, 0]`` in the frame (origin (2,), unit axes ex, ez (2,)):
    a segment hangs from its joint at ``origin`` along ``-ez``. A terrain corner (a stump's edge, a
    stair's nose, a pit's rim) can poke into a segment with every box corner above ground (and a
    box meets terrain with no box corner inside it only through such a corner); flat or concave
    vertices are left to the box corners. A corner inside the box leaves it through the nearest
    face among those that move the box away from the solid (push direction . the corner's
    bisector > 0), so its normal does not flip as it crosses a thin segment's middle. Returns
    ``(dist (2,), normal (2, 2), point (2, 2))``, each like ``sphere_contact``'s: dist < 0 is the
    depth, normal the direction that moves the box off the corner, point the contact point; two,
    so a box lying across a stump rests on both its top corners (FAR: none). ``window``
    points from the box's lowest x cover a 2.5 m box at 8.6 points per metre.
    """
    sx = jnp.array([-1.0, 1.0, -1.0, 1.0]) * half_w
    sz = jnp.array([0.0, 0.0, 1.0, 1.0]) * h
    x_lo = jnp.min(origin[0] + sx * ex[0] - sz * ez[0])
    convex, bis, vx, vy = convex_vertices(tx, ty, _start(tx, x_lo, window), window)
    v = jnp.stack([vx, vy], -1)  # (window, 2)
    rel = v - origin
    u, t = rel @ ex, rel @ ez
    cu, ct = jnp.clip(u, -half_w, half_w), jnp.clip(t, -h, 0.0)
    out = jnp.sqrt((cu - u) ** 2 + (ct - t) ** 2 + 1e-12)
    # faces: +u side, -u side, bottom, top; the box's push direction leaving through each
    depth = jnp.stack([half_w - u, half_w + u, t + h, -t], -1)  # (window, 4)
    push = jnp.stack([-ex, ex, ez, -ez])  # (4, 2)
    allowed = (bis @ push.T) > 0.0  # (window, 4)
    inside = jnp.all(depth > 0.0, -1)
    face = jnp.argmin(jnp.where(allowed, depth, jnp.inf), -1)
    d_in = jnp.take_along_axis(depth, face[:, None], -1)[:, 0]
    dist = jnp.where(convex, jnp.where(inside, -d_in, out), FAR)
    first = jnp.argmin(dist)
    # the second deepest distinct corner (a repeated point is the same corner)
    same = jnp.abs(v[:, 0] - v[first, 0]) + jnp.abs(v[:, 1] - v[first, 1]) < 1e-6
    ks = jnp.stack([first, jnp.argmin(jnp.where(same, FAR, dist))])

    def pick(k):
        n_out = ((cu[k] - u[k]) * ex + (ct[k] - t[k]) * ez) / out[k]
        point = jnp.where(inside[k], v[k], origin + cu[k] * ex + ct[k] * ez)
        return dist[k], jnp.where(inside[k], push[face[k]], n_out), point

    return jax.vmap(pick)(ks)


def point_inside_polygon(p: jax.Array, poly: jax.Array, margin: float = 0.0) -> jax.Array:
    """Whether point p (2,) lies strictly inside the convex counter-clockwise polygon (V, 2), each
    side pushed out by ``margin`` (m)."""
    e = jnp.roll(poly, -1, axis=0) - poly
    r = p - poly
    cross = e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0]
    return jnp.all(cross > -margin * jnp.linalg.norm(e, axis=-1))


def polygon_hits_ground(tx: jax.Array, ty: jax.Array, poly: jax.Array, window: int = 24,
                        margin: float = 0.0):
    """Whether a convex CCW polygon (V, 2), e.g. the hull, comes within ``margin`` (m) of the solid
    ground (margin 0: overlaps it).

    True when a polygon vertex is below the surface + margin or a terrain vertex (in a window
    around the polygon) lies inside the polygon grown by margin; this catches flat ground, walls
    and stump corners.
    """
    below = jax.vmap(lambda v: v[1] < surface_height(tx, ty, v[0]) + margin)(poly)
    idx = _window(tx, jnp.min(poly[:, 0]) - margin, window, back=1)
    pts = jnp.stack([tx[idx], ty[idx]], -1)
    inside = jax.vmap(point_inside_polygon, in_axes=(0, None, None))(pts, poly, margin)
    return jnp.any(below) | jnp.any(inside)


def raycast(tx: jax.Array, ty: jax.Array, origin: jax.Array, directions: jax.Array,
            max_range: float, window: int = 56) -> jax.Array:
    """Fraction (R,) of ``max_range`` to the NEAREST ground hit along each unit direction (R, 2);
    1 where a ray hits nothing. Rays point forward, so the window starts just behind the origin."""
    idx = _window(tx, origin[0] - 0.05, window, back=1)
    a = jnp.stack([tx[idx[:-1]], ty[idx[:-1]]], -1)  # (S, 2)
    b = jnp.stack([tx[idx[1:]], ty[idx[1:]]], -1)
    e = b - a

    def one(d):
        # origin + t d = a + u e  ->  solve 2x2 per segment
        denom = d[0] * (-e[:, 1]) - d[1] * (-e[:, 0])
        w = a - origin
        t = (w[:, 0] * (-e[:, 1]) - w[:, 1] * (-e[:, 0])) / jnp.where(jnp.abs(denom) > _EPS, denom, 1.0)
        u = (d[0] * w[:, 1] - d[1] * w[:, 0]) / jnp.where(jnp.abs(denom) > _EPS, denom, 1.0)
        hit = (jnp.abs(denom) > _EPS) & (t >= 0.0) & (t <= max_range) & (u >= 0.0) & (u <= 1.0)
        return jnp.min(jnp.where(hit, t, max_range)) / max_range

    return jax.vmap(one)(directions)
