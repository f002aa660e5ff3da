"""How controller programs are compiled for the CPU: the XLA options, and why.

A controller cycle is about a thousand small kernels (the sequential prediction and
candidate loops) and a few batched derivative passes over the ``4 N`` RK4 stage
points. XLA's CPU defaults are tuned for large arrays; three of them cost more than
they save at these sizes (measured on this project's 2-core machine, jax 0.10, the
second-order glider cycle and its closed loop; the documentation's design notes give
the figures):

* ``xla_cpu_use_fusion_emitters``: the newer fusion emitters compile the cycle in
  about 1.5 times the time at the same speed, so they are off;
* ``xla_cpu_experimental_ynn_fusion_type``: XLA hands small reductions (the
  broadcast-and-sum products of `asap._linalg`) to YNNPACK, whose call costs
  several times the arithmetic; the empty list keeps them in XLA's own kernels;
* ``xla_disable_hlo_passes = cpu-parallel-task-assigner``: that pass splits a kernel
  over 120 stage points across two threads, and the hand-off costs more than the
  kernel.

[`jit`][asap.compilation.jit] is ``jax.jit`` with these options; every compiled controller program
([`asap.SAC.plan`][asap.controller.SAC.plan], [`asap.SAC.step`][asap.controller.SAC.step],
closed-loop simulation, the studies and the benchmark) goes through it or passes
[`COMPILER_OPTIONS`][asap.compilation.COMPILER_OPTIONS]. The options
are XLA debug options that other backends ignore.

Two more settings of XLA's CPU runtime cannot be passed per program; they are read
once, when JAX starts its CPU backend (the first computation of a process):

* **single-kernel loops.** XLA compiles a ``while`` loop whose buffers are small (under
  1 KiB by default) into one function; every other loop runs as one runtime task per
  kernel per iteration. A cycle's prediction and candidate loops are a few tens of
  KiB, so each of their ~20 kernels per step paid that dispatch.
  [`enable_single_kernel_loops`][asap.compilation.enable_single_kernel_loops] raises the limit to
  [`SMALL_LOOP_BYTES`][asap.compilation.SMALL_LOOP_BYTES] through ``XLA_FLAGS``; ``import asap``
  calls it, so it is in effect whenever asap is imported before the process's first JAX computation
  (measured: the second-order glider cycle 0.66 -> 0.54 ms, one core). Set ``ASAP_KEEP_XLA_FLAGS=1``
  to leave ``XLA_FLAGS`` alone; an ``XLA_FLAGS`` that already sets
  ``xla_backend_extra_options`` is left alone too.
* **the CPU thread pool.** XLA runs the independent kernels of a program on a pool of
  one thread per core, and a cycle's many small kernels then pass between threads
  (and cores) at a cost above their work: the same cycle takes 0.52 ms with one
  thread and 0.58-0.62 ms with two. A process that runs one real-time loop should
  call [`configure_cpu`][asap.compilation.configure_cpu] with ``threads=1`` first; a process that
  runs batched simulations on several threads (the studies) should not, since its threads' programs
  would then queue for the one pool thread. ``asap bench`` times the cycles with one
  thread (``--threads``).
* **synchronous dispatch.** JAX hands each CPU computation to a runtime thread and
  returns at once; a real-time loop then waits for it, so every cycle pays a hand-off
  between threads for nothing. [`configure_cpu`][asap.compilation.configure_cpu] turns JAX's
  ``jax_cpu_enable_async_dispatch`` off by default, and a cycle runs on the calling
  thread (measured: the second-order adaptive glider cycle in closed loop, ten
  compilations each, a median of 0.458 against 0.475 ms, and 0.453 to 0.473 ms
  against 0.438 to 0.501 ms; the cart-pendulum's adaptive overhead in pairs fell from
  +15 % to +4 to +6 % at first order).

[`cpu_configuration`][asap.compilation.cpu_configuration] reports what is in effect.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from jax.extend.backend import clear_backends

COMPILER_OPTIONS: dict[str, Any] = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_disable_hlo_passes": "cpu-parallel-task-assigner",
}
"""The XLA options every compiled controller program uses (see the module notes)."""


def jit(fun: Callable, **kwargs) -> Callable:
    """``jax.jit(fun, **kwargs)`` compiled with
    [`COMPILER_OPTIONS`][asap.compilation.COMPILER_OPTIONS]."""
    return jax.jit(fun, compiler_options=dict(COMPILER_OPTIONS), **kwargs)


def compile_lowered(lowered: jax.stages.Lowered, compiler_options: Mapping[str, Any] | None):
    """Compile a lowered program with ``compiler_options``, dropping them (with a
    warning) if this XLA does not know one of them."""
    if not compiler_options:
        return lowered.compile()
    try:
        return lowered.compile(compiler_options=dict(compiler_options))
    except Exception as exc:  # noqa: BLE001 - XLA reports unknown options as a runtime error
        if "compile option" not in str(exc).lower():
            raise
        warnings.warn(
            f"ignoring compiler_options {dict(compiler_options)}: {exc}", stacklevel=3
        )
        return lowered.compile()


def strongly_typed(tree: Any) -> Any:
    """``tree`` without weak types.

    Some initial states hold weakly typed leaves (Python scalars turned into arrays);
    a program compiled ahead of time for them refuses the strongly typed state it
    returns, and a jitted one would compile again inside a timed loop.
    """
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


DEFAULT_CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "asap" / "xla"
"""Where the studies, ``asap sweep`` and a real-time process keep compiled programs."""


def enable_compilation_cache(cache_dir: str | os.PathLike | None = DEFAULT_CACHE_DIR) -> str | None:
    """Keep compiled programs on disk (JAX's persistent cache).

    A later process that compiles the same program (a real-time controller's first
    ``step()``, a study run again) then loads XLA's part from the folder instead of
    compiling it; the tracing is still paid. Does nothing when ``cache_dir`` is
    ``None`` or a cache is already configured. Returns the folder in use.
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    if cache_dir is None:
        return None
    path = Path(cache_dir)
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return str(path)


SMALL_LOOP_BYTES = 1 << 20
"""Loops whose buffers XLA's cost model puts under this many bytes are compiled into
one function each (XLA's own default is 1024): a controller cycle's loops are a few
tens of KiB; batched simulations of many runs are well above it and keep XLA's
default execution."""

_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
_KEEP_FLAGS_ENV = "ASAP_KEEP_XLA_FLAGS"


def backend_started() -> bool:
    """Whether JAX has started its backends: XLA's flags and thread pool are fixed then."""
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())


