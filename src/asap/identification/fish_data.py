"""The robotic fish's run files, read and checked, and runs batched for simulation.

The data are open-loop swimming runs of the MSU tail-actuated robotic fish: one folder
``Amp<A>Bias<B>`` per constant amplitude ``A`` and bias ``B`` in degrees, flapping at
1 Hz, with files ``STATES<k>.txt`` holding the columns ``t v1 v2 omega psi x y`` at
30 Hz and, optionally, ``control*.txt`` files with the commanded ``t A B`` (see the
data's README).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from asap.models.robotic_fish import virtual_inputs

FOLDER_PATTERN = re.compile(r"Amp(-?\d+(?:\.\d+)?)Bias(-?\d+(?:\.\d+)?)")
STATES_PATTERN = re.compile(r"STATES(\d+)\.txt")
#: The fitted channels, in the order of the velocity columns.
CHANNELS = ("v1", "v2", "omega")
#: The columns of a ``STATES<k>.txt`` file.
STATES_COLUMNS = ("t", "v1", "v2", "omega", "psi", "x", "y")
#: The columns of a ``control*.txt`` file.
CONTROL_COLUMNS = ("t", "amplitude", "bias")
#: The unit of each column, for the messages.
UNITS = {"t": "s", "v1": "m/s", "v2": "m/s", "omega": "rad/s", "psi": "rad", "x": "m",
         "y": "m", "amplitude": "deg", "bias": "deg"}
PLAUSIBLE_MAGNITUDE = {"t": 1e6, "v1": 10.0, "v2": 10.0, "omega": 100.0, "psi": 1e4,
                       "x": 1e4, "y": 1e4}
"""Largest magnitude accepted in each column of a ``STATES`` file, in its unit.

Each is far beyond a swimming robot's run (the real runs reach 0.26 m/s, 2.8 rad/s,
5.7 rad of yaw, 1.2 m and 12 s): 10 m/s, 100 rad/s (16 turns a second), 1e4 rad of
unwrapped yaw (1600 turns), 10 km and 1e6 s (11 days). A value beyond it is an export
or unit error (the yaw rate in degrees per second, speeds in mm/s), or a corrupted
number such as ``1e308``, which the fit would otherwise meet as an overflow deep in its
least squares. The bounds also keep every square and sum of the fit well inside
float64's range."""
#: Fewest samples a run file may hold.
MIN_SAMPLES = 10


class FishDataError(ValueError):
    """A data folder or file does not have the documented layout."""


@dataclass(frozen=True, eq=False)
class FishRun:
    """One open-loop run under constant amplitude and bias.

    Attributes
    ----------
    name:
        ``"<folder>/<file>"``, e.g. ``"Amp15Bias-20/STATES1.txt"``.
    folder:
        The folder name (one experimental condition).
    t:
        Sample times (s), ``(n,)``, uniform.
    velocities:
        Measured ``(v1, v2, omega)``, ``(n, 3)`` (m/s, m/s, rad/s).
    pose:
        Measured ``(x, y, psi)``, ``(n, 3)`` (m, m, rad).
    amplitude_deg, bias_deg:
        The constant tail amplitude and bias (degrees).
    """

    name: str
    folder: str
    t: np.ndarray
    velocities: np.ndarray
    pose: np.ndarray
    amplitude_deg: float
    bias_deg: float

    @property
    def virtual_inputs(self) -> np.ndarray:
        """``(w1, w2)`` of the run's amplitude and bias, see ``virtual_inputs``."""
        return np.asarray(virtual_inputs(np.deg2rad(self.amplitude_deg), np.deg2rad(self.bias_deg)))


