"""Typed stage configuration: dataclasses, TOML presets and ``--set key=value`` overrides.

Each stage owns one dataclass (named in :mod:`o2g_warp.stages_registry`); a preset file
(``o2g_warp/presets/<name>.toml``) holds one table per stage. Resolution order: dataclass
defaults, then the preset's table, then an optional user TOML file, then command-line
overrides. Unknown presets, keys and ill-typed values raise :class:`ConfigError`.

Every value is checked when a config is resolved, before a stage does any work: numbers
must be finite (no ``nan`` or ``inf``) and integers fit in 64 bits. A config class may
also say what its settings make the stage hold in memory at once (a ``footprint()``
method, see :class:`Footprinted`); a config whose largest term exceeds the machine's
physical memory is refused.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

from o2g_warp import limits
from o2g_warp.errors import ConfigError
from o2g_warp.stages_registry import SECTIONS

PRESET_DIR = Path(__file__).with_name("presets")

T = TypeVar("T")

_INT64_MAX = 2**63 - 1


@runtime_checkable
class Footprinted(Protocol):
    """A config that can estimate the memory its settings need."""

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage must hold at one time, by what holds them.

        Each term alone must fit in memory; terms are not summed (they need not be alive
        at the same time).
        """


def check_footprint(cfg: Any, where: str) -> None:
    """Refuse a config whose estimated memory exceeds the machine's.

    Args:
        cfg: A config dataclass instance; those without ``footprint()`` always pass.
        where: Section name for the message.

    Raises:
        ConfigError: Naming the largest term, its size and the machine's memory.
    """
    if not isinstance(cfg, Footprinted):
        return
    try:
        terms = cfg.footprint()
    except OverflowError:
        raise ConfigError(f"{where}: a size setting is too large to estimate its memory; "
                          "lower it") from None
    if not terms:
        return
    what, need = max(terms.items(), key=lambda kv: kv[1])
    have = limits.machine_memory_bytes()
    if not need <= have:
        raise ConfigError(f"{where}: {what} would need {limits.human_bytes(need)}, more than this "
                          f"machine's {limits.human_bytes(have)} of memory; lower the setting")