def enable_single_kernel_loops() -> bool:
    """Add ``xla_cpu_small_while_loop_byte_threshold = SMALL_LOOP_BYTES`` to ``XLA_FLAGS``.

    Effective only before JAX starts its backends (``import asap`` calls it then).
    Leaves ``XLA_FLAGS`` unchanged, and returns ``False``, when the backends have
    started, when ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` (the user's
    own choice; XLA keeps one value of it), or when ``ASAP_KEEP_XLA_FLAGS`` is set to
    anything but ``0``. Returns ``True`` when the flag is (now) in ``XLA_FLAGS``.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if f"{_SMALL_LOOP_OPTION}={SMALL_LOOP_BYTES}" in flags:
        return True
    keep = os.environ.get(_KEEP_FLAGS_ENV, "0").strip()
    if keep not in ("", "0") or "xla_backend_extra_options" in flags or backend_started():
        return False
    flag = f"--xla_backend_extra_options={_SMALL_LOOP_OPTION}={SMALL_LOOP_BYTES}"
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


def configure_cpu(threads: int, synchronous: bool = True, restart: bool = True) -> None:
    """Set up JAX's CPU backend for a process that runs one real-time control loop.

    ``threads`` sizes XLA's CPU thread pool: ``threads=1`` keeps a cycle on one thread.
    With ``synchronous`` (the default), JAX runs each CPU computation on the calling
    thread rather than handing it to a runtime thread (``jax_cpu_enable_async_dispatch``
    off): a control loop waits for every cycle's result anyway. See the module notes for
    the measurements.

    XLA reads the pool's size from the ``NPROC`` environment variable, and JAX the
    dispatch mode, when JAX starts its CPU backend. Called before the process's first
    JAX computation, this sets them for that start. Called after (building a
    [`System`][asap.system.System] is a computation), it restarts the backend with them
    (``restart``, the default): arrays made before stay valid, and the compiled programs
    are compiled again on first use, so call it before timing anything.

    Raises
    ------
    ValueError
        If ``threads`` is not a positive integer or ``synchronous`` not a bool.
    RuntimeError
        With ``restart=False``, if JAX's backends have already started with other
        settings (the call would have no effect).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    if not isinstance(synchronous, bool):
        raise ValueError(f"synchronous must be True or False, got {synchronous!r}")
    started = backend_started()
    if started and os.environ.get("NPROC") == str(threads) and _synchronous() == synchronous:
        return
    if started and not restart:
        raise RuntimeError(
            "JAX's CPU backend has started and its thread pool and dispatch are fixed: "
            "call configure_cpu before the process's first JAX computation, or with "
            "restart=True"
        )
    os.environ["NPROC"] = str(threads)
    jax.config.update("jax_cpu_enable_async_dispatch", not synchronous)
    if started:
        # a new CPU client reads NPROC again; programs compiled for the old one go
        clear_backends()
        jax.clear_caches()


def _synchronous() -> bool:
    return not bool(jax.config.read("jax_cpu_enable_async_dispatch"))


def _probe_single_kernel_loops() -> bool | None:
    """Compile a loop between XLA's default limit and ours; whether it became one
    function (``None`` off the CPU)."""
    if jax.default_backend() != "cpu":
        return None

    def loop(v):
        return jax.lax.fori_loop(0, 3, lambda i, w: jnp.sin(w) + w[::-1], v)

    text = jax.jit(loop).lower(jnp.zeros(512)).compile().as_text()
    return "xla_cpu_small_call" in text


def cpu_configuration() -> dict[str, Any]:
    """What of the module notes is in effect in this process (starts the backend).

    ``single_kernel_loops``: whether a loop of 4 KiB compiles into one function (probed;
    ``None`` off the CPU); ``small_loop_bytes``: the limit asked for in ``XLA_FLAGS``
    (``None``: XLA's default); ``threads``: the CPU pool's size (``NPROC``, else the
    usable cores); ``synchronous_dispatch``: whether CPU computations run on the
    calling thread.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    asked = None
    for token in flags.replace(",", " ").split():
        if _SMALL_LOOP_OPTION + "=" in token:
            asked = int(token.rsplit("=", 1)[1])
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    nproc = os.environ.get("NPROC", "")
    from_nproc = nproc.isdigit()
    return {
        "single_kernel_loops": _probe_single_kernel_loops(),
        "small_loop_bytes": asked,
        "threads": int(nproc) if from_nproc else cores,
        "threads_from": "NPROC" if from_nproc else "usable cores",
        "synchronous_dispatch": _synchronous(),
    }
