"""Exact Euclidean projections of an action onto the sets the safety filter certifies.

All functions act on one action x (m,) and scalars; callers vmap. They are pure, jit- and
vmap-able, and return no NaN for finite inputs. C denotes the feasible set
{a : g . a >= b, low <= a <= high} (the box alone when g is None).

    project_halfspace_box   min_a |a - x|^2                          over C
    project_soft            min_a |a - x|^2 + p max(0, q . a + r)^2  over C

The second is the filter's CLF-CBF program with the Lyapunov slack eliminated
(delta = max(0, q . a + r)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array
_BISECTIONS = 24  # rounds of the general-m soft projection before its final interpolation


def dot(x: Array, y: Array) -> Array:
    """x . y over the last axis. Written as a sum of products rather than `@`: vmapped over envs,
    XLA:CPU runs a tiny dot_general as its own small matrix product, while this fuses."""
    return jnp.sum(x * y, axis=-1)


def project_halfspace_box(x: Array, g: Array, b: Array, low: Array, high: Array) -> tuple[Array, Array, Array]:
    """Exact Euclidean projection onto {a : g . a >= b, low <= a <= high}.

    Solves  min_a |a - x|^2  s.t.  g . a >= b,  low <= a <= high.  By the KKT conditions the
    solution is a(lam) = clip(x + lam g, low, high) for the smallest lam >= 0 with
    g . a(lam) >= b; g . a(lam) is non-decreasing and piecewise linear in lam with kinks where a
    coordinate meets a bound, so evaluating it at the kinks and interpolating between the two
    that bracket b gives lam exactly, in O(m) (no sort: monotonicity identifies the bracket).

    Args:
      x: (m,) point to project (may lie outside the box).
      g, b: the halfspace g . a >= b, g of shape (m,), b scalar.
      low, high: (m,) bounds, low <= high.

    Returns:
      (a, lam, feasible): the projection (m,); the multiplier lam >= 0; feasible is False when
      no point of the box satisfies the halfspace, and a is then the box point maximising g . a
      (coordinates with g_i = 0 take clip(x_i)).
    """
    # Kinks of lam -> clip(x + lam g): where each coordinate enters or leaves [low, high].
    safe_g = jnp.where(g == 0.0, 1.0, g)
    kinks = jnp.concatenate([(low - x) / safe_g, (high - x) / safe_g])
    kinks = jnp.where(jnp.concatenate([g, g]) == 0.0, 0.0, kinks)
    lams = jnp.concatenate([jnp.zeros(1, x.dtype), jnp.maximum(kinks, 0.0)])
    phi = dot(jnp.clip(x[None, :] + lams[:, None] * g[None, :], low, high), g)  # non-decreasing in lam
    best, feasible = _box_argmax(x, g, b, low, high)
    # phi is monotone, so the kinks bracketing the crossing are the smallest one where the
    # halfspace holds and the largest one where it does not; phi is linear between them.
    above = phi >= b
    lam_hi = jnp.min(jnp.where(above, lams, jnp.inf))
    lam_lo = jnp.max(jnp.where(above, -jnp.inf, lams))
    phi_hi = jnp.min(jnp.where(above, phi, jnp.inf))
    phi_lo = jnp.max(jnp.where(above, -jnp.inf, phi))
    dphi = phi_hi - phi_lo
    ok = jnp.isfinite(lam_hi) & jnp.isfinite(lam_lo) & (dphi > 0)
    frac = jnp.where(ok, (b - phi_lo) / jnp.where(ok, dphi, 1.0), 0.0)
    lam = jnp.where(ok, lam_lo + jnp.clip(frac, 0.0, 1.0) * (lam_hi - lam_lo), 0.0)
    lam = jnp.where(phi[0] >= b, 0.0, lam)
    a = jnp.where(feasible, jnp.clip(x + lam * g, low, high), best)
    return a, jnp.where(feasible, lam, 0.0), feasible


def _box_argmax(x, g, b, low, high):
    """The box point maximising g . a (clip(x) where g_i = 0), and whether it reaches g . a >= b:
    C is empty exactly when it does not."""
    best = jnp.where(g > 0, high, jnp.where(g < 0, low, jnp.clip(x, low, high)))
    return best, dot(best, g) >= b


def project_soft(
    x: Array,
    q: Array,
    r: Array,
    penalty: float,
    low: Array,
    high: Array,
    g: Array | None = None,
    b: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Projection with a hard halfspace and a soft (penalised) one, exactly.

    Solves  min_a |a - x|^2 + p delta^2  s.t.  q . a + r <= delta,  g . a >= b,  low <= a <= high,
    i.e. min_a |a - x|^2 + p max(0, q . a + r)^2 over C = box (and halfspace, when g is given).

    For m = 2 (every task here) the minimiser is found in closed form by `_project_soft_2d`;
    for other m by a bracketed scalar search on the multiplier of the soft term (see
    `_project_soft_bisection`). Both are exact up to float rounding.

    Args:
      x: (m,) point to project. q, r: the soft halfspace q . a + r <= 0. penalty: p >= 0.
      low, high: (m,) box, low <= high. g, b: optional hard halfspace g . a >= b.

    Returns:
      (a, delta, feasible): the minimiser, its slack max(0, q . a + r), and whether C is
      non-empty (when it is empty, a maximises g . a over the box and the soft term is ignored).
    """
    if x.shape[-1] == 2:
        if g is None:
            g, b = jnp.zeros_like(x), jnp.zeros((), x.dtype)
        return _project_soft_2d(x, q, r, penalty, low, high, g, b)
    return _project_soft_bisection(x, q, r, penalty, low, high, g, b)