def _read_table(path: Path, columns: Sequence[str],
                limits: Mapping[str, float] | None = None) -> np.ndarray:
    """A whitespace-separated numeric table with the named ``columns``, or a clear error.

    Every value must be finite and, for a column in ``limits``, at most its limit in
    magnitude; a refusal names the file, the line and the column.
    """
    limits = limits or {}
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FishDataError(f"cannot read {path}: {exc}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != len(columns):
            raise FishDataError(
                f"{path}:{lineno}: expected {len(columns)} columns ({' '.join(columns)}), "
                f"got {len(fields)}: {line!r}"
            )
        row = []
        for col, (name, field) in enumerate(zip(columns, fields, strict=True), start=1):
            try:
                value = float(field)
            except ValueError as exc:
                raise FishDataError(
                    f"{path}:{lineno}: column {col} ({name}): not a number: {field!r}"
                ) from exc
            if not math.isfinite(value):
                raise FishDataError(
                    f"{path}:{lineno}: column {col} ({name}): non-finite value {field!r}; "
                    "every value must be a finite number"
                )
            limit = limits.get(name)
            if limit is not None and abs(value) > limit:
                raise FishDataError(
                    f"{path}:{lineno}: column {col} ({name}): {field} is beyond the plausible "
                    f"magnitude {limit:g} {UNITS[name]} of a swimming run (a unit or "
                    "export error?)"
                )
            row.append(value)
        rows.append(row)
    if not rows:
        raise FishDataError(f"{path} holds no data")
    return np.asarray(rows, dtype=np.float64)


def _check_controls(folder: Path, amplitude: float, bias: float) -> None:
    """The control files, where present, must command the folder's constant inputs."""
    for path in sorted(folder.glob("control*.txt")):
        table = _read_table(path, CONTROL_COLUMNS)
        bad = (np.abs(table[:, 1] - amplitude) > 1e-9) | (np.abs(table[:, 2] - bias) > 1e-9)
        if bad.any():
            k = int(np.argmax(bad))
            raise FishDataError(
                f"{path}: row {k + 1} commands amplitude {table[k, 1]:g}, bias "
                f"{table[k, 2]:g}; the folder name says {amplitude:g}, {bias:g}"
            )


def load_fish_runs(data_dir: str | os.PathLike) -> list[FishRun]:
    """Read every ``Amp<A>Bias<B>/STATES<k>.txt`` run under ``data_dir``.

    Parameters
    ----------
    data_dir:
        A folder laid out as the robotic-fish data (see the module docstring). Folders
        whose names do not match ``Amp<A>Bias<B>`` are ignored.

    Returns
    -------
    list of FishRun
        Sorted by folder, then run number.

    Raises
    ------
    FileNotFoundError
        ``data_dir`` does not exist or is not a folder.
    FishDataError
        No run folders, a run folder without ``STATES`` files, a malformed file
        (column count, non-numeric or non-finite entries, a value beyond
        `PLAUSIBLE_MAGNITUDE`, too few samples, time not increasing uniformly), or
        control files contradicting the folder name. The message names the file, and
        for a bad value its line and column.
    """
    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"fish data folder not found: {root}")
    folders = sorted(
        (d for d in root.iterdir() if d.is_dir() and FOLDER_PATTERN.fullmatch(d.name)),
        key=lambda d: d.name,
    )
    if not folders:
        raise FishDataError(f"{root} holds no run folders named Amp<A>Bias<B> (e.g. Amp15Bias-20)")
    runs: list[FishRun] = []
    for folder in folders:
        match = FOLDER_PATTERN.fullmatch(folder.name)
        amplitude, bias = float(match[1]), float(match[2])
        _check_controls(folder, amplitude, bias)
        files = sorted(
            (f for f in folder.iterdir() if STATES_PATTERN.fullmatch(f.name)),
            key=lambda f: int(STATES_PATTERN.fullmatch(f.name)[1]),
        )
        if not files:
            raise FishDataError(f"{folder} holds no STATES<k>.txt run files")
        for path in files:
            table = _read_table(path, STATES_COLUMNS, PLAUSIBLE_MAGNITUDE)
            if table.shape[0] < MIN_SAMPLES:
                raise FishDataError(
                    f"{path}: {table.shape[0]} samples, at least {MIN_SAMPLES} needed"
                )
            steps = np.diff(table[:, 0])
            dt = float(np.median(steps))
            if dt <= 0 or np.any(np.abs(steps - dt) > 0.1 * dt):
                k = int(np.argmax(np.abs(steps - dt)))
                raise FishDataError(
                    f"{path}: time must increase uniformly; step {k + 1} is {steps[k]:g} s "
                    f"against a median of {dt:g} s"
                )
            runs.append(
                FishRun(
                    name=f"{folder.name}/{path.name}",
                    folder=folder.name,
                    t=table[:, 0],
                    velocities=table[:, 1:4],
                    pose=table[:, [5, 6, 4]],
                    amplitude_deg=amplitude,
                    bias_deg=bias,
                )
            )
    return runs


