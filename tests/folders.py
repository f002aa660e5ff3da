"""Folders for the tests of output paths."""

import pytest


def read_only_folder(tmp_path):
    """A folder no file can be made in, or a skip where this user writes anywhere."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        (folder / "probe").touch()
    except PermissionError:
        return folder
    folder.chmod(0o755)
    pytest.skip("this user writes in read-only folders (the superuser)")