def _project_soft_2d(x, q, r, p, low, high, g, b):
    """`project_soft` for m = 2 in closed form, by enumerating where the minimiser can lie.

    F(a) = |a - x|^2 + p max(0, q . a + r)^2 is convex and C is a convex polygon (the box cut
    by one line). Either the unconstrained minimiser of F,

        a_u = x - p max(0, q . x + r) / (1 + p |q|^2) q,

    lies in C, or the minimiser lies on C's boundary, which is covered by five segments: the
    four box edges cut to g . a >= b, and the line g . a = b cut to the box. On a segment
    a0 + t d (|d| = 1, t in [t_lo, t_hi]) F is a convex quadratic in t with one kink, so its
    minimiser is the stationary point of the piece it falls in (or the kink), clipped to the
    interval. The answer is the candidate of least F among the valid ones: no iteration.
    Coordinates are handled as separate arrays so that the whole solve is elementwise.
    """
    inf = jnp.inf
    x0, x1 = x[0], x[1]

    def objective(a):
        s = jnp.maximum(0.0, q[0] * a[0] + q[1] * a[1] + r)
        return (a[0] - x0) ** 2 + (a[1] - x1) ** 2 + p * s * s

    def segment(a0, d, t_lo, t_hi):
        """argmin of F on {a0 + t d : t_lo <= t <= t_hi}, and whether the segment exists."""
        dx = d[0] * (a0[0] - x0) + d[1] * (a0[1] - x1)
        c0 = q[0] * a0[0] + q[1] * a0[1] + r  # the soft term's argument is c0 + t c1
        c1 = q[0] * d[0] + q[1] * d[1]
        t_free = -dx  # stationary where the soft term is inactive
        t_soft = -(dx + p * c1 * c0) / (1.0 + p * c1 * c1)  # ... and where it is active
        t_kink = jnp.where(c1 == 0.0, t_free, -c0 / jnp.where(c1 == 0.0, 1.0, c1))
        t = jnp.where(c0 + t_free * c1 <= 0.0, t_free,
                      jnp.where(c0 + t_soft * c1 >= 0.0, t_soft, t_kink))
        t = jnp.clip(t, t_lo, t_hi)
        return (a0[0] + t * d[0], a0[1] + t * d[1]), t_lo <= t_hi

    w = p * jnp.maximum(0.0, q[0] * x0 + q[1] * x1 + r) / (1.0 + p * (q[0] ** 2 + q[1] ** 2))
    a_u = (x0 - w * q[0], x1 - w * q[1])
    in_c = ((a_u[0] >= low[0]) & (a_u[0] <= high[0]) & (a_u[1] >= low[1]) & (a_u[1] <= high[1])
            & (g[0] * a_u[0] + g[1] * a_u[1] >= b))
    candidates = [(a_u, in_c)]
    for j in (0, 1):  # box edges a_j = v, a_k free in [low_k, high_k] and g_k a_k >= b - g_j v
        k = 1 - j
        for v in (low[j], high[j]):
            rhs, gk = b - g[j] * v, g[k]
            bound = rhs / jnp.where(gk == 0.0, 1.0, gk)
            t_lo = jnp.where(gk > 0, jnp.maximum(low[k], bound), low[k])
            t_hi = jnp.where(gk < 0, jnp.minimum(high[k], bound), high[k])
            t_hi = jnp.where((gk == 0.0) & (rhs > 0.0), -inf, t_hi)
            a0, d = [None, None], [0.0, 0.0]
            a0[j], a0[k], d[k] = v, jnp.zeros_like(v), 1.0
            candidates.append(segment(a0, d, t_lo, t_hi))
    # The line g . a = b: a = a_p + t d, a_p its point nearest 0, d its unit direction.
    g2 = g[0] ** 2 + g[1] ** 2
    has_line = g2 > 0.0
    g2 = jnp.where(has_line, g2, 1.0)
    a_p, d = (b * g[0] / g2, b * g[1] / g2), (-g[1] / jnp.sqrt(g2), g[0] / jnp.sqrt(g2))
    t_lo, t_hi = -inf, jnp.where(has_line, inf, -inf)
    for j in (0, 1):
        dj = jnp.where(d[j] == 0.0, 1.0, d[j])
        t1, t2 = (low[j] - a_p[j]) / dj, (high[j] - a_p[j]) / dj
        inside = (a_p[j] >= low[j]) & (a_p[j] <= high[j])
        t_lo = jnp.where(d[j] == 0.0, jnp.where(inside, t_lo, inf), jnp.maximum(t_lo, jnp.minimum(t1, t2)))
        t_hi = jnp.where(d[j] == 0.0, jnp.where(inside, t_hi, -inf), jnp.minimum(t_hi, jnp.maximum(t1, t2)))
    candidates.append(segment(a_p, d, t_lo, t_hi))

    (a0_, a1_), best = candidates[0][0], jnp.where(candidates[0][1], objective(candidates[0][0]), inf)
    for a, valid in candidates[1:]:
        f = jnp.where(valid, objective(a), inf)
        take = f < best
        a0_, a1_, best = jnp.where(take, a[0], a0_), jnp.where(take, a[1], a1_), jnp.minimum(f, best)
    corner, feasible = _box_argmax(x, g, b, low, high)
    a = jnp.stack([jnp.where(feasible, a0_, corner[0]), jnp.where(feasible, a1_, corner[1])])
    # The line's segment ends a_p + t d land on the box only up to rounding (jitted, one float32
    # ulp outside was seen: tests/test_filter_adversarial.py).
    a = jnp.clip(a, low, high)
    return a, jnp.maximum(0.0, q[0] * a[0] + q[1] * a[1] + r), feasible


