"""Every ``o2g`` command, named once: stages, their config sections, order and dependencies.

The CLI's subcommands (:mod:`o2g_warp.cli`), the config sections (:mod:`o2g_warp.config`),
the workspace's stage folders (:mod:`o2g_warp.workspace`), the upstream checks of a stage
run (:mod:`o2g_warp.stage_common`) and the chains of ``o2g run`` (:mod:`o2g_warp.stages.run`)
are all read from :data:`COMMANDS`. This module imports nothing of the library, so that
every other module can read it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    """One ``o2g`` subcommand.

    Attributes:
        name: The subcommand, and for a workspace stage its folder ``WS/<name>/``.
        module: Its script, ``o2g_warp.stages.<module>`` (``add_arguments`` and ``main``).
        help: One line for ``o2g --help``.
        config: ``"module:Class"`` of its config dataclass (the ``[name]`` table of the
            presets), or empty for a command without settings of its own.
        stage: Whether it is a stage of a scene workspace (has a folder, a manifest, a lock
            and a place in the pipeline order).
        upstream: Stages whose outputs it reads; a run of it is refused while one of them
            has not finished.
        source: Whether it creates the workspace (the first stage of a chain of
            ``o2g run``); it may start in a folder that does not exist yet.
    """

    name: str
    module: str
    help: str
    config: str = ""
    stage: bool = False
    upstream: tuple[str, ...] = ()
    source: bool = False


COMMANDS: tuple[Command, ...] = (
    Command("import", "import_scene",
            "bring a COLMAP model or a Skyfall-GS scene into a workspace"),
    Command("synth", "synth",
            "render a procedural city into a workspace (images, cameras, GT)",
            "o2g_warp.synth.config:SynthConfig", stage=True, source=True),
    Command("cameras", "cameras",
            "RPC/pinhole cameras -> local frame, fitted pinholes, COLMAP model",
            "o2g_warp.sat.config:CamerasConfig", stage=True, source=True),
    Command("mvs", "mvs", "multi-view stereo: per-view depth maps and a fused point cloud",
            "o2g_warp.mvs.config:MVSConfig", stage=True, upstream=("synth", "cameras")),
    Command("geometry", "geometry",
            "Z-Monotonic SDF per tile with FlexiCubes -> watertight mesh, UVs",
            "o2g_warp.geometry.config:GeometryConfig", stage=True, upstream=("mvs",)),
    Command("texture", "texture",
            "texture by differentiable rendering, refined with the restorer",
            "o2g_warp.texture.config:TextureConfig", stage=True, upstream=("geometry",)),
    Command("export", "export", "USD stage (usdc/usda/usdz) and glTF/GLB",
            "o2g_warp.export_config:ExportConfig", stage=True,
            upstream=("geometry", "texture")),
    Command("eval", "eval", "metrics against ground truth and a report with pictures",
            "o2g_warp.eval.config:EvalConfig", stage=True,
            upstream=("mvs", "geometry", "texture")),
    Command("train-restorer", "train_restorer",
            "train the single-step restorer, export to ONNX",
            "o2g_warp.restorer.config:RestorerConfig"),
    Command("train-dsmnet", "train_dsmnet",
            "train the height refiner of the MVS DSM, export to ONNX",
            "o2g_warp.dsmnet.config:DSMNetConfig"),
    Command("run", "run", "all stages in order on one workspace"),
    Command("config", "config", "list a stage's config keys with value, default and meaning"),
)
"""Every subcommand, in the order ``o2g --help`` lists them; the stages in pipeline order."""

BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}
""":data:`COMMANDS` by name."""

STAGES: tuple[str, ...] = tuple(c.name for c in COMMANDS if c.stage)
"""Stages of a scene workspace in pipeline order."""

SECTIONS: dict[str, str] = {c.name: c.config for c in COMMANDS if c.config}
"""Config section (command name) -> ``module:Class`` of its dataclass (imported lazily)."""

UPSTREAM: dict[str, tuple[str, ...]] = {c.name: c.upstream for c in COMMANDS if c.upstream}
"""Stage -> the stages whose outputs it reads."""

SOURCES: tuple[str, ...] = tuple(c.name for c in COMMANDS if c.source)
"""Stages that create a workspace (and may start where no folder exists yet)."""


def chain(source: str) -> tuple[str, ...]:
    """The stages ``o2g run`` runs after creating the workspace with ``source``.

    Args:
        source: One of :data:`SOURCES` (``synth`` or ``cameras``).

    Returns:
        ``source`` and every later stage that creates no workspace, in pipeline order.

    Raises:
        ValueError: ``source`` creates no workspace.
    """
    if source not in SOURCES:
        raise ValueError(f"{source!r} creates no workspace; sources: {', '.join(SOURCES)}")
    return (source, *(s for s in STAGES if s not in SOURCES))
