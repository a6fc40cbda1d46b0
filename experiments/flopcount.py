"""Floating-point operations a jitted function executes, loops counted as often as they run.

``common.xla_flops`` reads XLA's cost analysis, which counts the body of a ``while`` or
``scan`` loop once whatever its trip count, and counts the LAPACK custom calls of the CPU
backend (LU, triangular solves, eigenvalues) as zero. The benchmarks' hot paths are loops
(time steps, the Riccati sign iteration, expm's squarings) around small LAPACK calls, so this
module counts them instead, on the jaxpr, with concrete inputs:

* the function runs once, jitted, with a host callback in every ``while`` body and condition
  and every ``cond`` branch counting how often it ran (under ``vmap`` a batched loop runs until
  its slowest lane is done, and so does its count: these are the flops the machine executes,
  not only the useful ones);
* every other equation counts as often as its enclosing body runs: a ``scan`` body its
  length times, a call (``jit``, custom JVP/VJP/vmap, ``custom_linear_solve``'s solve) once;
* per equation: ``dot_general`` ``2 M N K`` (per batch element, as XLA counts it); LU
  ``2/3 n^3`` (``m n^2 - n^3/3`` rectangular), triangular solve ``m^2 k``, Cholesky ``n^3/3``,
  nonsymmetric eigenvalues ``10 n^3``, symmetric ``4/3 n^3`` (``9 n^3`` with vectors), QR
  ``2 m n^2 - 2/3 n^3`` (textbook counts, Golub and Van Loan); one flop per output element of
  every elementwise arithmetic, comparison, select and transcendental (XLA counts those as one
  each); one per input element of a reduction or cumulative op; data movement (reshape,
  broadcast, gather, slice, transpose, convert, sort) none.

:func:`check_against_xla` compares the count, LAPACK excluded, with ``common.xla_flops`` on a
loop-free function, where the two must agree closely (XLA's own count is right there).
"""

from __future__ import annotations

import math
from collections import defaultdict

import jax
import jax.extend.core as jex
import numpy as np

__all__ = ["count_flops", "check_against_xla"]

_ELEMENTWISE = {
    "add", "add_any", "sub", "mul", "div", "rem", "neg", "max", "min", "abs", "sign", "floor",
    "ceil", "round", "exp", "exp2", "log", "log1p", "expm1", "tanh", "logistic", "sin", "cos",
    "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "asinh", "acosh", "atanh", "sqrt",
    "rsqrt", "cbrt", "pow", "integer_pow", "square", "erf", "erfc", "erf_inv", "lgamma",
    "digamma", "ge", "gt", "lt", "le", "eq", "ne", "and", "or", "not", "xor", "select_n",
    "clamp", "nextafter", "is_finite", "reciprocal", "real", "imag", "complex", "conj",
    "lt_to", "le_to", "eq_to", "exp_to",
}
_REDUCTIONS = {"reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "reduce_and",
               "reduce_or", "argmax", "argmin", "cumsum", "cummax", "cummin", "cumprod",
               "cumlogsumexp", "reduce_precision"}
_LAPACK = {"lu", "triangular_solve", "cholesky", "eig", "eigh", "qr", "householder_product",
           "geqrf", "schur", "svd", "tridiagonal_solve", "lu_pivots_to_permutation"}


def _size(aval) -> int:
    return int(np.prod(aval.shape)) if aval.shape else 1


def _lapack_flops(name: str, invars, params) -> float:
    shape = invars[0].aval.shape
    if name == "lu":
        *batch, m, n = shape
        k = min(m, n)
        # multiply-add pairs m n k - (m + n) k^2 / 2 + k^3 / 3, two flops each (2 n^3 / 3 square)
        return math.prod(batch) * 2 * (m * n * k - (m + n) * k**2 / 2 + k**3 / 3)
    if name == "triangular_solve":
        a, b = invars[0].aval.shape, invars[1].aval.shape
        m = a[-1]
        k = b[-2] if params.get("left_side") else b[-1]
        return math.prod(b[:-2]) * m * m * k
    if name == "cholesky":
        *batch, n, _ = shape
        return math.prod(batch) * n**3 / 3
    if name == "eig":
        *batch, n, _ = shape
        vectors = params.get("compute_left_eigenvectors") or params.get(
            "compute_right_eigenvectors")
        return math.prod(batch) * (25 if vectors else 10) * n**3
    if name == "eigh":
        *batch, n, _ = shape
        return math.prod(batch) * (9 if params.get("compute_v", True) else 4 / 3) * n**3
    if name in ("qr", "geqrf", "householder_product"):
        *batch, m, n = shape
        return math.prod(batch) * (2 * m * n**2 - 2 * n**3 / 3)
    if name == "svd":
        *batch, m, n = shape
        return math.prod(batch) * 22 * max(m, n) * min(m, n) ** 2
    if name == "schur":
        *batch, n, _ = shape
        return math.prod(batch) * 25 * n**3
    if name == "tridiagonal_solve":
        return 8 * _size(invars[-1].aval)
    return 0.0  # lu_pivots_to_permutation: integer bookkeeping


