"""The data directory of registered models: atomic records, checks on reading, the merge rule."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.wire import main as service_main
from ik_service.wire import store as store_mod
from ik_service.wire.config import Limits, ServiceConfig, default_data_dir, load_toml
from ik_service.wire.records import BuildCaps, Record, Registration, newest
from ik_service.wire.store import Store, StoreError

URDF = "<robot name='t'><link name='a'/></robot>"
CAPS = BuildCaps(2048, 30.0)


def reg(urdf: str = URDF, **kw) -> Registration:
    return Registration.of({"urdf": urdf, "tip": "a", **kw})


def test_the_hash_is_the_documented_one_and_lock_order_does_not_matter() -> None:
    r = reg(lock=["b", "a"], tips=["x", "y"], description="d")
    text = json.dumps(
        {"urdf": URDF, "tip": "a", "tips": ["x", "y"], "lock": ["a", "b"], "description": "d"},
        sort_keys=True, separators=(",", ":"), ensure_ascii=True,
    )  # fmt: skip
    assert r.sha256 == hashlib.sha256(text.encode()).hexdigest()
    assert reg(lock=["a", "b"], tips=["x", "y"], description="d").sha256 == r.sha256
    assert reg(lock=["a", "b"], tips=["y", "x"], description="d").sha256 != r.sha256
    assert reg().sha256 == reg(tips=[], lock=[], description="").sha256
    assert reg(description="other").sha256 != reg().sha256


texts = st.text(min_size=1, max_size=40)


@settings(max_examples=100, deadline=None)
@given(
    urdf=texts,
    tip=texts,
    tips=st.lists(texts, max_size=3),
    lock=st.lists(texts, max_size=3),
    description=st.text(max_size=20),
    stamp=st.integers(0, 2**63),
)
def test_a_record_reads_back_as_written(tmp_path_factory, urdf, tip, tips, lock, description,
                                        stamp) -> None:  # fmt: skip
    r = Registration.of(
        {"urdf": urdf, "tip": tip, "tips": tips, "lock": lock, "description": description}
    )
    rec = Record("m", stamp, r, CAPS)
    s = Store(tmp_path_factory.mktemp("d"))
    s.open()
    s.put(rec)
    s.close()
    again = Store(s.directory)
    assert again.open() == [rec]
    again.close()
    # over the wire, the hash is checked the same way and "checked" is never taken
    wire = msgpack.unpackb(msgpack.packb(rec.to_wire()), raw=False)
    assert Record.from_wire(wire, "m") == Record("m", stamp, r)


def test_records_and_unregistrations_persist_and_the_lock_is_exclusive(tmp_path: Path) -> None:
    s = Store(tmp_path / "data")
    assert s.open() == []
    s.put(Record("arm", 5, reg(), CAPS))
    s.put(Record("old", 7))
    on_disk = json.loads((tmp_path / "data" / "models" / "arm.json").read_text())
    assert on_disk["format"] == 1 and on_disk["state"] == "registered"
    assert on_disk["sha256"] == reg().sha256 and on_disk["checked"]["build_memory_mb"] == 2048
    with pytest.raises(StoreError, match=f"pid {os.getpid()}.*--data-dir"):
        Store(tmp_path / "data").open()
    s.close()
    again = Store(tmp_path / "data")
    assert again.open() == [Record("arm", 5, reg(), CAPS), Record("old", 7)]
    assert not again.get("old").registered  # type: ignore[union-attr]
    again.close()


def test_memory_only_store_writes_nothing(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    s = Store(None)
    assert s.open() == []
    s.put(Record("arm", 1, reg()))
    assert s.get("arm") == Record("arm", 1, reg()) and not list(tmp_path.iterdir())


def test_a_failed_write_leaves_the_previous_record_and_no_temporary_file(
    tmp_path: Path, monkeypatch
) -> None:
    s = Store(tmp_path)
    s.open()
    s.put(Record("arm", 1, reg()))
    before = (tmp_path / "models" / "arm.json").read_bytes()

    def no_space(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store_mod.os, "replace", no_space)
    with pytest.raises(StoreError, match="No space left"):
        s.put(Record("arm", 2, reg(description="new")))
    assert (tmp_path / "models" / "arm.json").read_bytes() == before
    assert [p.name for p in (tmp_path / "models").iterdir()] == ["arm.json"]
    assert s.get("arm") == Record("arm", 1, reg())  # memory unchanged too
    s.close()


def test_bad_files_are_skipped_with_a_log_line(tmp_path: Path, caplog) -> None:
    s = Store(tmp_path, max_bytes=4096)
    s.open()
    s.put(Record("good", 1, reg(), CAPS))
    s.close()
    models = tmp_path / "models"
    good = json.loads((models / "good.json").read_text())
    (models / "trunc.json").write_text(json.dumps({**good, "model": "trunc"})[:40])
    (models / "hash.json").write_text(
        json.dumps({**good, "model": "hash", "registration": {**good["registration"], "tip": "b"}})
    )
    (models / "name.json").write_text(json.dumps(good))
    (models / "fmt.json").write_text(json.dumps({**good, "model": "fmt", "format": 2}))
    (models / "types.json").write_text(
        json.dumps({**good, "model": "types", "registration": {**good["registration"], "lock": 3}})
    )
    (models / "big.json").write_text(json.dumps({**good, "model": "big", "pad": "x" * 5000}))
    (models / "Not An Id.json").write_text(json.dumps(good))
    (models / ".good.1.ab.tmp").write_text("{")
    caplog.set_level(logging.WARNING, "ik_service.wire.store")
    again = Store(tmp_path, max_bytes=4096)
    assert [r.model for r in again.open()] == ["good"]
    reasons = {
        Path(r.path).name: r.reason  # type: ignore[attr-defined]
        for r in caplog.records
        if r.getMessage() == "data dir: record skipped, not loaded"
    }
    assert set(reasons) == {
        "trunc.json", "hash.json", "name.json", "fmt.json", "types.json", "big.json",
        "Not An Id.json",
    }  # fmt: skip
    assert "JSONDecodeError" in reasons["trunc.json"] and "sha256" in reasons["hash.json"]
    assert "format 2" in reasons["fmt.json"] and "lock" in reasons["types.json"]
    assert "over the limit" in reasons["big.json"] and "name" in reasons["Not An Id.json"]
    assert not (models / ".good.1.ab.tmp").exists()
    again.close()


def test_unregistrations_kept_are_bounded(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(store_mod, "MAX_UNREGISTERED", 3)
    s = Store(tmp_path)
    s.open()
    s.put(Record("live", 0, reg()))
    for i in range(6):
        s.put(Record(f"gone{i}", 10 + i))
    assert [r.model for r in s.records()] == ["gone3", "gone4", "gone5", "live"]
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == [
        "gone3.json", "gone4.json", "gone5.json", "live.json",
    ]  # fmt: skip
    s.close()


def test_a_model_being_loaded_when_a_run_died_is_named_at_the_next_start(tmp_path: Path) -> None:
    s = Store(tmp_path)
    s.open()
    s.mark_loading("arm")
    s.close()  # the run dies here
    again = Store(tmp_path)
    again.open()
    assert again.suspect == "arm"
    again.mark_loading(None)
    again.close()
    third = Store(tmp_path)
    third.open()
    assert third.suspect is None
    third.close()


records = st.builds(
    Record,
    model=st.sampled_from(["a", "b"]),
    stamp_ns=st.integers(0, 5),
    registration=st.one_of(st.none(), st.builds(reg, description=st.sampled_from(["x", "y"]))),
)


@settings(max_examples=300, deadline=None)
@given(rs=st.lists(records, max_size=8), data=st.data())
def test_the_newest_record_wins_whatever_the_order(rs, data) -> None:
    shuffled = data.draw(st.permutations(rs))
    won = newest(rs)
    assert won == newest(shuffled)
    for model, r in won.items():
        assert r.stamp_ns == max(x.stamp_ns for x in rs if x.model == model)
    assert set(won) == {r.model for r in rs}


def test_caps_prove_only_builds_under_caps_no_looser() -> None:
    assert BuildCaps(1024, 10.0).within(Limits(build_memory_mb=2048, build_timeout_s=30))
    assert not BuildCaps(4096, 10.0).within(Limits(build_memory_mb=2048))
    assert not BuildCaps(1024, 60.0).within(Limits(build_timeout_s=30))


def test_data_dir_default_toml_and_flags(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert default_data_dir() == str(tmp_path / "state" / "ik-service")
    assert ServiceConfig().data_dir == str(tmp_path / "state" / "ik-service")
    monkeypatch.setenv("XDG_STATE_HOME", "relative/state")  # not absolute: ignored
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_data_dir() == str(tmp_path / ".local" / "state" / "ik-service")
    monkeypatch.delenv("XDG_STATE_HOME")
    assert default_data_dir() == str(tmp_path / ".local" / "state" / "ik-service")
    f = tmp_path / "svc.toml"
    f.write_text('[service]\ndata_dir = "~/models"\n')
    assert load_toml(f).data_dir == str(tmp_path / "models")
    f.write_text('[service]\ndata_dir = ""\n')
    assert load_toml(f).data_dir is None
    parse = service_main.parser().parse_args
    cfg, _ = service_main.build(parse(["--service-config", str(f), "--data-dir", "/srv/ik"]))
    assert cfg.data_dir == "/srv/ik"
    cfg, _ = service_main.build(parse(["--no-data-dir"]))
    assert cfg.data_dir is None
    with pytest.raises(SystemExit):
        parse(["--data-dir", "x", "--no-data-dir"])
    assert not (tmp_path / ".local").exists()  # building a config writes nothing
