"""Models from files at start: ``ik-service --urdf FILE --tip LINK`` and ``[[models]]`` tables.

A :class:`~ik_service.wire.config.ModelFile` becomes the :class:`Registration` a register request
with the same fields would carry (:func:`registration_of`): the file is read as ``ik register``
reads it (:func:`ik_contract.robotfile.read_description`: size limit, UTF-8, xacro expanded,
mesh names made absolute from the package directories), an SRDF adds its passive joints to
``lock`` and, without a tip, gives the ``tip_link`` of its first chain group. The registration
then goes through :meth:`ik_service.wire.registrations.Registrations.install_files`, the path of
every registration.
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path

from ik_contract.robotfile import DescriptionError, model_id_of, read_description

from ik_service.errors import InvalidModel, InvalidOptions, TooLarge
from ik_service.wire.config import Limits, ModelFile
from ik_service.wire.records import Registration


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of one model from a file (``--urdf`` and its companions) and the tolerance."""
    g = p.add_argument_group("your own robot (more models: [[models]] tables in the TOML)")
    g.add_argument(
        "--urdf", metavar="FILE", help="register this URDF or xacro file at start (needs --tip)"
    )
    g.add_argument(
        "--tip",
        action="append",
        default=[],
        metavar="LINK",
        help="tip frame of --urdf (repeat for more tips; the first is the default)",
    )
    g.add_argument("--id", metavar="ID", help="model id of --urdf (default: the file's name)")
    g.add_argument(
        "--package-dir",
        action="append",
        default=[],
        metavar="DIR",
        help="where package:// mesh names and $(find PKG) of --urdf resolve (repeatable)",
    )
    g.add_argument(
        "--lock", action="append", default=[], metavar="JOINT", help="lock this joint (repeatable)"
    )
    g.add_argument(
        "--unlock",
        action="append",
        default=[],
        metavar="JOINT",
        help="keep this joint off the root-to-tip chains movable (repeatable; by default only "
        "the chains' joints move)",
    )
    g.add_argument("--srdf", metavar="FILE", help="SRDF of --urdf (passive joints are locked)")
    g.add_argument(
        "--measured-tolerance",
        type=float,
        metavar="X",
        help="given joint values this far outside a limit are clamped and accepted [rad or m] "
        "(default 1e-4; [limits] measured_tolerance)",
    )


def model_file_from_args(args: argparse.Namespace) -> ModelFile | None:
    """The :class:`ModelFile` of ``--urdf`` (None without it).

    Raises:
        InvalidOptions: companions without ``--urdf``, or ``--urdf`` without a tip.
    """
    if args.urdf is None:
        if args.tip or args.id or args.package_dir or args.lock or args.unlock or args.srdf:
            raise InvalidOptions("--tip, --id, --package-dir, --lock, --unlock, --srdf need --urdf")
        return None
    if not args.tip and not args.srdf:
        raise InvalidOptions(f"--urdf {args.urdf} needs --tip LINK (the frame to solve for)")
    return ModelFile(
        id=args.id or model_id_of(args.urdf),
        urdf=str(Path(args.urdf).expanduser().resolve()),
        tips=tuple(dict.fromkeys(args.tip)),
        lock=tuple(args.lock),
        unlock=tuple(args.unlock),
        package_dirs=tuple(str(Path(d).expanduser().resolve()) for d in args.package_dir),
        srdf=str(Path(args.srdf).expanduser().resolve()) if args.srdf else None,
    )


def registration_of(model: ModelFile, limits: Limits) -> Registration:
    """The registration of a model file (see the module docstring).

    Raises:
        TooLarge: the file (or its expansion) is over ``limits.max_urdf_bytes``.
        InvalidModel: it cannot be read, is not UTF-8, xacro is missing or failed, the SRDF is
            unusable, or there is no tip.
    """
    try:
        text = read_description(
            model.urdf, package_dirs=model.package_dirs, max_bytes=limits.max_urdf_bytes
        )
    except DescriptionError as exc:
        if exc.size is not None and exc.limit is not None:
            raise TooLarge(f"description {model.urdf}", exc.size, exc.limit) from None
        raise InvalidModel(str(exc)) from None
    tips, lock = list(model.tips), list(model.lock)
    if model.srdf is not None:
        passive, chain_tips = read_srdf(model.srdf)
        lock += [j for j in passive if j not in lock]
        tips = tips or chain_tips[:1]
    if not tips:
        raise InvalidModel(f"model '{model.id}' from {model.urdf} has no tip; give tip = \"LINK\"")
    description = model.description or f"from {Path(model.urdf).name}"
    return Registration.of(
        {"urdf": text, "tip": tips[0], "tips": tips[1:], "lock": lock, "unlock": model.unlock,
         "description": description[:256]}
    )  # fmt: skip


def read_srdf(path: str) -> tuple[list[str], list[str]]:
    """An SRDF's passive joints and the ``tip_link`` of each ``<group><chain>``, in file order.

    Raises:
        InvalidModel: the file cannot be read or is not well-formed XML.
    """
    try:
        root = ET.fromstring(Path(path).read_bytes())
    except (OSError, ET.ParseError) as exc:
        raise InvalidModel(f"cannot read the SRDF {path}: {exc}") from None
    passive = [e.get("name", "") for e in root.iter("passive_joint") if e.get("name")]
    tips = [e.get("tip_link", "") for e in root.iter("chain") if e.get("tip_link")]
    return passive, tips


__all__ = ["add_model_arguments", "model_file_from_args", "read_srdf", "registration_of"]
