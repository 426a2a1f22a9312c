"""Screenshot of a workspace's 3D Tiles export in a browser (three.js + 3d-tiles-renderer,
headless Chromium), the picture of the README's export section.

Run (after `o2g run --out ws-demo --preset demo` and the tools of `.ci/run`):
    python benchmarks/tiles3d_screenshot.py --out ws-demo \\
        --png benchmarks/results/tiles3d_demo.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from tools_util import chromium, screenshot_tileset, web_modules_missing

from o2g_warp.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="workspace with export/3dtiles")
    ap.add_argument("--png", required=True, type=Path)
    a = ap.parse_args()
    tiles = Workspace(a.out).export_dir / "3dtiles"
    if not (tiles / "tileset.json").is_file():
        sys.exit(f"{tiles}: no tileset.json (run o2g export with the 3dtiles format)")
    why = web_modules_missing() or (None if chromium() else "chromium is not installed")
    if why:
        sys.exit(why)
    title = screenshot_tileset(tiles, a.png, size=(960, 640))
    print(f"{a.png}: {title}")


if __name__ == "__main__":
    main()
