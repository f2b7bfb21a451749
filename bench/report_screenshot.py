"""Screenshot a run's HTML report in headless Chromium (Debian's package), whole page.

    .venv/bin/python bench/report_screenshot.py [--store data] [--run latest] [--out FILE.png]

Prints the screenshot's path and the sections the rendered DOM holds.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import tempfile
from pathlib import Path

from lt3d.pipeline.registry import Registry

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=Path("data"))
    ap.add_argument("--run", default="latest")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--height", type=int, default=14000)
    args = ap.parse_args()
    info = Registry(args.store).run(args.run)
    html = Path(info["report_path"])
    out = args.out or html.with_name("screenshot.png")
    with tempfile.TemporaryDirectory() as user:
        subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={user}",
                        f"--window-size=1400,{args.height}", f"--screenshot={out.resolve()}",
                        html.resolve().as_uri()], check=True, capture_output=True, timeout=120)
        dom = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={user}",
                              "--virtual-time-budget=5000", "--dump-dom", html.resolve().as_uri()],
                             check=True, capture_output=True, text=True, timeout=120).stdout
    sections = re.findall(r'<section id="([^"]+)"', dom)
    ok = re.search(r'data-images-ok="(\w+)"', dom)
    print(f"run {info['run_id']}: report {html}")
    print(f"screenshot {out} ({out.stat().st_size // 1024} KB)")
    print(f"sections rendered: {', '.join(sections)}; images decoded: {ok.group(1) if ok else '?'}")


if __name__ == "__main__":
    main()