def _eqn_flops(eqn, tally) -> None:
    name = eqn.primitive.name
    if name == "dot_general":
        (lhs_contract, _), _ = eqn.params["dimension_numbers"]
        k = math.prod(eqn.invars[0].aval.shape[d] for d in lhs_contract)
        tally["matmul"] += 2.0 * _size(eqn.outvars[0].aval) * k
    elif name in _ELEMENTWISE:
        tally["elementwise"] += sum(_size(v.aval) for v in eqn.outvars)
    elif name in _REDUCTIONS:
        tally["reduction"] += _size(eqn.invars[0].aval)
    elif name in _LAPACK:
        tally["lapack"] += _lapack_flops(name, eqn.invars, eqn.params)


def _counted(closed, key: int, counts: dict):
    """``closed`` with a host callback that counts its executions under ``counts[key]``."""
    fn = jex.jaxpr_as_fun(closed)

    def bump():
        counts[key] = counts.get(key, 0) + 1

    def body(*args):
        jax.debug.callback(bump)
        return fn(*args)

    avals = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype, weak_type=v.aval.weak_type)
             for v in closed.jaxpr.invars]
    return jax.make_jaxpr(body)(*avals)


def _walk(closed, key, factor: float, terms: list, counts: dict):
    """``closed`` with every ``while`` body and condition and every ``cond`` branch counting
    its executions; ``terms`` gets ``(key, factor, flops)`` per equation: it runs
    ``counts[key] * factor`` times (``key`` None: once)."""
    eqns = []
    for eqn in closed.jaxpr.eqns:
        name, params = eqn.primitive.name, dict(eqn.params)
        if name == "while":
            kc, kb = _new_key(counts), _new_key(counts)
            params["cond_jaxpr"] = _counted(
                _walk(params["cond_jaxpr"], kc, 1.0, terms, counts), kc, counts)
            params["body_jaxpr"] = _counted(
                _walk(params["body_jaxpr"], kb, 1.0, terms, counts), kb, counts)
        elif name == "cond":
            branches = []
            for branch in params["branches"]:
                k = _new_key(counts)
                branches.append(_counted(_walk(branch, k, 1.0, terms, counts), k, counts))
            params["branches"] = tuple(branches)
        elif name == "scan":
            params["jaxpr"] = _walk(params["jaxpr"], key, factor * params["length"], terms,
                                    counts)
        elif name == "custom_linear_solve":  # the forward pass runs its solve
            _walk(params["jaxprs"].solve, key, factor, terms, counts)
        elif name in ("custom_jvp_call", "custom_vjp_call"):
            params["call_jaxpr"] = _walk(params["call_jaxpr"], key, factor, terms, counts)
        elif name == "custom_vmap_call":  # riccati's batch-minor rules (D13)
            params["call"] = _walk(params["call"], key, factor, terms, counts)
        elif "jaxpr" in params and hasattr(params["jaxpr"], "jaxpr"):  # jit and other calls
            params["jaxpr"] = _walk(params["jaxpr"], key, factor, terms, counts)
        else:
            tally = defaultdict(float)
            _eqn_flops(eqn, tally)
            if tally:
                terms.append((key, factor, dict(tally)))
        eqns.append(eqn.replace(params=params))
    return jex.ClosedJaxpr(closed.jaxpr.replace(eqns=eqns), closed.consts)


def _new_key(counts: dict) -> int:
    counts.setdefault("_next", 0)
    counts["_next"] += 1
    key = counts["_next"]
    counts[key] = 0
    return key


def count_flops(fn, *args) -> dict:
    """Flops of one call ``fn(*args)``, by kind (``matmul``, ``lapack``, ``elementwise``,
    ``reduction``) and ``total`` (module docstring). ``fn`` runs once, jitted, with host
    callbacks counting the executions of every loop body."""
    closed = jax.make_jaxpr(fn)(*args)
    counts, terms = {}, []
    counted = _walk(closed, None, 1.0, terms, counts)
    jax.block_until_ready(jax.jit(jex.jaxpr_as_fun(counted))(*jax.tree_util.tree_leaves(args)))
    jax.effects_barrier()
    out = dict.fromkeys(("matmul", "lapack", "elementwise", "reduction"), 0.0)
    for key, factor, tally in terms:
        runs = factor * (1 if key is None else counts[key])
        for kind, flops in tally.items():
            out[kind] += runs * flops
    out["total"] = sum(out.values())
    return out


def check_against_xla(fn, *args) -> dict:
    """This count without LAPACK next to ``common.xla_flops`` (which counts LAPACK custom calls
    as 0) on ``fn``, which must be loop-free for the comparison to mean anything."""
    import common

    mine = count_flops(fn, *args)
    xla = common.xla_flops(fn, *args)
    ours = mine["total"] - mine["lapack"]
    return {"count_without_lapack": ours, "xla_flops": xla, "ratio": ours / xla if xla else
            float("nan"), "lapack": mine["lapack"]}
