"""A zenoh router run with zenoh's Python package (no router binary needed).

::

    python -m ik_client.router --listen tcp/0.0.0.0:7447

Services (``ik-service --mode peer --connect tcp/ROUTER:7447 --listen tcp/127.0.0.1:0``) and clients
(``ik --mode client --connect tcp/ROUTER:7447 ...``) then meet through it. It takes the same zenoh
flags as every other tool here and runs until SIGINT or SIGTERM. zenoh's own log is off unless
``RUST_LOG`` sets it (to stdout): ``RUST_LOG=warn`` shows refused TLS handshakes with their cause,
``RUST_LOG=warn,zenoh::net::routing::interceptor=trace`` also every message an access control list
denies (``docker/secure/router.json5`` is such a configuration).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

import zenoh
from ik_contract.zconfig import DEFAULT_ENDPOINT, add_zenoh_arguments, options_from_args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the router until a signal."""
    p = argparse.ArgumentParser(
        prog="python -m ik_client.router", description=__doc__.splitlines()[0]
    )
    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    opts = options_from_args(args, default_mode="router", default_listen=[DEFAULT_ENDPOINT])
    opts.mode = opts.mode or "router"
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    zenoh.try_init_log_from_env()
    conf = opts.to_config()
    listen = json.loads(conf.get_json("listen/endpoints"))
    with zenoh.open(conf) as session:
        print(f"zenoh router {session.zid()} listening on {listen}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
