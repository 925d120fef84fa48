"""Naming the robot's URDF in a log so that another machine can find it.

A URDF shipped by a Python package is recorded as ``<distribution>:<path inside its robots
folder>``, e.g. ``example-robot-data:so_arm_description/urdf/so101.urdf``; any other URDF by
its path as given. Reading resolves both forms, and also an absolute path recorded on another
machine that points into an example-robot-data installation (logs written before the
package-relative form existed).
"""

from __future__ import annotations

import importlib.metadata
import os
from pathlib import Path

#: Distributions whose URDFs are recorded package-relative, and their robots folder.
_PACKAGES = {"example-robot-data": "cmeel.prefix/share/example-robot-data/robots"}


def _package_root(dist_name: str) -> Path | None:
    try:
        dist = importlib.metadata.distribution(dist_name)
    except importlib.metadata.PackageNotFoundError:
        return None
    return Path(str(dist.locate_file(_PACKAGES[dist_name])))


def urdf_identifier(path: str | os.PathLike[str]) -> str:
    """The identifier to record for the URDF at `path`: package-relative when the file is
    inside a known package's robots folder (installed here), else the path itself."""
    p = Path(path)
    for dist_name, folder in _PACKAGES.items():
        posix = p.as_posix()
        if f"/{folder}/" in posix:
            return f"{dist_name}:{posix.split(f'/{folder}/', 1)[1]}"
        root = _package_root(dist_name)
        if root is not None:
            try:
                return f"{dist_name}:{p.resolve().relative_to(root.resolve()).as_posix()}"
            except ValueError:
                pass
    return str(p)


def resolve_urdf(identifier: str) -> Path | None:
    """The local file an identifier (package-relative or a path) names, or None when it is
    empty or not found on this machine. A path into a robot package's installation (e.g.
    another virtual environment's example-robot-data) resolves to this installation's copy,
    so a log replays with the robot model of the environment that reads it."""
    if not identifier:
        return None
    dist_name, sep, rel = identifier.partition(":")
    if sep and dist_name in _PACKAGES:
        root = _package_root(dist_name)
        p = None if root is None else root / rel
        return p if p is not None and p.is_file() else None
    p = Path(identifier)
    for dist_name, folder in _PACKAGES.items():  # recorded in another environment
        if f"/{folder}/" in p.as_posix():
            local = resolve_urdf(f"{dist_name}:{p.as_posix().split(f'/{folder}/', 1)[1]}")
            if local is not None:
                return local
    return p if p.is_file() else None
