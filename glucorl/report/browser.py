"""The report checked in a headless Chromium (every figure decodes)."""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

# ---------------------------------------------------------------------- browser check
BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")
_COUNT_IMAGES = (
    "<script>window.addEventListener('load',function(){var im=document.images,ok=0;"
    "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
    "document.title='figures '+ok+'/'+im.length;});</script>"
)


def browser() -> str | None:
    """A headless Chromium on this machine's PATH, or None."""
    return next((b for b in map(shutil.which, BROWSERS) if b), None)


def check_in_browser(
    report_html: Path, screenshot: Path | None = None, exe: str | None = None
) -> tuple[int, int]:
    """Open ``report_html`` in headless Chromium: (figures decoded, figures in the page);
    with ``screenshot``, also a PNG of the page's top 1280 × 2400 pixels."""
    exe = exe or browser()
    if exe is None:
        raise FileNotFoundError("no headless Chromium (apt-get install chromium-headless-shell)")
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000"]
    with tempfile.TemporaryDirectory() as d:
        probe = Path(d) / "probe.html"
        probe.write_text(report_html.read_text().replace("</body>", _COUNT_IMAGES + "</body>"))
        dom = subprocess.run(
            flags + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120
        ).stdout
    m = re.search(r"<title>figures (\d+)/(\d+)</title>", dom)
    if m is None:
        raise RuntimeError(f"{report_html} did not load in {exe}")
    if screenshot is not None:
        subprocess.run(
            flags + [f"--screenshot={screenshot}", "--window-size=1280,2400", report_html.resolve().as_uri()],
            capture_output=True,
            timeout=120,
            check=True,
        )
    return int(m.group(1)), int(m.group(2))
