"""FLOPs counted on a jaxpr (scan bodies times their length), rematerialisation as identity."""

from __future__ import annotations

import contextlib

import numpy as np


_ELEMENTWISE = {
    "add", "sub", "mul", "div", "max", "min", "neg", "exp", "exp2", "log", "log1p", "tanh",
    "logistic", "sqrt", "rsqrt", "pow", "integer_pow", "sin", "cos", "abs", "sign", "select_n",
    "square", "expm1", "erf", "atan2", "rem", "add_any", "floor", "round", "clamp"}
_REDUCTIONS = {"reduce_sum", "reduce_max", "reduce_min", "argmax", "argmin", "cumsum", "reduce_prod",
               "cumlogsumexp", "cummax"}


def jaxpr_flops(closed_jaxpr) -> dict:
  """FLOPs of a jaxpr with scan bodies counted `length` times: dict(total, matmul, while_loops).

  A while loop's trip count is unknown here: its body counts once and `while_loops` says so."""
  from jax.extend import core as jax_core
  out = dict(total=0.0, matmul=0.0, while_loops=0)

  def size(aval):
    return float(np.prod(aval.shape)) if hasattr(aval, "shape") else 1.0

  def walk(jaxpr, mult):
    for eqn in jaxpr.eqns:
      name = eqn.primitive.name
      if name == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval
        k = float(np.prod([lhs.shape[d] for d in lc])) if lc else 1.0
        f = 2.0 * size(eqn.outvars[0].aval) * k * mult
        out["total"] += f
        out["matmul"] += f
        continue
      if name in _ELEMENTWISE:
        out["total"] += size(eqn.outvars[0].aval) * mult
        continue
      if name in _REDUCTIONS:
        out["total"] += size(eqn.invars[0].aval) * mult
        continue
      if name == "scan":
        walk(eqn.params["jaxpr"].jaxpr, mult * eqn.params["length"])
        continue
      if name == "while":
        out["while_loops"] += 1
      if name == "cond":
        # The most expensive branch.
        best = max((jaxpr_flops(b) for b in eqn.params["branches"]), key=lambda d: d["total"])
        out["total"] += best["total"] * mult
        out["matmul"] += best["matmul"] * mult
        continue
      for sub in jax_core.jaxprs_in_params(eqn.params):
        walk(sub, mult)

  walk(closed_jaxpr.jaxpr, 1.0)
  return out


@contextlib.contextmanager
def without_remat():
  """Traces with jax.checkpoint as the identity: the FLOPs counted are then the model's, not the
  recomputation that the rematerialised loop bodies (models.layers, rollout) add."""
  import jax
  real = jax.checkpoint
  jax.checkpoint = lambda fun=None, **_: fun
  try:
    yield
  finally:
    jax.checkpoint = real


def traced(fn, *args):
  """The closed jaxpr of fn(*args). A jitted fn is traced by its own `.trace`: inside make_jaxpr
  it would be a nested jit, and JAX refuses compiler_options there (cccjax/xla.py)."""
  import jax
  if hasattr(fn, "trace"):
    return fn.trace(*args).jaxpr
  return jax.make_jaxpr(fn)(*args)


def model_flops(make_fn, *args) -> dict:
  """jaxpr_flops of a function built and traced without remat. Built afresh: jax caches traces of
  the transformed closures inside a function it has traced before, remat included."""
  with without_remat():
    return jaxpr_flops(traced(make_fn(), *args))
