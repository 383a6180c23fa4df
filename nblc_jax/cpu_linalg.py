"""Batched Cholesky factorisations and triangular solves on the CPU without jaxlib 0.10's LAPACK
kernels: `use_xla_linalg()` (which `make_trainer` calls) and the small unrolled kernels it
lowers them to.

Why: jaxlib 0.10.x runs a batched LAPACK call (`potrf`, `trsm`, `getrf`, ...) on a worker of
XLA's intra-op thread pool by splitting its batch into tasks on that same pool and blocking
until they finish. When as many such calls run at once as the pool has threads (two
independent `env.step` under vmap on a 2-core machine is enough: the filter's look-ahead beside
the rollout's step), no thread is left to run the tasks and the program hangs at 0% CPU. Seen
with MJX (Brax's `hopper`: its dense mass matrix and its constraint solver through
`cho_factor`) on jaxlib 0.10.2; 0.9 runs the batch inline, and so does 0.11.1 on in its
open-source builds.

The lowerings used instead are loops in the program itself, with no pool of their own: for
real matrices of order <= `UNROLLED_MAX`, the recurrences below, unrolled and vectorised over
the batch (faster than LAPACK's per-matrix calls at the hopper's order, 6: docs/performance.md);
above it, XLA's own expanders (the rule JAX registers for every platform). Results change by
float rounding only. Eigen, QR, SVD and Schur decompositions have no such fallback and stay on
LAPACK: `lapack_only(fn, *args)` names those in a function's program, so that a run can say so
before it starts (`experiments.runner` checks the env's step).
"""

from __future__ import annotations

import functools
import importlib.metadata
import re

import jax
import jax.numpy as jnp
import numpy as np

UNROLLED_MAX = 16  # the largest order factorised or solved by the unrolled recurrences

_FALLBACKS = ("cholesky_p", "triangular_solve_p", "lu_p", "tridiagonal_solve_p")
# The linear-algebra primitives that lower to LAPACK on the CPU with no fallback here.
_LAPACK_ONLY = ("eig_p", "eigh_p", "geqp3_p", "geqrf_p", "hessenberg_p", "householder_product_p",
                "ormqr_p", "qr_p", "schur_p", "svd_p", "tridiagonal_p")


def jaxlib_version() -> str | None:
    """The installed jaxlib's version, from its package metadata (None where it has none)."""
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return None


def lapack_fans_out(version: str) -> bool:
    """Whether jaxlib `version` runs a batched LAPACK call as tasks on XLA's CPU pool and waits
    for them (0.10.0 up to 0.11.0)."""
    numbers = tuple(int(n) for n in re.findall(r"\d+", version)[:3])
    return (0, 10, 0) <= numbers < (0, 11, 1)


