"""ARCHITECTURE.md stays true: every module, file and name it cites exists in the tree."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "ARCHITECTURE.md"
BASES = [ROOT, ROOT / "service" / "ik_service", ROOT / "service", ROOT / "clients"]
SOURCES = [*ROOT.glob("service/**/*.py"), *ROOT.glob("clients/**/*.py"), *ROOT.glob("schemas/*.py")]


def _cited() -> list[str]:
    return re.findall(r"`([^`\n]+)`", DOC.read_text())


def _exists(path: str) -> bool:
    path = path.rstrip("/")
    for base in BASES:
        p = base / path
        if p.exists() or p.with_suffix(".py").exists():
            return True
    return False


def _defined(name: str) -> bool:
    if any(p.stem == name for p in SOURCES):  # a module (``ik_contract.codes``)
        return True
    pattern = re.compile(
        rf"^\s*(def|class)\s+{re.escape(name)}\b|^\s*{re.escape(name)}\s*[:=]", re.M
    )
    return any(pattern.search(p.read_text()) for p in SOURCES)


def test_every_cited_file_exists() -> None:
    paths = [c for c in _cited() if re.fullmatch(r"[\w-]+(/[\w*-]+)+(\.py|\.md|\.json)?/?", c)]
    assert len(paths) > 20
    missing = [p for p in paths if "*" not in p and not _exists(p)]
    assert not missing, f"ARCHITECTURE.md cites files that are not in the tree: {missing}"


def test_every_cited_name_is_defined() -> None:
    """``Class.method``, ``module.function`` and ``path/module.name`` citations resolve."""
    names = []
    for c in _cited():
        c = c.split("(")[0]
        if c.startswith(("gc.", "sys.")):  # the standard library's
            continue
        m = re.fullmatch(r"(?:[\w]+/)*[\w]+(?:\.py)?\.([A-Za-z_]\w*)", c)
        if m and not c.endswith((".py", ".md", ".json")):
            names.append(m.group(1))
    assert len(names) > 20
    missing = sorted({n for n in names if not _defined(n)})
    assert not missing, f"ARCHITECTURE.md cites names that no module defines: {missing}"
