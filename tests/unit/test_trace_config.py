"""Tracing flags and TraceConfig validation (no rerun involved)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from ik_service.errors import InvalidOptions
from ik_service.trace import DEFAULT_CONNECT_URL, TraceConfig, add_trace_arguments, config_from_args


def parse(*argv: str) -> TraceConfig:
    parser = argparse.ArgumentParser()
    add_trace_arguments(parser)
    return config_from_args(parser.parse_args(list(argv)))


def test_tracing_is_off_by_default() -> None:
    cfg = parse()
    assert not cfg.enabled
    assert cfg.save_dir is None and cfg.connect_url is None and not cfg.serve


def test_each_sink_flag_enables_tracing(tmp_path: Path) -> None:
    assert parse("--rerun-save", str(tmp_path)).save_dir == tmp_path
    assert parse("--rerun-save", str(tmp_path)).enabled
    assert parse("--rerun-connect").connect_url == DEFAULT_CONNECT_URL
    url = "rerun+http://127.0.0.1:9999/proxy"
    assert parse("--rerun-connect", url).connect_url == url
    served = parse("--rerun-serve", "--rerun-grpc-port", "19000", "--rerun-web-port", "19001")
    assert served.enabled and served.serve_grpc_port == 19000 and served.serve_web_port == 19001


def test_per_session_needs_a_save_dir(tmp_path: Path) -> None:
    with pytest.raises(InvalidOptions, match="--rerun-save"):
        parse("--rerun-per-session", "--rerun-connect")
    assert parse("--rerun-per-session", "--rerun-save", str(tmp_path)).per_session


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"connect_url": "http://127.0.0.1:9876"}, "rerun\\+http://"),
        ({"connect_url": "rerun+http://127.0.0.1:9876/other"}, "/proxy"),
        ({"flush_interval_s": 0.0}, "flush_interval_s"),
        ({"flush_interval_s": float("nan")}, "flush_interval_s"),
        ({"buffer_rows": 1}, "buffer_rows"),
        ({"serve": True, "serve_grpc_port": 9000, "serve_web_port": 9000}, "differ"),
        ({"serve_web_port": 70000}, "serve_web_port"),
    ],
)
def test_bad_options_name_what_is_wrong(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InvalidOptions, match=match):
        TraceConfig(**kwargs)  # type: ignore[arg-type]


def test_run_name_defaults_to_a_unique_stamp() -> None:
    assert TraceConfig(run_name="x").resolved_run_name() == "x"
    name = TraceConfig().resolved_run_name()
    assert name.startswith("ik-service-") and str(__import__("os").getpid()) in name
