"""Results files: written atomically (complete or absent, never partial), JSON in one way;
output folders checked before the work that fills them."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def write_atomic(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename ``tmp_path`` onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; a results file is not
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return write_atomic(path, lambda p: p.write_text(text))


def json_ready(value: Any) -> Any:
    """``value`` in plain JSON types: mappings with string keys, lists for tuples and
    arrays, Python scalars for NumPy's, paths as strings, and non-finite floats as
    ``None`` (JSON has no NaN: a file with one does not load everywhere)."""
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically, through [`json_ready`][asap._io.json_ready].

    The text is built before anything is written, so data that cannot be serialised
    leaves an existing file as it was.
    """
    text = json.dumps(json_ready(data), indent=2, allow_nan=False, sort_keys=False)
    return write_text(path, text + "\n")


def _writable(folder: Path) -> OSError | None:
    """``None`` if a file can be made in the existing ``folder``, else why not.

    Asks the file system (an unnamed temporary file, gone when closed) rather than the
    permission bits: those say nothing of a read-only mount, or of a superuser.
    """
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        return exc
    return None


def check_output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """``path`` as a `Path` if it is a writable folder or can be made
    one; makes nothing.

    For a command to call before its long work, so that a bad output folder is refused
    at once rather than after the results are computed.

    Parameters
    ----------
    path:
        The output folder.
    what:
        How the messages name it (the command's option, e.g. ``"--out"``).

    Raises
    ------
    ValueError
        If ``path`` exists and is not a folder, or is a folder in which no file can be
        made; or, if it does not exist, the nearest of its parents that exists is not
        a folder or no folder can be made in it. The message names ``what`` and the
        path.
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"{what} {str(path)!r} exists and is not a folder")
        why = _writable(path)
        if why is not None:
            raise ValueError(f"{what} {str(path)!r} is not a writable folder (making a file "
                             f"in it failed: {why.strerror or why})")
        return path
    for parent in path.absolute().parents:
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise ValueError(f"{what} {str(path)!r} cannot be made: {str(parent)!r} is not "
                             "a folder")
        why = _writable(parent)
        if why is not None:
            raise ValueError(f"{what} {str(path)!r} cannot be made: {str(parent)!r} is not "
                             f"writable (making a file in it failed: {why.strerror or why})")
        break
    return path


def ensure_output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Make the output folder ``path`` (and its parents) if need be, and check that files
    can be written in it (`check_output_dir`).

    Parameters
    ----------
    path:
        The output folder.
    what:
        How the messages name it (the command's option, e.g. ``"--out"``).

    Returns
    -------
    pathlib.Path
        ``path``, an existing, writable folder.

    Raises
    ------
    ValueError
        If ``path`` is not, and cannot be made, a writable folder (the message names
        ``what`` and the path).
    """
    path = check_output_dir(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # e.g. made by another process as a file meanwhile
        raise ValueError(f"{what} {str(path)!r} cannot be made ({exc.strerror or exc})") from exc
    return check_output_dir(path, what)
