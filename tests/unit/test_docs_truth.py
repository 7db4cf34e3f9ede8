"""The documents say what the code does: session states and counters, the close reply, flags.

``schemas/README.md``'s session-state and counter tables are parsed and compared with the
session's :class:`~ik_service.diffik.records.State` enum, the status message the service builds
and ``schemas/status.json``; the README's ``ik-service`` flags parse; no document or help text
names an internal tracker entry.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

from ik_service.diffik.records import Counters, State, StatusReport
from ik_service.wire import main as service_main

ROOT = Path(__file__).resolve().parents[2]
SCHEMAS = ROOT / "schemas"


def table(text: str, header: str) -> list[list[str]]:
    """The rows (cells, stripped) of every markdown table whose header row starts ``| header |``."""
    lines = text.splitlines()
    rows = []
    for start in (i for i, line in enumerate(lines) if line.startswith(f"| {header} |")):
        for line in lines[start + 2 :]:
            if not line.startswith("|"):
                break
            rows.append([c.strip() for c in line.strip("|").split("|")])
    assert rows, f"no table with the header {header!r}"
    return rows


def names(cell: str) -> set[str]:
    """The backticked names of a table cell."""
    return set(re.findall(r"`([a-z_]+)`", cell))


def status_schema() -> dict:
    return json.loads((SCHEMAS / "status.json").read_text())


def test_session_states_of_the_contract_are_the_service_states() -> None:
    doc = (SCHEMAS / "README.md").read_text()
    documented = {names(row[0]).pop() for row in table(doc, "state")}
    assert documented == {s.value for s in State}
    assert set(status_schema()["properties"]["state"]["enum"]) == documented
    opened = json.loads((SCHEMAS / "session_open_reply.json").read_text())
    assert set(opened["properties"]["state"]["enum"]) == {"idle", "waiting_for_state"}


def test_status_counters_and_fields_of_the_contract_are_what_the_service_sends() -> None:
    doc = (SCHEMAS / "README.md").read_text()
    counters = {names(row[0]).pop() for row in table(doc, "counter")}
    props = status_schema()["properties"]
    counted = {k for k, v in props.items() if v.get("type") == "integer" and "minimum" in v}
    not_counters = {"last_lateness_ns", "max_lateness_ns", "last_error"}
    assert counters == counted == {f.name for f in dataclasses.fields(Counters)} - not_counters
    status_row = next(r for r in table(doc, "message") if r[0].startswith("status"))
    listed = names(status_row[1]) - {s.value for s in State}
    assert listed == set(StatusReport._fields) == set(props) - {"v"}


def test_close_reply_says_closing_everywhere() -> None:
    doc = (SCHEMAS / "README.md").read_text()
    row = next(r for r in table(doc, "message") if r[0].startswith("session close"))
    assert "`closing`" in row[1] and "`closed`" in row[1]  # closing now, closed in the last status
    reply = json.loads((SCHEMAS / "session_close_reply.json").read_text())
    assert reply["properties"]["state"]["enum"] == ["closing"]
    source = (ROOT / "service" / "ik_service" / "wire" / "sessions.py").read_text()
    assert '"state": "closing"' in source


def test_readme_service_flags_parse() -> None:
    readme = (ROOT / "README.md").read_text()
    flags = set(re.findall(r"`ik-service (--[a-z-]+(?: [0-9]+)?)`", readme))
    assert "--realtime 0" in flags
    p = service_main.parser()
    for flag in flags:
        p.parse_args(flag.split())


TRACKER = re.compile(r"\b(issue|ticket)s? ?#?\d+|#\d{2,}\b", re.IGNORECASE)


def test_no_internal_tracker_references_in_documents_or_help_texts() -> None:
    from ik_client import cli

    docs = ["README.md", "ARCHITECTURE.md", "SECURITY.md", "schemas/README.md"]
    texts = {name: (ROOT / name).read_text() for name in docs if (ROOT / name).exists()}
    texts["ik-service --help"] = service_main.parser().format_help()
    ik = cli.parser()
    texts["ik --help"] = ik.format_help()
    for action in ik._subparsers._group_actions if ik._subparsers else []:
        for name, sub in getattr(action, "choices", {}).items():
            texts[f"ik {name} --help"] = sub.format_help()
    for name, text in texts.items():
        found = TRACKER.findall(text)
        assert not found, f"{name} names a tracker entry: {found}"