def lowpass(y: np.ndarray, fs: float, cutoff_hz: float = 0.7, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass of ``y`` along axis 0 (Gustafsson's edge handling).

    Removes the tail-beat wobble (about 2 Hz) that the averaged model cannot reproduce.

    Parameters
    ----------
    y:
        Samples along axis 0.
    fs:
        Sample rate (Hz).
    cutoff_hz:
        Cutoff frequency (Hz).
    order:
        Order of the Butterworth filter (applied forward and backward).

    Returns
    -------
    numpy.ndarray
        The filtered samples, shaped as ``y``.
    """
    b, a = signal.butter(order, cutoff_hz, fs=fs)
    return signal.filtfilt(b, a, y, axis=0, method="gust")


@dataclass(frozen=True, eq=False)
class RunBatch:
    """Runs padded to a common length for one vmapped simulation.

    Attributes
    ----------
    runs:
        The runs, in the order of the batch's rows.
    dt:
        The common sample step (s).
    measured, lowpassed:
        The measured and the low-passed velocities, ``(R, N, 3)``, zero past each run's
        end.
    mask:
        ``(R, N)``: 1 on each run's samples, 0 on the padding.
    x0:
        The smoothed initial velocities, ``(R, 3)``.
    w:
        The virtual inputs, ``(R, 2)``.
    """

    runs: tuple[FishRun, ...]
    dt: float
    measured: np.ndarray
    lowpassed: np.ndarray
    mask: np.ndarray
    x0: np.ndarray
    w: np.ndarray

    @property
    def steps(self) -> int:
        """Integration steps of the longest run."""
        return self.measured.shape[1] - 1

    @property
    def folders(self) -> list[str]:
        """The folders (conditions) of the runs, sorted."""
        return sorted({r.folder for r in self.runs})


def make_batch(
    runs: Sequence[FishRun], dt: float | None = None, cutoff_hz: float = 0.7
) -> RunBatch:
    """Pad ``runs`` into a [`RunBatch`][asap.identification.fish_data.RunBatch].

    The initial state of each run is the low-passed measurement at its first sample
    (never the raw sample: that carries the wobble).

    Parameters
    ----------
    runs:
        The runs, all at the same sample step.
    dt:
        The sample step (s); default the median step of ``runs``.
    cutoff_hz:
        Cutoff of the zero-phase low-pass ([`lowpass`][asap.identification.fish_data.lowpass]).

    Returns
    -------
    RunBatch

    Raises
    ------
    FishDataError
        No runs, or a run whose sample step differs from ``dt`` by more than 1 %.
    """
    if not runs:
        raise FishDataError("no runs to batch")
    if dt is None:
        dt = float(np.median(np.concatenate([np.diff(r.t) for r in runs])))
    for r in runs:
        step = float(np.median(np.diff(r.t)))
        if abs(step - dt) > 0.01 * dt:
            raise FishDataError(f"{r.name}: sample step {step:g} s differs from {dt:g} s")
    n = max(len(r.t) for r in runs)
    count = len(runs)
    measured = np.zeros((count, n, 3))
    lowpassed = np.zeros((count, n, 3))
    mask = np.zeros((count, n))
    for i, r in enumerate(runs):
        k = len(r.t)
        measured[i, :k] = r.velocities
        lowpassed[i, :k] = lowpass(r.velocities, 1.0 / dt, cutoff_hz)
        mask[i, :k] = 1.0
    return RunBatch(
        runs=tuple(runs),
        dt=dt,
        measured=measured,
        lowpassed=lowpassed,
        mask=mask,
        x0=lowpassed[:, 0, :].copy(),
        w=np.stack([r.virtual_inputs for r in runs]),
    )
