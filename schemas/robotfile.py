"""A robot description file (URDF or xacro) turned into the URDF text a register request carries.

Shared by the service (``ik-service --urdf``, the ``[[models]]`` table) and the client
(``ik register``), so a file gives the same text whichever side reads it:

1. the file must exist, be at most ``max_bytes`` long and be UTF-8 text;
2. a ``.xacro`` file (``robot.urdf.xacro`` too) is expanded with the ``xacro`` package from PyPI
   (``pip install xacro``); ``$(find PKG)`` resolves in the package directories;
3. mesh file names are made absolute (:func:`resolve_meshes`): ``package://PKG/rest`` becomes
   ``DIR/PKG/rest`` for the first package directory ``DIR`` holding ``PKG`` (or named ``PKG``), and
   a relative name is taken from the file's folder. A name that resolves nowhere is kept as it is.

The text is what the kinematics are built from; meshes are never read here, only their folders
looked up, so a trace of the model can draw them later on the same machine.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

MAX_BYTES = 2_000_000
"""Default size limit of a description [bytes] (the service's ``limits.max_urdf_bytes``)."""

_MESH = re.compile(r"""(<mesh\b[^>]*?\bfilename\s*=\s*)(["'])(.*?)\2""", re.DOTALL)
_PACKAGE = re.compile(r"package://([^/]+)/(.*)", re.DOTALL)


class DescriptionError(ValueError):
    """A description file that cannot be read, expanded or is too large (reason in the message).

    Attributes:
        size: the size [bytes] when the file or its expansion is too large, else None.
        limit: the size limit then [bytes].
    """

    def __init__(self, message: str, size: int | None = None, limit: int | None = None) -> None:
        super().__init__(message)
        self.size, self.limit = size, limit


def model_id_of(path: str | Path) -> str:
    """The default model id of a file: ``My-Arm.urdf.xacro`` -> ``my-arm`` (``[a-z0-9_-]``)."""
    stem = Path(path).name.split(".")[0].lower()
    return (
        "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "_" for c in stem)[:64]
        or "model"
    )


def shipped_file(source: str) -> Path | None:
    """The file of a model whose info ``source`` is ``example-robot-data:REL``, if installed here.

    Looks in the installed ``example-robot-data`` distribution (its ``share/example-robot-data/
    robots`` folder); None for another source or when the package is not installed.
    """
    prefix = "example-robot-data:"
    root = shipped_robots_dir() if source.startswith(prefix) else None
    path = None if root is None else root / source[len(prefix) :]
    return path if path is not None and path.is_file() else None


def shipped_robots_dir() -> Path | None:
    """The ``.../share/example-robot-data/robots`` folder of the installed example-robot-data.

    Found through the distribution's own file list (never a hard-coded path); None when the
    package is not installed or ships no such folder.
    """
    import importlib.metadata

    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        return None
    marker = "share/example-robot-data/robots"
    for entry in dist.files or ():
        text = str(entry)
        pos = text.find(marker)
        if pos >= 0:
            return Path(str(dist.locate_file(text[: pos + len(marker)])))
    return None


def is_xacro(path: str | Path) -> bool:
    """True for a xacro file (``.xacro``, e.g. ``robot.urdf.xacro``)."""
    return str(path).endswith(".xacro")


def read_description(
    path: str | Path,
    *,
    package_dirs: Sequence[str | Path] = (),
    max_bytes: int = MAX_BYTES,
) -> str:
    """The URDF text of a URDF or xacro file, with absolute mesh file names.

    Args:
        path: the file.
        package_dirs: folders where ``package://PKG`` and ``$(find PKG)`` resolve (a folder that
            holds ``PKG``, or ``PKG`` itself); the ancestors of the file are tried after them.
        max_bytes: size limit of the file and of the expanded text [bytes].

    Raises:
        DescriptionError: missing or unreadable file, not UTF-8, over ``max_bytes``, xacro not
            installed or failing.
    """
    path = Path(path).expanduser()
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DescriptionError(f"{path}: no such file") from None
    except OSError as exc:
        raise DescriptionError(f"cannot read {path}: {exc.strerror or exc}") from None
    _check_size(path, len(raw), max_bytes)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DescriptionError(
            f"{path} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
            "save it as UTF-8"
        ) from None
    dirs = [Path(d).expanduser() for d in package_dirs]
    if is_xacro(path):
        text = expand_xacro(path, dirs)
        _check_size(path, len(text.encode("utf-8")), max_bytes, "expanded ")
    return resolve_meshes(text, path.parent, dirs)


def _check_size(path: Path, size: int, max_bytes: int, what: str = "") -> None:
    if size > max_bytes:
        raise DescriptionError(
            f"{path}: the {what}description is {size} bytes, over the limit of {max_bytes} "
            "(limits.max_urdf_bytes)",
            size,
            max_bytes,
        )


def expand_xacro(path: Path, package_dirs: Sequence[Path] = ()) -> str:
    """Expand a xacro file with the ``xacro`` package; ``$(find PKG)`` looks in ``package_dirs``.

    Raises:
        DescriptionError: xacro is not installed (the message names ``pip install xacro``), or
            the expansion failed (its message).
    """
    try:
        import xacro
        from xacro import substitution_args
    except ImportError:
        raise DescriptionError(
            f"{path} is a xacro file and the xacro package is not installed: "
            "pip install xacro (or expand it first: xacro FILE > robot.urdf)"
        ) from None
    with _find_in(substitution_args, path, package_dirs):
        try:
            doc = xacro.process_file(str(path))
        except Exception as exc:  # xacro raises XacroException, OSError, XML errors, ...
            raise DescriptionError(f"xacro cannot expand {path}: {exc}") from None
    return str(doc.toprettyxml(indent="  "))


@contextlib.contextmanager
def _find_in(module: object, path: Path, package_dirs: Sequence[Path]) -> Iterator[None]:
    """Make xacro's ``$(find PKG)`` look in ``package_dirs`` (it asks ament otherwise)."""
    original = getattr(module, "_eval_find", None)

    def find(pkg: str) -> str:
        root = package_root(pkg, package_dirs, path.parent)
        if root is not None:
            return str(root)
        if original is not None:
            with contextlib.suppress(Exception):
                return str(original(pkg))
        raise DescriptionError(
            f"$(find {pkg}) in {path}: no package '{pkg}' in the package directories "
            f"{[str(d) for d in package_dirs]}; add one with --package-dir"
        )

    module._eval_find = find  # type: ignore[attr-defined]
    try:
        yield
    finally:
        module._eval_find = original  # type: ignore[attr-defined]


def package_root(name: str, package_dirs: Sequence[Path], near: Path | None = None) -> Path | None:
    """The folder of package ``name``: ``DIR/name`` or ``DIR`` itself when named ``name``.

    The package directories are tried first, then (``near``) the ancestors of that folder.
    """
    candidates = list(package_dirs)
    if near is not None:
        candidates += [near.resolve(), *near.resolve().parents]
    for d in candidates:
        if d.name == name and d.is_dir():
            return d.resolve()
        if (d / name).is_dir():
            return (d / name).resolve()
    return None


def resolve_meshes(text: str, base_dir: Path, package_dirs: Sequence[Path] = ()) -> str:
    """``text`` with every ``<mesh filename>`` that resolves made absolute (module docstring)."""

    def absolute(match: re.Match[str]) -> str:
        head, quote, name = match.group(1), match.group(2), match.group(3)
        resolved = _resolve(name, base_dir, package_dirs)
        return f"{head}{quote}{name if resolved is None else resolved}{quote}"

    return _MESH.sub(absolute, text)


def _resolve(name: str, base_dir: Path, package_dirs: Sequence[Path]) -> str | None:
    package = _PACKAGE.match(name)
    if package is not None:
        root = package_root(package.group(1), package_dirs, base_dir)
        return None if root is None else str(root / package.group(2))
    if name.startswith("file://"):
        return None
    if "://" in name or Path(name).is_absolute():
        return None
    return str((base_dir / name).resolve())


__all__ = [
    "MAX_BYTES",
    "DescriptionError",
    "expand_xacro",
    "is_xacro",
    "model_id_of",
    "package_root",
    "read_description",
    "resolve_meshes",
    "shipped_file",
    "shipped_robots_dir",
]
