"""The default configuration and the scenes are package data (`dronehold/data/`),
and etc/ — the copy operators start from — is the same files: `dronehold/data/`
holds symlinks into etc/, so there is one copy to edit. These checks keep it
that way (a real file in data/ would be a second copy that drifts) and keep the
wheel's package-data globs covering everything data/ holds."""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

from dronehold import config

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "dronehold" / "data"


def test_package_data_is_etc_itself():
    assert config.DEFAULT_CONFIG == DATA / "dronehold.toml" and config.SCENES_DIR == DATA / "scenes"
    for link, target in ((DATA / "dronehold.toml", REPO / "etc" / "dronehold.toml"),
                         (DATA / "scenes", REPO / "etc" / "scenes")):
        assert link.is_symlink(), f"{link} must be a symlink into etc/, not a second copy"
        assert link.resolve() == target.resolve()
    assert {p.name for p in config.SCENES_DIR.glob("*.toml")} >= {"room.toml", "facade.toml", "corridor.toml"}


def test_wheel_globs_cover_every_data_file():
    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["dronehold"]
    files = [p.relative_to(DATA.parent).as_posix() for p in DATA.rglob("*") if p.is_file()]
    assert files
    missed = [f for f in files if not any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)]
    assert not missed, f"not in [tool.setuptools.package-data]: {missed}"


def test_scene_by_name_or_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert config.scene_path("facade") == config.SCENES_DIR / "facade.toml"
    assert config.scene_path("facade.toml") == config.SCENES_DIR / "facade.toml"
    own = tmp_path / "facade.toml"            # a file of the operator's own wins over the shipped name
    own.write_text("[scene]\n")
    assert config.scene_path("facade.toml") == Path("facade.toml")
    assert config.scene_path("nope") == Path("nope")            # left for the loader to report
    assert config.scene_path("sub/room.toml") == Path("sub/room.toml")
