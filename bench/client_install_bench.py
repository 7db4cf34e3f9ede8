"""The light client's install: ``pip install ./clients`` into a fresh venv, its time and size.

Prints a table and one JSON line: install time [s] (pip's wheel cache warm after the first run),
the venv's size [MB] with and without pip and setuptools (what any venv holds), the largest
installed packages, and the distributions installed (none of pin, numba, scipy, numpy, rerun-sdk).

    python bench/client_install_bench.py [--extra trace]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = ("pip", "setuptools", "pkg_resources", "_distutils_hack")
"""What every fresh venv holds before anything is installed."""


def size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--extra", choices=("trace",), help="install ./clients[EXTRA]")
    args = p.parse_args()
    target = "./clients" + (f"[{args.extra}]" if args.extra else "")
    with tempfile.TemporaryDirectory(prefix="ik-client-") as tmp:
        env = Path(tmp) / "venv"
        venv.EnvBuilder(with_pip=True).create(env)
        py = env / "bin" / "python"
        t0 = time.perf_counter()
        subprocess.run(
            [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", target],
            cwd=ROOT, check=True, capture_output=True,
        )  # fmt: skip
        install_s = time.perf_counter() - t0
        site = next((env / "lib").glob("python*/site-packages"))
        tops = {d.name: size_mb(d) for d in site.iterdir() if d.is_dir()}
        listed = subprocess.run(
            [str(py), "-m", "pip", "list", "--format", "json", "--disable-pip-version-check"],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        dists = sorted(d["name"] for d in json.loads(listed.stdout))
        total = size_mb(env)
        base = sum(v for k, v in tops.items() if k.split("-")[0] in BASE)
    largest = sorted(tops.items(), key=lambda kv: -kv[1])[:5]
    out = {
        "target": target,
        "install_s": round(install_s, 2),
        "venv_mb": round(total, 1),
        "without_pip_setuptools_mb": round(total - base, 1),
        "largest_mb": {k: round(v, 1) for k, v in largest},
        "distributions": dists,
    }
    print(f"pip install {target} into a fresh venv")
    print(f"  install time        {out['install_s']:8.2f} s")
    print(f"  venv size           {out['venv_mb']:8.1f} MB")
    print(f"  without pip, setup  {out['without_pip_setuptools_mb']:8.1f} MB")
    for name, mb in largest:
        print(f"    {name:28s} {mb:6.1f} MB")
    print(f"  distributions: {', '.join(dists)}")
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
