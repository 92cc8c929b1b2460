"""Open a paper job's report.html in headless Chromium: every figure must decode in the
browser from the file alone (self-contained, offline); writes a screenshot of the page's top.

    .venv/bin/python bench/report_browser.py runs/paper-laptop [--screenshot shot.png]

Needs a headless Chromium (``apt-get install chromium-headless-shell`` on Debian).
Last line: figures_ok=… figures=… files=…
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl import report


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("job", type=Path, help="a launch.py paper output folder")
    ap.add_argument("--screenshot", type=Path, default=None, help="default: JOB/report/screenshot.png")
    args = ap.parse_args()
    html = args.job / "report" / "report.html"
    if not html.exists():
        print(f"error: {html} is missing", file=sys.stderr)
        return 2
    shot = args.screenshot or args.job / "report" / "screenshot.png"
    ok, total = report.check_in_browser(html, shot)
    files = len(list((args.job / "report" / "figures").glob("*.png")))
    print(f"{report.browser()}: {ok} of {total} figures decoded; {files} figure files; screenshot {shot}")
    print(f"figures_ok={ok} figures={total} files={files}")
    return 0 if ok == total == files else 1


if __name__ == "__main__":
    sys.exit(main())
