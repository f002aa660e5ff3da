"""The real-time interface: one controller cycle per call, with the least call overhead.

A controller's state is a pytree (the adaptive one has about twenty arrays: the
committed controls, the estimates, covariances and filter states). Every leaf passed
into and out of a compiled function costs a fixed dispatch time, on this kind of
machine about as much as the estimator's arithmetic; with twenty leaves the call cost
more than the cycle's work. [`StatePacker`][asap.realtime.StatePacker] keeps the state between calls
as **one** float64 vector, unpacked and repacked inside the compiled cycle, so a call
passes three arrays in and two out whatever the state holds.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap.compilation import jit


class StatePacker:
    """Flatten a pytree of arrays into one float64 vector and back, with a fixed layout.

    Integer and boolean leaves round-trip exactly (integers up to 2**53).
    """

    def __init__(self, template: Any) -> None:
        leaves, self.treedef = jax.tree_util.tree_flatten(template)
        self.shapes = [tuple(np.shape(leaf)) for leaf in leaves]
        self.dtypes = [jnp.asarray(leaf).dtype for leaf in leaves]
        self.sizes = [int(np.prod(s, dtype=int)) for s in self.shapes]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        # compiled, so that packing outside a compiled cycle (reset, set_params) is one
        # call rather than an operation per leaf; inside one they are inlined
        self._pack_leaves = jax.jit(self._sum_of_pieces)
        self._unpack_leaves = jax.jit(self._pieces)

    @property
    def size(self) -> int:
        return int(self.offsets[-1])

    def pack(self, tree: Any) -> jax.Array:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"state has structure {treedef}, expected {self.treedef}")
        return self._pack_leaves([jnp.asarray(leaf) for leaf in leaves])

    def unpack(self, vector: jax.Array) -> Any:
        return jax.tree_util.tree_unflatten(self.treedef, self._unpack_leaves(vector))

    def _sum_of_pieces(self, leaves: list) -> jax.Array:
        # A sum of zero-padded pieces rather than a concatenate: on the CPU a
        # concatenate is a kernel of its own that takes every piece as a separate,
        # materialised operand (a kernel each); pads and adds fuse into one kernel
        # with the cheap producers of the pieces (the selects that end an update).
        total = self.size
        vector = jnp.zeros(total, dtype=jnp.float64)
        for leaf, offset, n in zip(leaves, self.offsets[:-1], self.sizes, strict=True):
            if n:
                piece = jnp.ravel(leaf).astype(jnp.float64)
                vector = vector + jnp.pad(piece, (int(offset), int(total - offset - n)))
        return vector

    def _pieces(self, vector: jax.Array) -> list:
        return [
            vector[o : o + n].reshape(shape).astype(dtype)
            for o, n, shape, dtype in zip(
                self.offsets[:-1], self.sizes, self.shapes, self.dtypes, strict=True
            )
        ]


class RealtimeMixin:
    """``step(t, x)`` for a controller with ``init_state()`` and a pure ``cycle``.

    The controller's state lives in ``self._packed`` (one vector); ``self._state``
    reads and writes it as the pytree.
    """

    _packed: jax.Array | None = None
    _packer: StatePacker | None = None
    _packed_cycle = None

    def _realtime(self):
        """The packer and the compiled packed cycle, built once per controller."""
        if self._packer is None:
            packer = StatePacker(self.init_state())

            def cycle(vector, t, x):
                state, u, _ = self.cycle(packer.unpack(vector), t, x)
                return packer.pack(state), u

            self._packer = packer
            self._packed_cycle = jit(cycle)
        return self._packer, self._packed_cycle

    @property
    def _state(self):
        if self._packed is None:
            return None
        return self._realtime()[0].unpack(self._packed)

    @_state.setter
    def _state(self, value) -> None:
        self._packed = None if value is None else self._realtime()[0].pack(value)

    def packed_cycle(self):
        """``(cycle, state)``: the compiled ``(vector, t, x) -> (vector, u)`` and the
        current (or initial) state as its vector, for a user's own loop or a timer."""
        packer, cycle = self._realtime()
        if self._packed is None:
            self._packed = packer.pack(self.init_state())
        return cycle, self._packed

    def _realtime_step(self, t: jax.Array, x: jax.Array) -> np.ndarray:
        cycle, vector = self.packed_cycle()
        self._packed, u = cycle(vector, t, x)
        return np.asarray(u)
