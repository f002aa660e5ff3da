"""Which inputs a JAX function's outputs can depend on: the structure of its Jacobian.

A model of a mobile robot rarely reads its position: the rates of a glider or a fish
depend on the heading and the velocities, not on where the body is. The columns of
``df/dx`` for such states are zero everywhere, and so are their rows and columns in the
Hessians of eq. (9). [`asap.adjoint`][asap.adjoint] takes its derivatives only along the states
the field reads, which saves a third of the controller's derivative work on the
studies' models without changing a number.

The pattern is found by reading the function's ``jaxpr``: every value carries, per
element, the set of input elements it was computed from. Indexing, slicing, stacking,
reshaping, broadcasting, elementwise arithmetic and reductions are followed element by
element; any other operation (a ``dot``, a gather, control flow, a library call) makes
each of its outputs depend on everything its operands depend on. So the pattern can
only over-state a dependence, never miss one: a ``False`` entry is a derivative that is
zero for every input value, whatever branch a ``where`` takes.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np
from jax.extend.core import ClosedJaxpr, Jaxpr, Literal

_ELEMENTWISE = frozenset(
    """
    abs acos acosh add and asin asinh atan atan2 cbrt ceil clamp conj convert_element_type
    copy copy_p cos cosh digamma div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag
    integer_pow is_finite le lgamma log log1p logistic lt max min mul ne neg nextafter not
    or pow real reduce_precision rem round rsqrt select_n sign sin sinh sqrt square
    stop_gradient sub tan tanh xor
    """.split()
)
_REDUCTIONS = frozenset(
    "reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin".split()
)
# calls, whose body runs once on the operands: followed inside. A loop's body is not
# (its carry feeds back), so loops fall to the conservative rule.
_CALLS = frozenset(
    "jit pjit closed_call core_call custom_jvp_call custom_vjp_call checkpoint remat".split()
)
_CALL_PARAMS = ("jaxpr", "call_jaxpr", "fun_jaxpr")

_or = np.frompyfunc(lambda a, b: a | b, 2, 1)


def _union(masks) -> int:
    total = 0
    for mask in masks:
        for bits in np.asarray(mask).ravel():
            total |= int(bits)
    return total


def _elementwise(operands, shape) -> np.ndarray:
    out = np.full(shape, 0, dtype=object)
    for mask in operands:
        out = _or(out, np.broadcast_to(mask, shape))
    return out


def _structural(name: str, params: dict, operands: list, shape) -> np.ndarray | None:
    """The output's masks for the operations followed element by element, else None."""
    if name in _ELEMENTWISE:
        return _elementwise(operands, shape)
    x = operands[0] if operands else None
    if name == "slice":
        strides = params.get("strides") or (1,) * x.ndim
        index = tuple(
            slice(a, b, s)
            for a, b, s in zip(
                params["start_indices"], params["limit_indices"], strides, strict=True
            )
        )
        return x[index]
    if name == "squeeze" or (name == "reshape" and params.get("dimensions") is None):
        return x.reshape(shape)
    if name == "concatenate":
        return np.concatenate(operands, axis=params["dimension"])
    if name == "stack":
        return np.stack(operands, axis=params["axis"])
    if name == "transpose":
        return np.transpose(x, params["permutation"])
    if name == "rev":
        return np.flip(x, axis=params["dimensions"])
    if name == "broadcast_in_dim":
        expanded = [1] * len(shape)
        for dim, size in zip(params["broadcast_dimensions"], x.shape, strict=True):
            expanded[dim] = size
        return np.broadcast_to(x.reshape(expanded), shape).copy()
    if name in _REDUCTIONS and len(operands) == 1:
        out = x
        for axis in sorted(params["axes"], reverse=True):  # an object ufunc reduces one axis
            out = _or.reduce(out, axis=axis)
        return out
    return None


