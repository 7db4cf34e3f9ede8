"""``ik register FILE --tip LINK [--id ID]``: register a URDF or xacro file over the wire.

::

    ik register my_arm.urdf --tip tool0                        # id my_arm (the file's name)
    ik register robot.urdf.xacro --tip tool0 --id arm2 --package-dir ~/ws/src
    ik register tiago.urdf --tip arm_7_link --unlock head_1_joint --replace

The file is read here, on the client (:func:`ik_contract.robotfile.read_description`: at most
``--max-bytes``, UTF-8, a ``.xacro`` expanded with the ``xacro`` package, mesh names made absolute
from ``--package-dir`` and the file's folder, so traces on this machine draw the meshes) and its
text sent as a register request to every instance. Only the joints on the root-to-tip chains of
the tips move; ``--unlock`` keeps more, ``--lock`` locks some on the chain. The older form
``ik register ID FILE`` is accepted too.
"""

from __future__ import annotations

import argparse
from typing import Any

from ik_contract.robotfile import MAX_BYTES, model_id_of, read_description

from ik_client.client import IKClient
from ik_client.cliutil import UsageError, print_json


def add_register_parser(sub: Any) -> argparse.ArgumentParser:
    """Add the ``register`` subcommand to ``ik``'s subparsers (returns its parser)."""
    s = sub.add_parser(
        "register",
        help="register a model from a URDF or xacro file (every instance)",
        description=__doc__.split("\n", 1)[0] if __doc__ else None,
    )
    s.add_argument(
        "file", nargs="+", metavar="FILE", help="URDF or .xacro file (or ID FILE, the older form)"
    )
    s.add_argument("--tip", required=True, help="default tip frame")
    s.add_argument("--id", help="model id, [a-z0-9_-]{1,64} (default: the file's name)")
    s.add_argument("--tips", nargs="+", default=[], metavar="FRAME", help="further tip frames")
    s.add_argument(
        "--lock", nargs="+", default=[], metavar="JOINT", help="joints locked, on a chain or not"
    )
    s.add_argument(
        "--unlock",
        nargs="+",
        default=[],
        metavar="JOINT",
        help="joints off the root-to-tip chains kept movable (default: none)",
    )
    s.add_argument(
        "--package-dir",
        action="append",
        default=[],
        metavar="DIR",
        help="where package://PKG mesh names and $(find PKG) resolve (repeatable)",
    )
    s.add_argument("--description", default="", help="one line for listings")
    s.add_argument(
        "--replace", action="store_true", help="replace the model registered under this id"
    )
    s.add_argument(
        "--max-bytes",
        type=int,
        default=MAX_BYTES,
        help=f"largest description sent [bytes] (default {MAX_BYTES})",
    )
    s.set_defaults(func=cmd_register)
    return s


def cmd_register(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik register FILE --tip LINK``.

    Raises:
        UsageError: two ids, or more than ID FILE.
        DescriptionError: a file that cannot be read (missing, not UTF-8, too big, xacro missing
            or failing). Both are ValueErrors: ``ik`` prints them and exits 2.
    """
    if len(args.file) > 2:
        raise UsageError(f"ik register takes FILE (or ID FILE), got {args.file}")
    model, path = args.file if len(args.file) == 2 else [None, args.file[0]]
    if model is not None and args.id is not None and model != args.id:
        raise UsageError(f"two ids given: {model} and --id {args.id}")
    model = model or args.id or model_id_of(path)
    urdf = read_description(path, package_dirs=args.package_dir, max_bytes=args.max_bytes)
    m = ik.register(
        model,
        urdf,
        args.tip,
        args.lock,
        tips=args.tips,
        unlock=args.unlock,
        description=args.description,
        replace=args.replace,
    )
    if args.json:
        print_json(m.to_json())
    else:
        print(f"registered {m.model}: {m.dof} joints ({', '.join(m.joint_names)}), "
              f"tips {', '.join(m.tips)}")  # fmt: skip
    return 0


__all__ = ["add_register_parser", "cmd_register"]
