"""``ik batch`` files: every input format reads the same targets; results round-trip; resume."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_client.batch_cli import Writer, count_targets, done_lines, position_only, read_targets
from ik_client.types import SolveResult

finite = st.floats(-2.0, 2.0, allow_nan=False)
rows = st.lists(st.lists(finite, min_size=7, max_size=7), min_size=1, max_size=20)


def write_all(tmp: Path, data: list[list[float]]) -> list[Path]:
    np.save(tmp / "t.npy", np.asarray(data))
    with (tmp / "t.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z", "qx", "qy", "qz", "qw"])
        w.writerows(data)
    (tmp / "t.jsonl").write_text("".join(json.dumps(r) + "\n" for r in data))
    return [tmp / "t.npy", tmp / "t.csv", tmp / "t.jsonl"]


@settings(max_examples=25, deadline=None)
@given(rows)
def test_every_format_reads_the_same_targets(tmp_path_factory: pytest.TempPathFactory,
                                             data: list[list[float]]) -> None:  # fmt: skip
    tmp = tmp_path_factory.mktemp("t")
    for path in write_all(tmp, data):
        got = list(read_targets(path))
        assert count_targets(path) == len(data) and not position_only(path)
        np.testing.assert_allclose([g["position"] + g["orientation"] for g in got], data)


def test_positions_only_and_bad_widths(tmp_path: Path) -> None:
    (tmp_path / "p.csv").write_text("0.4,0.1,0.5\n0.3,0.0,0.6\n")
    assert position_only(tmp_path / "p.csv")
    assert next(read_targets(tmp_path / "p.csv"))["orientation"] == [0.0, 0.0, 0.0, 1.0]
    (tmp_path / "bad.jsonl").write_text("[1, 2]\n")
    with pytest.raises(ValueError, match="7 numbers"):
        list(read_targets(tmp_path / "bad.jsonl"))


def test_results_are_written_in_each_format_and_resume_cuts_a_torn_line(tmp_path: Path) -> None:
    ok = SolveResult(1, "SUCCESS", "", "solved", ("a", "b"), (0.1, 0.2), 1e-6, 2e-6)
    for suffix in (".jsonl", ".csv", ".npy"):
        out = tmp_path / f"r{suffix}"
        w = Writer(out, 3, 2)
        for i in range(3):
            w.write(i, ok)
        w.close()
        if suffix == ".npy":
            assert np.load(out)[2].tolist() == pytest.approx([1, 1, 1e-6, 2e-6, 0.1, 0.2])
        else:
            assert done_lines(out) == 3
    out = tmp_path / "r.jsonl"
    out.write_text(out.read_text() + '{"index": 3, "succ')
    assert done_lines(out) == 3 and out.read_text().endswith("}\n")


def test_the_ik_command_and_ik_batch_need_no_numpy_for_csv_and_jsonl(tmp_path: Path) -> None:
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['numpy'] = None\n"
        "import ik_client.cli\n"
        "from pathlib import Path\n"
        "from ik_client.batch_cli import read_targets\n"
        f"print(len(list(read_targets(Path({str(tmp_path / 't.csv')!r})))))\n"
    )
    (tmp_path / "t.csv").write_text("0.4,0.1,0.5,0,0,0,1\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "1"
