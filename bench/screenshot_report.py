"""Screenshot a `gwdata validate` report.html at 1400 px wide with headless Chromium (Debian's package
`chromium`), to look at what a person sees (not a test).

Usage: python bench/screenshot_report.py REPORT.html OUT.png [--height 9000]
The page is loaded from disk with networking off; the PNG is cropped to the page's content height.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
from pathlib import Path

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=9000)
    args = ap.parse_args()
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("no chromium: apt-get install -y chromium")
    out = Path(args.out).resolve()
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--window-size={args.width},{args.height}",
                        f"--screenshot={out}", Path(args.report).resolve().as_uri()], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
    import cv2
    import numpy as np
    img = cv2.imread(str(out))
    rows = np.flatnonzero((img < 250).any(axis=(1, 2)))  # the page's white tail is cut off
    if rows.size:
        cv2.imwrite(str(out), img[: min(img.shape[0], rows[-1] + 20)])
    print(out)


if __name__ == "__main__":
    main()