def _sub_jaxpr(name: str, params: dict, n_operands: int) -> ClosedJaxpr | None:
    if name not in _CALLS:
        return None
    for key in _CALL_PARAMS:
        sub = params.get(key)
        if isinstance(sub, Jaxpr):
            sub = ClosedJaxpr(sub, ())
        if isinstance(sub, ClosedJaxpr) and len(sub.jaxpr.invars) == n_operands:
            return sub
    return None


def _propagate(closed: ClosedJaxpr, inputs: list[np.ndarray]) -> list[np.ndarray]:
    jaxpr = closed.jaxpr
    masks: dict = {}

    def read(atom) -> np.ndarray:
        if isinstance(atom, Literal):
            return np.full(np.shape(atom.val), 0, dtype=object)
        return masks[atom]

    for var, const in zip(jaxpr.constvars, closed.consts, strict=True):
        masks[var] = np.full(np.shape(const), 0, dtype=object)
    for var, mask in zip(jaxpr.invars, inputs, strict=True):
        masks[var] = mask
    for eqn in jaxpr.eqns:
        operands = [read(a) for a in eqn.invars]
        sub = _sub_jaxpr(eqn.primitive.name, eqn.params, len(operands))
        if sub is not None:
            outs = _propagate(sub, operands)
        else:
            shapes = [tuple(v.aval.shape) for v in eqn.outvars]
            out = None
            if len(shapes) == 1:
                out = _structural(eqn.primitive.name, eqn.params, operands, shapes[0])
                if out is not None:
                    out = np.asarray(out, dtype=object).reshape(shapes[0])
            outs = [out] if out is not None else [
                np.full(shape, _union(operands), dtype=object) for shape in shapes
            ]
        for var, mask in zip(eqn.outvars, outs, strict=True):
            masks[var] = mask
    return [read(v) for v in jaxpr.outvars]


def jacobian_pattern(fn: Callable, *args, argnum: int = 0) -> np.ndarray:
    """The structural nonzero pattern of ``d fn(*args) / d args[argnum]``.

    ``args`` are arrays or `jax.ShapeDtypeStruct` (only their shapes and dtypes
    are used; nothing is evaluated). Returns a boolean ``(out_size, in_size)`` array
    over the flattened output (all leaves, in order) and the flattened ``args[argnum]``:
    ``False`` where the output element cannot depend on the input element, for any
    value of the inputs. Conservative: operations the reader does not follow make every
    output depend on every input they see (see the module notes).
    """
    if not 0 <= argnum < len(args):
        raise ValueError(f"argnum must index one of the {len(args)} args, got {argnum}")
    closed = jax.make_jaxpr(fn)(*args)
    flat_args = [jax.tree_util.tree_leaves(a) for a in args]
    if len(flat_args[argnum]) != 1:
        raise ValueError(f"args[{argnum}] must be a single array, got a pytree")
    inputs, size = [], 0
    for k, leaves in enumerate(flat_args):
        for leaf in leaves:
            shape = tuple(np.shape(leaf))
            if k == argnum:
                size = int(np.prod(shape, dtype=int))
                bits = np.array([1 << i for i in range(size)], dtype=object).reshape(shape)
                inputs.append(bits)
            else:
                inputs.append(np.full(shape, 0, dtype=object))
    outputs = _propagate(closed, inputs)
    rows = [int(b) for out in outputs for b in np.asarray(out).ravel()]
    return np.array([[(row >> i) & 1 == 1 for i in range(size)] for row in rows], dtype=bool)


def read_states(dynamics: Callable, n_states: int, n_inputs: int, n_params: int) -> tuple[int, ...]:
    """The indices of the states ``dynamics(x, u, theta)`` can depend on, ascending."""
    like = [jax.ShapeDtypeStruct((k,), np.float64) for k in (n_states, n_inputs, n_params)]
    pattern = jacobian_pattern(dynamics, *like, argnum=0)
    return tuple(int(i) for i in np.flatnonzero(pattern.any(axis=0)))
