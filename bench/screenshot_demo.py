"""Screenshot of a trace in Rerun's web viewer: headless Chromium (software WebGL), then a PNG.

Run by ``bench/screenshot_demo.sh`` with a separate tool venv that has ``playwright`` (the Python
package only: it drives the system's Chromium, no browser download) and ``pillow``. The page is
the web viewer served by ``rerun --web-viewer``; the data streams in over gRPC, so the script waits
in real time (``--wait`` seconds) instead of the browser's virtual time, then hides the blueprint
and time panels (their toggles in the top bar), saves the screenshot, and quantizes it to a
palette PNG.
"""

from __future__ import annotations

import argparse
import io
import time

from PIL import Image
from playwright.sync_api import sync_playwright

CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]
TOP_BAR_Y = 17
PANEL_TOGGLE_LEFT = 81
PANEL_TOGGLE_BOTTOM = 52


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url", help="web viewer URL printed by `rerun --web-viewer`")
    p.add_argument("out", help="PNG to write")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--wait", type=float, default=30.0, help="seconds to let the data load [s]")
    p.add_argument("--colors", type=int, default=256, help="palette size of the output PNG")
    args = p.parse_args()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=args.chromium, headless=True, args=CHROMIUM_ARGS
        )
        page = browser.new_page(viewport={"width": args.width, "height": args.height})
        page.goto(args.url)
        time.sleep(args.wait)
        # The panel toggles at the right of the top bar, in CSS pixels from the right edge.
        page.mouse.click(args.width - PANEL_TOGGLE_LEFT, TOP_BAR_Y)  # blueprint panel off
        page.mouse.click(args.width - PANEL_TOGGLE_BOTTOM, TOP_BAR_Y)  # time panel off
        time.sleep(3.0)
        png = page.screenshot()
        browser.close()
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.quantize(colors=args.colors, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