def _project_soft_bisection(x, q, r, penalty, low, high, g=None, b=None):
    """`project_soft` for any m. Optimality is a = P_C(x - mu q) with mu = p max(0, q . a + r);
    q . P_C(x - mu q) is non-increasing in mu, so the fixed point is unique and bracketed by
    [0, p max(0, q . P_C(x) + r)]. Bisection narrows the bracket, and a final interpolation on it
    is exact once the bracket lies on one linear piece. With a hard halfspace the pieces can be
    short: after 10 rounds a bracket still straddling a kink left a = 0.29596 where the optimum
    is 0.29648 (a property-test case); 24 rounds leave a bracket of 2^-24 of the first one.
    """

    def project_c(y):
        if g is None:
            return jnp.clip(y, low, high), jnp.array(True)
        a, _, ok = project_halfspace_box(y, g, b, low, high)
        return a, ok

    def residual(mu):  # strictly increasing in mu
        a, _ = project_c(x - mu * q)
        return mu - penalty * jnp.maximum(0.0, dot(q, a) + r)

    a0, feasible = project_c(x)
    hi = penalty * jnp.maximum(0.0, dot(q, a0) + r)

    def bisect(_, bracket):
        lo_, hi_ = bracket
        mid = 0.5 * (lo_ + hi_)
        up = residual(mid) > 0
        return jnp.where(up, lo_, mid), jnp.where(up, mid, hi_)

    # Unrolled: the body is a handful of small ops, which XLA fuses across iterations on CPU.
    lo, hi = jax.lax.fori_loop(0, _BISECTIONS, bisect, (jnp.zeros_like(hi), hi), unroll=True)
    f_lo, f_hi = residual(lo), residual(hi)
    denom = f_hi - f_lo
    mu = jnp.where(denom > 0, lo - f_lo * (hi - lo) / jnp.where(denom > 0, denom, 1.0), hi)
    mu = jnp.clip(mu, lo, hi)
    a, _ = project_c(x - mu * q)
    a = jnp.where(feasible, a, a0)
    return a, jnp.maximum(0.0, dot(q, a) + r), feasible
