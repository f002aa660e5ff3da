"""The result of a closed-loop run: arrays over time, saved, loaded and exported."""

from __future__ import annotations

import csv
import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap._io import write_atomic
from asap._validation import as_bounds, as_positive
from asap.cost import Cost
from asap.plotting import plot_result
from asap.system import System


class ResultFileError(ValueError):
    """A file that is not a result written by
    [`SimulationResult.save`][asap.simulation.result.SimulationResult.save]."""


@dataclass(frozen=True)
class Divergence:
    """When a run counts as diverged, beyond stopping on a non-finite state or control
    (which always counts, and freezes the run).

    A bound exceeded does not stop the run: the result records ``diverged`` and the
    first time (``meta["diverged_at"]``) and what was exceeded
    (``meta["diverged_reason"]``).

    Parameters
    ----------
    state_norm:
        Largest Euclidean norm of the state (of ``states`` if given).
    state_box:
        ``(lower, upper)``: a box for every state (scalars or ``(n,)``; ``inf`` for none).
    tracking_error:
        Largest Euclidean distance from the cost's reference (over ``states`` if given),
        e.g. a position error.
    states:
        The state indices ``state_norm`` and ``tracking_error`` measure (default all).
    """

    state_norm: float | None = None
    state_box: tuple[Any, Any] | None = None
    tracking_error: float | None = None
    states: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("state_norm", "tracking_error"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, as_positive(name, value))
        if self.states is not None:
            object.__setattr__(self, "states", tuple(int(i) for i in self.states))

    def check(self, n_states: int) -> None:
        """Refuse state indices or a box that do not fit ``n_states`` states."""
        if self.states is not None and any(i < 0 or i >= n_states for i in self.states):
            raise ValueError(
                f"divergence.states must be state indices in [0, {n_states}), got "
                f"{self.states}"
            )
        if self.state_box is not None:
            as_bounds("divergence.state_box", self.state_box, n_states)

    def first_violation(
        self, time: np.ndarray, state: np.ndarray, reference: np.ndarray
    ) -> tuple[float, str] | None:
        """``(time, reason)`` of the first sample past a bound, or ``None``."""
        idx = list(range(state.shape[1])) if self.states is None else list(self.states)
        over = np.zeros(state.shape[0], dtype=bool)
        reasons = np.full(state.shape[0], "", dtype=object)
        checks = []
        if self.state_norm is not None:
            checks.append((np.linalg.norm(state[:, idx], axis=1) > self.state_norm,
                           f"state norm above {self.state_norm:g}"))
        if self.state_box is not None:
            lo, hi = as_bounds("divergence.state_box", self.state_box, state.shape[1])
            checks.append((np.any((state < lo) | (state > hi), axis=1), "state outside its box"))
        if self.tracking_error is not None:
            error = np.linalg.norm(state[:, idx] - reference[:, idx], axis=1)
            checks.append((error > self.tracking_error,
                           f"tracking error above {self.tracking_error:g}"))
        for hit, reason in reversed(checks):
            reasons = np.where(hit, reason, reasons)
            over |= hit
        if not np.any(over):
            return None
        k = int(np.argmax(over))
        return float(time[k]), str(reasons[k])


def with_suffix_added(path: str | os.PathLike, suffix: str) -> Path:
    """``path`` ending in ``suffix``: kept if it does, else with ``suffix`` appended.

    Appended rather than replaced, so that a name with dots of its own (``R0.05``,
    ``run_zeta0.25``) is never cut short into another run's name.
    """
    path = Path(path)
    return path if path.name.endswith(suffix) else path.with_name(path.name + suffix)


RESULT_ARRAYS = (
    "time", "state", "control", "reference", "running_cost", "cost_to_date", "cycle_time",
)
"""The arrays every result file holds."""


