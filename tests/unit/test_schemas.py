"""The schemas are valid JSON Schemas, their examples validate, the validators reject bad input."""

from __future__ import annotations

import copy

import ik_schemas
import jsonschema
import pytest

NAMES = ik_schemas.names()
EXAMPLES = ik_schemas.examples()


def test_every_request_has_a_schema_and_examples() -> None:
    for name in ik_schemas.REQUESTS:
        assert name in NAMES
        assert ik_schemas.examples(name), f"no example for {name}"
    for reply in ("info_reply", "fk_reply", "solve_reply", "register_reply", "error_reply"):
        assert reply in NAMES and ik_schemas.examples(reply)


@pytest.mark.parametrize("name", NAMES)
def test_schema_is_valid_draft7_and_compiles(name: str) -> None:
    schema = ik_schemas.load(name)
    jsonschema.Draft7Validator.check_schema(schema)
    assert schema["$id"] == f"{ik_schemas.BASE_URI}{name}.json"
    assert callable(ik_schemas.validator(name))


@pytest.mark.parametrize("example", sorted(EXAMPLES))
def test_example_validates_with_both_validators(example: str) -> None:
    name = example.split(".", 1)[0]
    message = EXAMPLES[example]
    ik_schemas.validator(name)(message)
    from referencing import Registry, Resource
    from referencing.jsonschema import DRAFT7

    registry: Registry = Registry().with_resources(
        (ik_schemas.BASE_URI + f"{n}.json", Resource.from_contents(ik_schemas.load(n), DRAFT7))
        for n in NAMES
    )
    jsonschema.Draft7Validator(ik_schemas.load(name), registry=registry).validate(message)


@pytest.mark.parametrize(
    ("mutate", "where"),
    [
        (lambda m: m.pop("v"), []),
        (lambda m: m.update(v="1"), ["v"]),
        (lambda m: m["target"].update(position=[0.0, 1.0]), ["target", "position"]),
        (lambda m: m["target"].update(orientation=[0, 0, 1]), ["target", "orientation"]),
        (lambda m: m["target"].update(extra=1), ["target"]),
        (lambda m: m.update(targets=[m["target"]]), ["targets"]),
        (lambda m: m.pop("target"), []),
        (lambda m: m.update(mode="fast"), ["mode"]),
        (lambda m: m.update(timeout_ms=0), ["timeout_ms"]),
        (lambda m: m.update(tolerance={"position": -1}), ["tolerance", "position"]),
        (lambda m: m.update(seed={"name": ["a"]}), ["seed"]),
        (lambda m: m.update(request_id=[1]), ["request_id"]),
    ],
)
def test_solve_request_violations_are_located(mutate, where) -> None:
    message = copy.deepcopy(EXAMPLES["solve_request.single"])
    mutate(message)
    with pytest.raises(ik_schemas.JsonSchemaValueException) as info:
        ik_schemas.validator("solve_request")(message)
    assert ik_schemas.error_path(info.value)[: len(where)] == where


def test_unknown_schema_names_the_valid_ones() -> None:
    with pytest.raises(KeyError, match="solve_request"):
        ik_schemas.load("nope")


def test_remote_references_are_never_fetched() -> None:
    with pytest.raises(ValueError, match="refusing"):
        ik_schemas._resolve("https://example.com/evil.json")