def presets() -> list[str]:
    """Names of the shipped presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def section_class(section: str) -> type:
    """The config dataclass of a stage."""
    try:
        mod_name, cls_name = SECTIONS[section].split(":")
    except KeyError:
        raise ConfigError(f"unknown config section {section!r}; known: "
                          f"{', '.join(sorted(SECTIONS))}") from None
    return getattr(importlib.import_module(mod_name), cls_name)  # type: ignore[no-any-return]


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML file; errors name the file and the line."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: malformed TOML ({e})") from e


def load_preset(name: str) -> dict[str, Any]:
    """The raw tables of a preset.

    Raises:
        ConfigError: Unknown preset name.
    """
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(presets())}")
    return load_toml(path)


def parse_value(text: str) -> Any:
    """Parse a command-line value as a TOML literal; bare words stay strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args, strict=True))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, where) for v in value]
        return tuple(seq) if origin is tuple else seq
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_mapping(tp, value, where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > _INT64_MAX:
                raise ConfigError(f"{where}: {value} does not fit in 64 bits")
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise ConfigError(f"{where}: expected a finite number, got {value!r}")
            return number
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def from_mapping(cls: type[T], data: dict[str, Any], where: str) -> T:
    """Build dataclass ``cls`` from a mapping, checking keys and types.

    Args:
        cls: A dataclass type.
        data: Keys to set; missing keys keep their defaults.
        where: Prefix for error messages (section name).

    Returns:
        The instance.

    Raises:
        ConfigError: Unknown key, ill-typed or non-finite value, or settings needing more
            memory than the machine has.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"unknown config key {where}.{key}; known: "
                              f"{', '.join(sorted(fields))}")
        kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        cfg = cls(**kwargs)
    except (TypeError, ValueError, OverflowError) as e:
        raise ConfigError(f"{where}: {e}") from e
    check_footprint(cfg, where)
    return cfg


def apply_override(tables: dict[str, Any], section: str, assignment: str) -> str:
    """Apply one ``key=value`` (or ``section.key=value``) override in place.

    Args:
        tables: Raw tables by section (modified).
        section: Default section for keys without a dot.
        assignment: ``key=value``; dotted keys address nested tables or other sections.

    Returns:
        The section the override went to.
    """
    if "=" not in assignment:
        raise ConfigError(f"override {assignment!r} is not of the form key=value")
    key, text = assignment.split("=", 1)
    parts = key.strip().split(".")
    if parts[0] in SECTIONS and len(parts) > 1:
        section, parts = parts[0], parts[1:]
    node = tables.setdefault(section, {})
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {assignment!r}: {section}.{p} is not a table")
        node = child
    node[parts[-1]] = parse_value(text.strip())
    return section


def _tables(section: str, preset: str, config_file: str | None,
            overrides: typing.Sequence[str]) -> tuple[dict[str, Any], set[str]]:
    """Raw tables after preset, file and overrides, and the sections the user touched."""
    tables = load_preset(preset)
    touched: set[str] = set()
    if config_file:
        for sec, tab in load_toml(config_file).items():
            if sec not in SECTIONS:
                raise ConfigError(f"{config_file}: unknown section [{sec}]")
            if not isinstance(tab, dict):
                raise ConfigError(f"{config_file}: [{sec}] is not a table")
            tables.setdefault(sec, {}).update(tab)
            touched.add(sec)
    for o in overrides:
        touched.add(apply_override(tables, section, o))
    return tables, touched


def resolve(section: str, preset: str = "demo", config_file: str | None = None,
            overrides: typing.Sequence[str] = ()) -> Any:
    """Resolved config of one stage.

    The tables of other stages that the config file or an override sets are checked too,
    so that a mistake there is reported by the first stage that sees it.

    Args:
        section: Stage name (key of :data:`o2g_warp.stages_registry.SECTIONS`).
        preset: Preset name.
        config_file: Optional user TOML file with the same tables as a preset.
        overrides: ``key=value`` strings.

    Returns:
        The stage's config dataclass instance.
    """
    tables, touched = _tables(section, preset, config_file, overrides)
    for other in sorted(touched - {section}):
        from_mapping(section_class(other), tables.get(other, {}), other)
    return from_mapping(section_class(section), tables.get(section, {}), section)


def resolve_all(sections: typing.Sequence[str], preset: str = "demo",
                config_file: str | None = None,
                overrides: typing.Sequence[str] = ()) -> dict[str, Any]:
    """Resolved configs of several stages at once (``o2g run`` checks all before starting).

    Args:
        sections: Stage names; sections the file or overrides set are checked as well.
        preset: Preset name.
        config_file: Optional user TOML file.
        overrides: ``section.key=value`` strings (a key without a section goes to the
            first of ``sections``).

    Returns:
        Config instance by section name, for ``sections`` and every touched section.
    """
    if not sections:
        raise ConfigError("no stage to resolve")
    tables, touched = _tables(sections[0], preset, config_file, overrides)
    return {sec: from_mapping(section_class(sec), tables.get(sec, {}), sec)
            for sec in [*sections, *sorted(touched - set(sections))]}


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config dataclass (for manifests and printing)."""
    return dataclasses.asdict(cfg)


def attribute_docs(cls: type) -> dict[str, str]:
    """The one-line meaning of each key, from the ``Attributes:`` section of the config
    dataclass's docstring (a key's first sentence, its continuation lines joined).

    Args:
        cls: A config dataclass.

    Returns:
        Key -> meaning, for the keys the docstring describes.
    """
    import inspect

    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    try:
        start = lines.index("Attributes:") + 1
    except ValueError:
        return {}
    entries: dict[str, list[str]] = {}
    key_indent: int | None = None
    current: list[str] | None = None
    for line in lines[start:]:
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if key_indent is None:
            key_indent = indent
        if indent < key_indent:
            break
        head, sep, rest = line.strip().partition(":")
        if indent == key_indent and sep and head.isidentifier():
            current = entries.setdefault(head, [])
            current.append(rest.strip())
        elif current is not None:
            current.append(line.strip())
    return {k: _first_sentence(" ".join(v)) for k, v in entries.items()}


def _first_sentence(text: str) -> str:
    """``text`` up to the end of its first sentence (a full stop before a capital or a
    backquote; abbreviations such as "e.g." are not ends).
    """
    for i in range(len(text) - 2):
        if text[i] == "." and text[i + 1] == " " and (text[i + 2].isupper()
                                                     or text[i + 2] == "`"):
            if not text[:i + 1].endswith(("e.g.", "i.e.", "cf.", "vs.")):
                return text[:i + 1]
    return text


def format_config(section: str, cfg: Any) -> str:
    """The resolved config as TOML-like text, for printing at stage start."""
    lines = [f"[{section}]"]
    for k, v in to_dict(cfg).items():
        lines.append(f"{k} = {v!r}")
    return "\n".join(lines)
