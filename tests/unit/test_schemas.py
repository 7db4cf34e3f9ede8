"""The schemas are valid JSON Schemas, their examples validate, the validators reject bad input."""

from __future__ import annotations

import copy

import ik_contract
import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st
from ik_contract import keys

NAMES = ik_contract.names()
EXAMPLES = ik_contract.examples()


def test_every_request_has_a_schema_and_examples() -> None:
    for name in ik_contract.REQUESTS:
        assert name in NAMES
        assert ik_contract.examples(name), f"no example for {name}"
    for reply in ("info_reply", "fk_reply", "solve_reply", "register_reply", "error_reply"):
        assert reply in NAMES and ik_contract.examples(reply)


@pytest.mark.parametrize("name", NAMES)
def test_schema_is_valid_draft7_and_compiles(name: str) -> None:
    schema = ik_contract.load(name)
    jsonschema.Draft7Validator.check_schema(schema)
    assert schema["$id"] == f"{ik_contract.BASE_URI}{name}.json"
    assert callable(ik_contract.validator(name))


@pytest.mark.parametrize("example", sorted(EXAMPLES))
def test_example_validates_with_both_validators(example: str) -> None:
    name = example.split(".", 1)[0]
    message = EXAMPLES[example]
    ik_contract.validator(name)(message)
    from referencing import Registry, Resource
    from referencing.jsonschema import DRAFT7

    registry: Registry = Registry().with_resources(
        (ik_contract.BASE_URI + f"{n}.json", Resource.from_contents(ik_contract.load(n), DRAFT7))
        for n in NAMES
    )
    jsonschema.Draft7Validator(ik_contract.load(name), registry=registry).validate(message)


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
    with pytest.raises(ik_contract.JsonSchemaValueException) as info:
        ik_contract.validator("solve_request")(message)
    assert ik_contract.error_path(info.value)[: len(where)] == where


def test_unknown_schema_names_the_valid_ones() -> None:
    with pytest.raises(KeyError, match="solve_request"):
        ik_contract.load("nope")


def test_remote_references_are_never_fetched() -> None:
    with pytest.raises(ValueError, match="refusing"):
        ik_contract._resolve("https://example.com/evil.json")


def test_the_code_table_of_the_readme_is_the_contracts() -> None:
    """schemas/README.md shows exactly ``ik_contract.codes.markdown_table()``."""
    from pathlib import Path

    from ik_contract import codes

    readme = (Path(ik_contract.__file__).parent / "README.md").read_text()
    assert codes.markdown_table() in readme
    assert set(codes.MEANINGS) == set(codes.Code)


@given(
    st.from_regex(r"[a-z0-9_-]{1,64}", fullmatch=True),
    st.sampled_from(
        [*keys.QUERIES, *keys.MODEL_QUERIES, *(f"session/{k}" for k in keys.SESSION_QUERIES)]
    ),
)
def test_every_query_key_parses_back_to_its_model_and_endpoint(model: str, endpoint: str) -> None:
    key = keys.svc(model, endpoint)
    assert keys.parse_svc(key) == (model, endpoint)
    assert keys.parse_svc(keys.svc("*", endpoint)) is None  # a listing is not one model's
    assert keys.parse_svc(keys.stream(model, "s1", "ref")) is None
    assert keys.parse_svc("ik/v2/" + key.split("/", 2)[2]) is None
