"""``o2g texture`` with an oracle in place of the restorer: the ceiling of the refinement.

Each pseudo drone view's "restored" image is the ground-truth render of its pose (black
where the mesh is not seen, as in the restorer's pipeline pairs), so the refinement follows
perfect targets. What the test views gain then is the most any restorer could give this
geometry, atlas and schedule; the rest of the error is the mesh's and the atlas's. Only for
synthetic workspaces (the truth is rebuilt from the synth stage's settings).

    python benchmarks/oracle_texture.py texture -w WS --preset demo --force [--set K=V ...]

``bench_refine.py --model oracle`` runs it in place of ``o2g texture``. The texture manifest
still names the shipped restorer (the stage loads it and the oracle replaces it inside the
refinement only).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from o2g_warp import cli
from o2g_warp.texture import paint
from o2g_warp.texture import pipeline as texture_pipeline


class OracleRestorer:
    """``restore`` that hands back the truth of the views it is given, in the order
    :func:`o2g_warp.texture.refine.refine` restores them (every round walks the pseudo
    views in the same order).

    Args:
        truths: (H, W, 3) float32 ground-truth renders, one per pseudo view, in order.
    """

    def __init__(self, truths: Sequence[np.ndarray]) -> None:
        self.truths = list(truths)
        self.cursor = 0

    def restore(self, images: np.ndarray) -> np.ndarray:
        """The truths of the next ``len(images)`` views, (N, H, W, 3) float32."""
        out = []
        for img in images:
            t = self.truths[self.cursor % len(self.truths)]
            if t.shape != img.shape:
                raise ValueError(f"oracle view {self.cursor}: truth {t.shape} against render "
                                 f"{img.shape}: the views are not restored in order")
            out.append(t)
            self.cursor += 1
        return np.stack(out).astype(np.float32)


def _oracle_refine(ws_root: str, real_refine: Any) -> Any:
    """``refine`` with the restorer argument replaced by the oracle of ``ws_root``."""
    from o2g_warp.restorer.pipeline_pairs import truth_renderer
    from o2g_warp.workspace import Workspace

    def refine(texture: np.ndarray, sat: Sequence[paint.PaintView],
               pseudo: Sequence[paint.PaintView], restorer: Any, cfg: Any,
               *args: Any, **kwargs: Any) -> Any:
        truth, spp = truth_renderer(Workspace(ws_root))
        truths = []
        for v in pseudo:
            rgb = truth.render(v.camera, threads=cfg.threads, spp=spp).rgb
            truths.append(np.where(v.mask[..., None], rgb, 0.0).astype(np.float32))
        return real_refine(texture, sat, pseudo, OracleRestorer(truths), cfg, *args, **kwargs)

    return refine


def main(argv: Sequence[str]) -> int:
    """Run ``o2g`` with the oracle patched into the texture stage's refinement."""
    args = list(argv)
    flag = next((f for f in ("-w", "--workspace") if f in args), None)
    if not args or args[0] != "texture" or flag is None:
        raise SystemExit("usage: oracle_texture.py texture -w WS [o2g texture options]")
    ws_root = args[args.index(flag) + 1]
    texture_pipeline.refine = _oracle_refine(ws_root, texture_pipeline.refine)  # type: ignore[assignment]
    return cli.main(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
