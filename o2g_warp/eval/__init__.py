"""The eval stage: a reconstruction measured against its workspace's ground truth.

Modules: :mod:`.config` (:class:`~o2g_warp.eval.config.EvalConfig`), the three metric
families :mod:`.geometry` (mesh samples against the GT points, and the DSM), :mod:`.depth`
(depth per training view) and :mod:`.images` (held-out test views), :mod:`.figures` and
:mod:`.report` (Markdown and its HTML), and :mod:`.pipeline`
(:func:`~o2g_warp.eval.pipeline.evaluate`, the stage as a library call).
"""