def cholesky(a: jax.Array) -> jax.Array:
    """L with a = L L^T, for a (..., n, n) symmetric positive definite (its lower triangle read):
    L_jj = sqrt(a_jj - sum_{k<j} L_jk^2), L_ij = (a_ij - sum_{k<j} L_ik L_jk) / L_jj for i > j;
    zeros above the diagonal, NaN where a is not positive definite."""
    n = a.shape[-1]
    col = [[None] * n for _ in range(n)]  # col[i][j] = L_ij, each of shape (...)
    for j in range(n):
        d = jnp.sqrt(a[..., j, j] - sum((col[j][k] ** 2 for k in range(j)), jnp.zeros_like(a[..., 0, 0])))
        col[j][j] = d
        for i in range(j + 1, n):
            col[i][j] = (a[..., i, j] - sum((col[i][k] * col[j][k] for k in range(j)), jnp.zeros_like(d))) / d
    zero = jnp.zeros_like(a[..., 0, 0])
    return jnp.stack([jnp.stack([col[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)


def triangular_solve(a: jax.Array, b: jax.Array, *, left_side: bool, lower: bool, transpose_a: bool,
                     conjugate_a: bool = False, unit_diagonal: bool = False) -> jax.Array:
    """X with op(a) X = b (left_side) or X op(a) = b, op(a) = a^T if transpose_a else a, for a
    (..., m, m) triangular (the `lower` or upper triangle read) and b (..., m, k) or (..., k, m):
    forward or backward substitution, one row of X at a time. Real matrices (conjugate_a is a
    no-op)."""
    del conjugate_a
    m = a.shape[-1]

    def entry(i, k):  # of M, the matrix of the equivalent left-side system M Y = C
        i, k = (i, k) if left_side else (k, i)  # X op(a) = b  <=>  op(a)^T X^T = b^T
        return a[..., k, i] if transpose_a else a[..., i, k]

    lower_m = lower != transpose_a if left_side else lower == transpose_a
    rhs = (lambda i: b[..., i, :]) if left_side else (lambda i: b[..., :, i])
    rows = [None] * m
    for i in (range(m) if lower_m else reversed(range(m))):
        done = range(i) if lower_m else range(i + 1, m)
        r = rhs(i) - sum((entry(i, k)[..., None] * rows[k] for k in done), jnp.zeros_like(rhs(i)))
        rows[i] = r if unit_diagonal else r / entry(i, i)[..., None]
    return jnp.stack(rows, -2 if left_side else -1)


def _small_real(avals) -> bool:
    return all(np.issubdtype(v.dtype, np.floating) for v in avals) and avals[0].shape[-1] <= UNROLLED_MAX


def _rule(generic, small):
    from jax.interpreters import mlir

    unrolled = mlir.lower_fun(small, multiple_results=False)

    def rule(ctx, *args, **params):
        return (unrolled if _small_real(ctx.avals_in) else generic)(ctx, *args, **params)

    return rule


@functools.cache
def use_xla_linalg() -> tuple[str, ...]:
    """On a jaxlib whose batched LAPACK kernels fan out (`lapack_fans_out`), lowers the batched
    Cholesky, triangular solve, LU and tridiagonal solve for the CPU without LAPACK (see the
    module docstring); returns the primitives so re-lowered, empty elsewhere. Global and
    idempotent: call it before the programs are lowered."""
    version = jaxlib_version()
    if version is None or not lapack_fans_out(version):
        return ()
    from jax.interpreters import mlir

    small = {"cholesky_p": cholesky, "triangular_solve_p": triangular_solve}
    done = []
    for name in _FALLBACKS:
        prim = getattr(jax.lax.linalg, name, None)
        generic = getattr(getattr(mlir, "_lowerings", {}).get(prim), "rule", None)  # every platform's
        if generic is None:
            continue
        mlir.register_lowering(prim, _rule(generic, small[name]) if name in small else generic, platform="cpu")
        done.append(name)
    return tuple(done)


def lapack_only(fn, *args) -> tuple[str, ...]:
    """The names of the primitives in `fn`'s program at `args` (arrays or ShapeDtypeStructs),
    sub-programs included (jit, scan, cond, while, custom derivatives), that lower to LAPACK on
    the CPU with no fallback in this module (`_LAPACK_ONLY`: eigen, QR, SVD, Schur, Hessenberg
    and tridiagonal reductions), sorted; empty where there are none. Traces `fn`, runs nothing."""
    from jax._src.lax import linalg
    from jax.extend.core import subjaxprs

    names = {prim.name for prim in (getattr(linalg, n, None) for n in _LAPACK_ONLY) if prim is not None}
    found: set[str] = set()
    seen: set[int] = set()  # a jitted function called twice holds one sub-program twice

    def walk(jaxpr) -> None:
        if id(jaxpr) not in seen:
            seen.add(id(jaxpr))
            found.update(eqn.primitive.name for eqn in jaxpr.eqns if eqn.primitive.name in names)
            for sub in subjaxprs(jaxpr):
                walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return tuple(sorted(found))
