"""The wire contract v1 of the IK service: one JSON Schema per message, with examples.

The schemas are package data (``ik_contract/*.json``), so an installed (non-editable) package finds
them. Validators are compiled once with fastjsonschema (cost per message: ``bench/RESULTS.md``)::

    from ik_contract import validator
    validate = validator("solve_request")
    validate(message)  # raises fastjsonschema.JsonSchemaValueException

Cross-file references (``common.json#/definitions/pose``) are resolved from the package itself;
nothing is fetched over the network.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from importlib import resources
from typing import Any

import fastjsonschema

VERSION = 1
"""Protocol version of this contract (the ``v`` field of every request)."""

BASE_URI = "https://ik-service.local/schemas/"
"""Base of the schemas' ``$id``; references are resolved locally under it."""

REQUESTS = (
    "info_request",
    "fk_request",
    "solve_request",
    "register_request",
    "unregister_request",
    "definition_request",
)
"""Request messages of the query services."""

Validator = Callable[[Any], Any]
"""A compiled validator: returns the message, raises ``JsonSchemaValueException`` if invalid."""

JsonSchemaValueException = fastjsonschema.JsonSchemaValueException


def _root() -> Any:
    return resources.files(__name__)


def names() -> list[str]:
    """Names of every schema shipped (file stems, e.g. ``solve_request``)."""
    return sorted(
        p.name[: -len(".json")]
        for p in _root().iterdir()
        if p.name.endswith(".json") and p.is_file()
    )


@functools.cache
def load(name: str) -> dict[str, Any]:
    """The schema ``name`` (a file stem such as ``solve_request``) as a dict.

    Raises:
        KeyError: if there is no such schema; the message lists the valid names.
    """
    path = _root() / f"{name}.json"
    if not path.is_file():
        raise KeyError(f"no schema '{name}'; available: {names()}")
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data


def _resolve(uri: str) -> dict[str, Any]:
    if not uri.startswith(BASE_URI):
        raise ValueError(f"refusing to fetch schema {uri!r}: only {BASE_URI}* is resolved locally")
    stem = uri[len(BASE_URI) :].split("#", 1)[0]
    return load(stem[: -len(".json")] if stem.endswith(".json") else stem)


@functools.cache
def validator(name: str) -> Validator:
    """The compiled fastjsonschema validator of schema ``name`` (compiled once, then cached)."""
    compiled: Validator = fastjsonschema.compile(load(name), handlers={"https": _resolve})
    return compiled


@functools.cache
def definition_validator(name: str) -> Validator:
    """A compiled validator of one shared definition of ``common.json`` (e.g. ``pose``)."""
    if name not in load("common")["definitions"]:
        raise KeyError(
            f"no definition '{name}'; available: {sorted(load('common')['definitions'])}"
        )
    ref = {"$ref": f"{BASE_URI}common.json#/definitions/{name}"}
    compiled: Validator = fastjsonschema.compile(ref, handlers={"https": _resolve})
    return compiled


def examples(name: str | None = None) -> dict[str, Any]:
    """Examples shipped with the schemas, keyed ``<schema>.<example>``.

    Args:
        name: only the examples of this schema (all of them when None).
    """
    out: dict[str, Any] = {}
    folder = _root() / "examples"
    for p in sorted(folder.iterdir(), key=lambda x: x.name):
        if not p.name.endswith(".json"):
            continue
        stem = p.name[: -len(".json")]
        if name is None or stem.split(".", 1)[0] == name:
            out[stem] = json.loads(p.read_text(encoding="utf-8"))
    return out


def error_path(exc: JsonSchemaValueException) -> list[str | int]:
    """The location of a validation error inside the message (without the leading ``data``)."""
    path: list[str | int] = list(exc.path or [])
    if path and path[0] == "data":
        path = path[1:]
    return path


__all__ = [
    "BASE_URI",
    "REQUESTS",
    "VERSION",
    "JsonSchemaValueException",
    "Validator",
    "definition_validator",
    "error_path",
    "examples",
    "load",
    "names",
    "validator",
]
