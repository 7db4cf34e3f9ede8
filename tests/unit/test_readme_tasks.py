"""The README's task-solve snippet runs as written."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_readme_task_solve_snippet_runs(capsys):
    text = (ROOT / "README.md").read_text()
    section = text.split("### Several tips, a posture, per-axis tolerances", 1)[1]
    code = section.split("```python", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert "solved" in capsys.readouterr().out.lower()
    assert scope["result"].success
