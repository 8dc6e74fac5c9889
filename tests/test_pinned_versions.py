"""The code that copies or mirrors nerfstudio's and gsplat's methods names the versions it copied, and those are
the versions pyproject.toml pins and this environment has installed: bumping a pin without revisiting that code
fails here."""

import re
from importlib.metadata import version
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
SOURCE_FOLDERS = ("o3drf_nerfstudio", "o3drf_splat", "eval")


def _pins() -> dict[str, str]:
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return dict(re.fullmatch(r"([A-Za-z0-9_.-]+)==([0-9.]+)", d).groups() for d in dependencies if "==" in d)


def _cited_versions(package: str) -> dict[str, set[str]]:
    """``{version: files}`` of every ``<package> X.Y.Z`` the sources mention (adapted-from notes, mirrors)."""
    cited: dict[str, set[str]] = {}
    for folder in SOURCE_FOLDERS:
        for path in (ROOT / folder).rglob("*.py"):
            for found in re.findall(rf"\b{package} (\d+\.\d+\.\d+)\b", path.read_text(encoding="utf-8")):
                cited.setdefault(found, set()).add(str(path.relative_to(ROOT)))
    return cited


@pytest.mark.parametrize("package", ["nerfstudio", "gsplat"])
def test_the_copied_code_the_pin_and_the_install_agree(package):
    pinned = _pins()[package]
    assert version(package) == pinned, f"{package} {version(package)} is installed, pyproject.toml pins {pinned}"
    cited = _cited_versions(package)
    assert pinned in cited, f"no source names the {package} version its copies follow"
    assert set(cited) == {pinned}, f"sources cite other {package} versions than the pinned {pinned}: {cited}"


def test_the_adapted_methods_say_so():
    notes = {
        "o3drf_nerfstudio/pipeline.py": "adapted from nerfstudio 1.1.5's VanillaPipeline.__init__",
        "o3drf_nerfstudio/model.py": "Adapted from nerfstudio 1.1.5's NerfactoModel.get_outputs",
        "o3drf_splat/model.py": "Adapted from nerfstudio 1.1.5's SplatfactoModel.get_outputs",
        "o3drf_splat/reference_rasterizer.py": "gsplat 1.4.0",
    }
    for path, note in notes.items():
        assert note in (ROOT / path).read_text(encoding="utf-8"), path
