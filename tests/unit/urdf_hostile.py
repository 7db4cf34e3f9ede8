"""Hostile URDFs (generated): huge, deep, wide, cyclic, degenerate."""

from __future__ import annotations

LIMIT = '<limit lower="-1" upper="1" effort="1" velocity="1"/>'


def _doc(links: list[str], joints: list[str]) -> str:
    body = "".join(f'<link name="{n}"/>' for n in links) + "".join(joints)
    return f'<?xml version="1.0"?><robot name="hostile">{body}</robot>'


def joint(name, kind, parent, child, xyz="0 0 0.1", axis="0 0 1", rpy="0 0 0", limit=LIMIT):
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{limit}</joint>'
    )


def chain(n: int, kind: str = "revolute") -> str:
    """``base -> l0 -> ... -> l{n-1}``: n joints in one line."""
    links = ["base", *(f"l{i}" for i in range(n))]
    parents = ["base", *(f"l{i}" for i in range(n - 1))]
    return _doc(links, [joint(f"j{i}", kind, parents[i], f"l{i}") for i in range(n)])


def star(n: int, kind: str = "revolute") -> str:
    """n joints, each from the base to its own link."""
    links = ["base", *(f"l{i}" for i in range(n))]
    return _doc(links, [joint(f"j{i}", kind, "base", f"l{i}") for i in range(n)])


def cycle() -> str:
    return _doc(
        ["a", "b", "c"],
        [joint("j1", "revolute", "a", "b"), joint("j2", "revolute", "b", "c"),
         joint("j3", "revolute", "c", "a")],
    )  # fmt: skip


def two_roots() -> str:
    return _doc(["a", "b", "c"], [joint("j1", "revolute", "a", "b")])


def arm(**override: str) -> str:
    """A 2-joint arm whose second joint takes the overrides (xyz, axis, rpy, limit)."""
    return _doc(
        ["base", "l1", "tool"],
        [joint("j1", "revolute", "base", "l1"), joint("j2", "revolute", "l1", "tool", **override)],
    )
