"""Projected wall time of the paper protocol for a 10 and a 100 km^2 city on N worker cores.

The projection is built from per-task figures measured on this machine at the `paper`
preset's settings (each with the results file it comes from) and from the scheduler
overhead measured with 1,000 replayed tasks (``bench_engine.py``). A stage whose work is
engine tasks (the MVS sweep: one task per view; the geometry stage: one task per tile)
spreads over the workers in rounds; a stage that runs in one process (the whole-scene
texture) does not, and its memory grows with the area, which is stated beside it. A second
table projects the texture stage in tiles (``texture.tiles``), from the whole-scene figures
split over the tiles, times the tiled stage's measured extra cost.

Run:
    python benchmarks/bench_engine.py --counts 16,1000 --seconds 0.5 \\
        --out benchmarks/results/engine_overhead_1000.json
    python benchmarks/project_city.py [--areas 1,10,100] [--workers 2,32,256] \\
        [--out benchmarks/results/city_projection.md]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class StageFigure:
    """One stage's measured cost at the `paper` settings.

    Attributes:
        name: Stage (and part).
        tasks_per_km2: Engine tasks per km^2 (0: the part runs in one process).
        task_core_s: Core-seconds per task (for a one-process part: wall seconds per km^2
            on the 2-core machine).
        peak_gib: Peak resident memory of one task (or of the process per km^2).
        source: The results file and figure it is taken from.
        phases: Sets of tasks that run one after another (each set waits for the last).
    """

    name: str
    tasks_per_km2: float
    task_core_s: float
    peak_gib: float
    source: str
    phases: int = 1


FIGURES = (
    StageFigure("MVS sweep (one task per view)", 32.0, (85 + 6) * 60 / 32, 2.4,
                "mvs.md, 'The paper preset's MVS': 32 views of 2560x1440, 85 min user + 6 min "
                "system CPU; one paper view's sweep peaks at 2.4 GiB"),
    StageFigure("MVS fusion (tiles of the AOI)", 4.0, 9 * 60 / 4, 12.5 / 4,
                "mvs.md: whole-scene fusion of the 32 maps, about 9 min and 12.5 GB in one "
                "process; split evenly over 4 tiles of 0.25 km^2 (tiled fusion gives the "
                "same cloud, tiled_fusion.json; its per-tile cost at this size is not "
                "measured)"),
    StageFigure("geometry (one task per tile)", 4.0, 721.2, 1.4,
                "geometry_paper_km2.md: 4 tiles of 2000 steps, 697.6-753.3 s each, "
                "1.3-1.4 GiB per tile worker"),
    StageFigure("geometry merge + UV atlas", 0.0, 5 + 92, 1.6,
                "geometry_paper_km2.md: merge 5 s, atlas 92 s on 2 processes per km^2"),
    StageFigure("texture (one process)", 0.0, 2583 + 2 * 748 + 976, 17.5,
                "texture.md, 'Target on the paper scene': base 2583 s, 2 refinement rounds "
                "of 748 s, test views and scores 976 s; 16.7-17.5 GB peak"),
)

TILED_TEXTURE_COST = 1.33
"""Core time of the texture stage in tiles over the whole-scene stage's, measured on the
0.19 km^2 city (texture_tiles_scale2.md: 1.33 on 2 threads in the recorded run, 1.12 in
another run of the same code; 1.11 on the 0.05 km^2 demo, texture_tiles.md)."""

TEXTURE_TILES = (
    StageFigure("texture base (one task per tile)", 4.0, TILED_TEXTURE_COST * 2 * 2583 / 4,
                5.0,
                "the base's 2583 s on 2 cores per km^2 as core-s, over 4 tiles of 0.25 km^2, "
                f"times {TILED_TEXTURE_COST:g}: the tiled stage's time over the whole-scene "
                "stage's on 0.19 km^2 (texture_tiles_scale2.md: 152 s against 114 s, 2 "
                "threads); peak per task estimated from its arrays (a 4096^2 window with "
                "gradient and Adam moments, crops of 32 views), not measured"),
    StageFigure("texture refinement (2 rounds of one task per tile)", 4.0,
                TILED_TEXTURE_COST * 2 * 748 / 4, 5.0,
                f"a round's 748 s on 2 cores per km^2 over 4 tiles, times {TILED_TEXTURE_COST:g}, "
                "2 rounds one after the other; the rounds' pseudo-view renders and restorer "
                "calls, which run in the stage process, are counted here as if they spread "
                "too", phases=2),
    StageFigure("texture test views (one process)", 0.0, 976, 2.0,
                "texture.md: test views and scores 976 s per km^2; the stage process holds "
                "the base and refined atlas textures (float32 8192^2 per km^2: 1.6 GB) and "
                "the mesh, estimated from those arrays, not measured"),
)


def rounds(tasks: int, workers: int) -> int:
    """Rounds of equal tasks on ``workers`` cores."""
    return math.ceil(tasks / max(workers, 1))


def project(area_km2: float, workers: int, overhead_s: float,
            figures: tuple[StageFigure, ...] = FIGURES) -> list[dict[str, float | str]]:
    """Per-stage projected wall (hours) and peak memory (GiB) for one area and worker count.

    Args:
        area_km2: City area.
        workers: Worker cores (one single-threaded worker each).
        overhead_s: Scheduler overhead per task (core-seconds), added to every task.
        figures: The stages.

    Returns:
        Rows: stage, tasks, wall_h, peak_gib.
    """
    rows: list[dict[str, float | str]] = []
    for f in figures:
        if f.tasks_per_km2 > 0:
            n = max(1, math.ceil(f.tasks_per_km2 * area_km2))
            wall = f.phases * rounds(n, workers) * (f.task_core_s + overhead_s)
            rows.append({"stage": f.name, "tasks": n, "wall_h": wall / 3600,
                         "peak_gib": f.peak_gib})
        else:
            rows.append({"stage": f.name, "tasks": 0,
                         "wall_h": f.task_core_s * area_km2 / 3600,
                         "peak_gib": f.peak_gib * area_km2})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--areas", default="1,10,100")
    ap.add_argument("--workers", default="2,32,256")
    ap.add_argument("--overhead", type=Path, default=RESULTS / "engine_overhead_1000.json",
                    help="bench_engine.py results with a 1,000-task row")
    ap.add_argument("--out", type=Path, default=RESULTS / "city_projection.md")
    a = ap.parse_args()
    eng = json.loads(a.overhead.read_text())
    big = max(eng["rows"], key=lambda r: r["tiles"])
    # (wall - ideal) on every worker, spread over the tasks: seconds lost per task.
    overhead_s = max(0.0, (big["wall_s"] - big["ideal_s"]) * big["workers"] / big["tiles"])
    areas = [float(x) for x in a.areas.split(",")]
    workers = [int(x) for x in a.workers.split(",")]
    md = ["# The paper protocol projected to 10 and 100 km^2", "",
          f"Command: `python benchmarks/project_city.py {' '.join(sys.argv[1:])}`  ",
          f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  ",
          f"Scheduler overhead: {1000 * overhead_s:.1f} ms per task "
          f"({big['overhead_pct']:.2f} % at {big['tiles']} replayed tasks of "
          f"{big['tile_s']} s on {big['workers']} local workers; {a.overhead.name}: "
          f"`{eng['command']}`, {eng['date']}, {eng['machine']}), added to every task", "",
          "Measured per-task figures (the `paper` preset on the 2-core machine):", "",
          "| stage | tasks per km^2 | core-s per task (one-process part: wall s per km^2 on "
          "the 2 cores) | peak GiB per task (one-process part: per km^2) | source |",
          "|---|---|---|---|---|"]
    tiled = FIGURES[:-1] + TEXTURE_TILES
    for f in FIGURES + TEXTURE_TILES:
        md.append(f"| {f.name} | {f.tasks_per_km2:g}{'' if f.phases == 1 else f' x {f.phases}'}"
                  f" | {f.task_core_s:.0f} | {f.peak_gib:g} | {f.source} |")
    for title, figs in (("the whole-scene texture stage (`texture.tiles = false`)", FIGURES),
                        ("the texture stage in tiles (`texture.tiles = true`)", tiled)):
        md += ["", f"Projected wall time (hours) per stage with {title}; a worker is one core "
               "with one single-threaded task at a time:", "",
               "| area (km^2) | workers | " + " | ".join(f.name for f in figs)
               + " | total (h) | largest process (GiB) |",
               "|---|---|" + "---|" * (len(figs) + 2)]
        for area in areas:
            for w in workers:
                rows = project(area, w, overhead_s, figs)
                total = sum(float(r["wall_h"]) for r in rows)
                peak = max(float(r["peak_gib"]) for r in rows)
                md.append(f"| {area:g} | {w} | "
                          + " | ".join(f"{float(r['wall_h']):.2f}" for r in rows)
                          + f" | **{total:.1f}** | {peak:.1f} |")
    md += ["", "Read with the tables: the whole-scene texture stage runs in one process, so "
           "neither its time nor its memory falls with more workers, and beyond about 1.3 km^2 "
           "it does not fit a 24 GiB machine. In tiles its base and refinement spread over the "
           "workers like the geometry tiles; what stays in one process is the test-view "
           "rendering (and the pseudo-view renders with the restorer, counted with the tiles "
           "here), and the atlas texture the stage assembles, which still grows with the "
           "area (one texture per km^2 at the paper's density: 0.8 GB).", ""]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
