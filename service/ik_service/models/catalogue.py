"""Discovery of the robots shipped by the installed example-robot-data distribution.

example-robot-data 6 on PyPI ships URDFs and meshes under a cmeel prefix inside site-packages and
no Python loader; this module finds that folder through the distribution's own file list, never
through a hard-coded absolute path.
"""

from __future__ import annotations

import functools
import importlib.metadata
from pathlib import Path

from ik_contract.robotfile import shipped_robots_dir

from ik_service.errors import InvalidModel

_DIST = "example-robot-data"
_MARKER = "share/example-robot-data/robots"


@functools.cache
def robots_dir() -> Path:
    """Return the ``.../share/example-robot-data/robots`` folder of the installed distribution.

    Raises:
        InvalidModel: if example-robot-data is not installed or ships no robots folder.

    """
    root = shipped_robots_dir()
    if root is not None:
        return root
    try:
        importlib.metadata.distribution(_DIST)
    except importlib.metadata.PackageNotFoundError as exc:
        raise InvalidModel(f"the '{_DIST}' package is not installed") from exc
    raise InvalidModel(f"the installed '{_DIST}' ships no '{_MARKER}' folder")


@functools.cache
def shipped_urdfs() -> dict[str, Path]:
    """Map a relative path such as ``panda_description/urdf/panda.urdf`` to its absolute path."""
    root = robots_dir()
    return {str(p.relative_to(root)): p for p in sorted(root.glob("*/*/*.urdf"))}


def urdf_path(relative: str) -> Path:
    """Absolute path of a URDF shipped by example-robot-data.

    Raises:
        InvalidModel: if the package does not ship that file.

    """
    path = robots_dir() / relative
    if not path.is_file():
        raise InvalidModel(
            f"example-robot-data ships no '{relative}'; shipped: {sorted(shipped_urdfs())[:20]}..."
        )
    return path
