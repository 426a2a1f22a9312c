from dataclasses import dataclass, field

import pytest

from o2g_warp import config
from o2g_warp.errors import ConfigError


@dataclass
class _Demo:
    steps: int = 10
    lr: float = 0.01
    name: str = "a"
    flag: bool = False
    size: tuple[int, int] = (4, 4)
    opt: float | None = None
    tags: list[str] = field(default_factory=list)


@pytest.fixture
def demo_section(monkeypatch, tmp_path):
    monkeypatch.setitem(config.SECTIONS, "demo_section", f"{__name__}:_Demo")
    (tmp_path / "p.toml").write_text("[demo_section]\nsteps = 5\n")
    monkeypatch.setattr(config, "PRESET_DIR", tmp_path)
    return tmp_path


def test_resolve_and_override(demo_section) -> None:
    cfg = config.resolve("demo_section", "p", None,
                         ["lr=0.5", "size=[8, 9]", "name=b", "flag=true", "opt=1"])
    assert cfg == _Demo(steps=5, lr=0.5, name="b", flag=True, size=(8, 9), opt=1.0)


@pytest.mark.parametrize("override, match", [
    ("bogus=1", "unknown config key demo_section.bogus"),
    ("steps=1.5", "expected an integer"),
    ("flag=3", "true or false"),
    ("size=[1]", "expected 2 values"),
    ("noequals", "key=value"),
])
def test_bad_overrides(demo_section, override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        config.resolve("demo_section", "p", None, [override])


def test_unknown_preset_and_file(demo_section, tmp_path) -> None:
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        config.resolve("demo_section", "nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[demo_section\n")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        config.resolve("demo_section", "p", str(bad))
    other = tmp_path / "other.toml"
    other.write_text("[nosuch]\na = 1\n")
    with pytest.raises(ConfigError, match="unknown section"):
        config.resolve("demo_section", "p", str(other))


def test_shipped_presets_resolve_every_section() -> None:
    assert {"test", "demo", "paper"} <= set(config.presets())
    for preset in ("test", "demo", "paper"):
        tables = config.load_preset(preset)
        for section in tables:
            assert section in config.SECTIONS, f"{preset}.toml has unknown [{section}]"
            config.resolve(section, preset)