@dataclass
class SimulationResult:
    """A closed-loop run, time-major: row ``k`` is time ``time[k]``.

    ``control[k]`` is held over ``[time[k], time[k + 1]]``; ``cost_to_date[k]`` is the
    integral of the running cost up to ``time[k]``; ``cycle_time[k]`` is the wall time
    of the controller cycle at ``time[k]`` in seconds. ``info`` holds per-cycle
    diagnostics (``(K, ...)`` arrays) and ``meta`` JSON-serialisable settings.
    """

    time: np.ndarray
    state: np.ndarray
    control: np.ndarray
    reference: np.ndarray
    running_cost: np.ndarray
    cost_to_date: np.ndarray
    cycle_time: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    info: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def total_cost(self) -> float:
        """The integral of the running cost over the run (eq. (3) without terminal)."""
        return float(self.cost_to_date[-1])

    @property
    def diverged(self) -> bool:
        """Whether the run stopped on a non-finite state or control, or went past the
        divergence bound it was given ([`Divergence`][asap.simulation.result.Divergence])."""
        return bool(self.meta.get("diverged", False))

    def save(self, path: str | os.PathLike) -> Path:
        """Save to a ``.npz`` file (``.npz`` is appended unless the name ends in it),
        written under a temporary name then renamed. Returns the file's path."""
        path = with_suffix_added(path, ".npz")
        arrays = {
            "time": self.time,
            "state": self.state,
            "control": self.control,
            "reference": self.reference,
            "running_cost": self.running_cost,
            "cost_to_date": self.cost_to_date,
            "cycle_time": self.cycle_time,
        }
        arrays.update({f"info__{k}": np.asarray(v) for k, v in self.info.items()})
        header = {
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "meta": self.meta,
        }
        arrays["header"] = np.asarray(json.dumps(header))
        return write_atomic(path, lambda tmp: np.savez_compressed(tmp, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> SimulationResult:
        """Load a result written by `save`.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        ResultFileError
            If the file is not a complete result written by `save` (truncated,
            empty, another kind of file); the message names the path.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no result file {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                if not hasattr(data, "files"):
                    raise ValueError("a single array, not an archive of a result")
                missing = [k for k in RESULT_ARRAYS + ("header",) if k not in data.files]
                if missing:
                    raise ValueError(f"it holds no {', '.join(missing)}")
                header = json.loads(str(data["header"]))
                info = {k[6:]: data[k] for k in data.files if k.startswith("info__")}
                arrays = {k: data[k] for k in RESULT_ARRAYS}
                return cls(
                    **arrays,
                    state_names=tuple(header["state_names"]),
                    input_names=tuple(header["input_names"]),
                    info=info,
                    meta=header["meta"],
                )
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile,
                json.JSONDecodeError) as exc:
            raise ResultFileError(
                f"{path} is not a result file written by SimulationResult.save: {exc}"
            ) from exc

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Export time, states, references, controls and costs as CSV (atomically).

        The last row has no control (nothing is applied after the final time).
        """
        names = (
            ["time"]
            + list(self.state_names)
            + [f"{n}_ref" for n in self.state_names]
            + list(self.input_names)
            + ["running_cost", "cost_to_date"]
        )
        K = self.control.shape[0]

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                writer = csv.writer(fh)
                writer.writerow(names)
                for k in range(self.time.shape[0]):
                    controls = (
                        [repr(float(v)) for v in self.control[k]]
                        if k < K
                        else [""] * len(self.input_names)
                    )
                    writer.writerow(
                        [repr(float(self.time[k]))]
                        + [repr(float(v)) for v in self.state[k]]
                        + [repr(float(v)) for v in self.reference[k]]
                        + controls
                        + [repr(float(self.running_cost[k])), repr(float(self.cost_to_date[k]))]
                    )

        return write_atomic(path, write)

    def plot(self, path: str | os.PathLike | None = None):
        """States against references and controls over time
        ([`asap.plotting.plot_result`][asap.plotting.plot_result])."""
        return plot_result(self, path)


def reference_trajectory(cost: Cost, times: jax.Array, n: int) -> jax.Array:
    """The cost's reference at ``times``, ``(K, n)`` (NaN for a cost without one)."""
    ref = cost.reference(times[0])
    if ref is None:
        return jnp.full((times.shape[0], n), jnp.nan)
    return jax.vmap(cost.reference)(times)


def build_result(
    plant: System,
    cost: Cost,
    ts: float,
    x0,
    states,
    controls,
    cost_increments,
    infos,
    stopped,
    cycle_times,
    *,
    substeps: int,
    engine: str,
    timing: str,
    meta: Mapping[str, Any] | None = None,
    commands=None,
    rate_limits: np.ndarray | None = None,
    divergence: Divergence | None = None,
) -> SimulationResult:
    """Assemble a [`SimulationResult`][asap.simulation.result.SimulationResult] from the arrays of
    one run.

    Parameters
    ----------
    plant, cost, ts:
        What the run simulated, the cost it integrated and its sampling period.
    x0:
        The initial state.
    states, controls, cost_increments:
        ``(K, n)`` the plant's states after each sample, ``(K, m)`` the controls it
        received and ``(K,)`` the running cost accrued over each sample.
    infos:
        The controller's per-cycle record (a NamedTuple of ``(K, ...)`` arrays).
    stopped:
        ``(K,)`` whether the run had stopped on a non-finite value by each sample.
    cycle_times:
        ``(K,)`` the controller's wall time per cycle (s).
    substeps, engine, timing, meta:
        Recorded in ``meta`` (``meta`` last, so a caller's keys win).
    commands:
        ``(K, m)`` what the controller commanded, where the plant received something
        else (slow actuators): kept as ``info["commanded_control"]``.
    rate_limits:
        The actuators' rates, recorded in ``meta`` by input name.
    divergence:
        The bounds past which the run counts as diverged
        ([`Divergence`][asap.simulation.result.Divergence]).
    """
    xs = np.asarray(states)
    K = xs.shape[0]
    all_times = np.arange(K + 1) * ts
    states_all = np.concatenate([np.asarray(x0)[None], xs], axis=0)
    # the control held from each sample on; the last state, after the run, keeps the
    # last control (for a cost that reads it)
    controls_all = np.asarray(controls)
    if controls_all.shape[0]:
        controls_all = np.concatenate([controls_all, controls_all[-1:]], axis=0)
    else:
        controls_all = np.zeros((1, plant.n_inputs))
    running = np.asarray(jax.vmap(cost.running_cost)(
        jnp.asarray(states_all), jnp.asarray(all_times), jnp.asarray(controls_all)
    ))
    ref = np.asarray(reference_trajectory(cost, jnp.asarray(all_times), plant.n_states))
    info = {k: np.asarray(v) for k, v in infos._asdict().items()} if hasattr(
        infos, "_asdict"
    ) else {}
    if commands is not None:
        info["commanded_control"] = np.asarray(commands)
    stopped = np.asarray(stopped)
    stopped_at = float(all_times[1 + int(np.argmax(stopped))]) if stopped.any() else None
    violation = None if divergence is None else divergence.first_violation(
        all_times, states_all, ref
    )
    diverged_at, reason = None, None
    if stopped_at is not None:
        diverged_at, reason = stopped_at, "non-finite state or control"
    if violation is not None and (diverged_at is None or violation[0] < diverged_at):
        diverged_at, reason = violation
    meta_all = {
        "plant": plant.name,
        "ts": ts,
        "t_final": K * ts,
        "substeps": int(substeps),
        "engine": engine,
        "timing": timing,
        "diverged": diverged_at is not None,
        "diverged_at": diverged_at,
        "diverged_reason": reason,
        "stopped_non_finite": stopped_at is not None,
        "plant_params": dict(zip(plant.param_names, map(float, plant.params), strict=True)),
    }
    if rate_limits is not None:
        meta_all["rate_limits"] = {
            name: (float(r) if np.isfinite(r) else None)
            for name, r in zip(plant.input_names, rate_limits, strict=True)
        }
    if meta:
        meta_all.update(dict(meta))
    return SimulationResult(
        time=all_times,
        state=states_all,
        control=np.asarray(controls),
        reference=ref,
        running_cost=running,
        cost_to_date=np.concatenate([[0.0], np.cumsum(np.asarray(cost_increments))]),
        cycle_time=np.asarray(cycle_times),
        state_names=plant.state_names,
        input_names=plant.input_names,
        info=info,
        meta=meta_all,
    )
