"""Packaging: every imported package is declared (pinned in requirements.txt, ranged in pyproject.toml), and the
built wheel installs only the gwdata and gwmodel packages (no bare top-level ``cli`` module)."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import packages_distributions, version
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOCAL = {"gwdata", "gwmodel", "tests", "cli", "bench", "conftest"}
CODE = ["gwdata", "gwmodel", "bench", "tests", "cli.py"]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_modules() -> dict:
    """Top-level third-party modules imported anywhere in the code -> one file that imports it."""
    found = {}
    files = [p for c in CODE for p in ((REPO / c).rglob("*.py") if (REPO / c).is_dir() else [REPO / c])]
    for path in files:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                if top not in sys.stdlib_module_names and top not in LOCAL:
                    found.setdefault(top, path.relative_to(REPO))
    return found


def _requirement_name(spec: str) -> str:
    return _norm(re.split(r"[<>=!~\[; ]", spec.strip(), maxsplit=1)[0])


def test_every_imported_package_is_declared_and_pinned():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    ranged = {_requirement_name(d) for d in project["dependencies"]}
    ranged |= {_requirement_name(d) for extra in project.get("optional-dependencies", {}).values() for d in extra}
    pins = {}
    # requirements-view.txt pins the optional Rerun SDK (the view extra)
    lines = [ln for f in ("requirements.txt", "requirements-view.txt") for ln in (REPO / f).read_text().splitlines()]
    for line in lines:
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, pinned = line.partition("==")
            pins[_norm(name)] = pinned.strip()
    dists = packages_distributions()
    modules = _imported_modules()
    assert {"numpy", "torch", "yaml", "scipy", "pyquaternion"} <= set(modules)  # the scan sees the code
    for module, where in sorted(modules.items()):
        assert module in dists, f"{module} (imported by {where}) is not installed"
        dist = _norm(dists[module][0])
        assert dist in ranged, f"{dist} (module {module}, imported by {where}) is not in pyproject.toml"
        assert pins.get(dist), f"{dist} (imported by {where}) is not pinned (==) in requirements.txt"
        installed = version(dists[module][0]).split("+")[0]  # torch's local tag: 2.13.0+cpu
        assert pins[dist] == installed, f"requirements.txt pins {dist}=={pins[dist]}, installed is {installed}"


def test_no_hand_written_yaml_reader():
    src = (REPO / "gwdata" / "sources" / "openscene.py").read_text()
    assert "import yaml" in src and "parse_flat_yaml" not in src


def test_wheel_has_no_top_level_cli_module(tmp_path):
    """Build the wheel from a copy of the sources (the build writes build/ and *.egg-info next to them) and list
    what it would install into site-packages."""
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("gwdata", "gwmodel"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md", "cli.py"):
        shutil.copy(REPO / name, src / name)
    out = tmp_path / "dist"
    out.mkdir()
    r = subprocess.run([sys.executable, "-c", "import sys; from setuptools import build_meta as b; "
                        "print(b.build_wheel(sys.argv[1]))", str(out)],
                       cwd=src, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    wheel = out / r.stdout.strip().splitlines()[-1]
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    dist_info = next(t for t in tops if t.endswith(".dist-info"))
    assert tops - {dist_info} == {"gwdata", "gwmodel"}, sorted(tops)
    assert "cli.py" not in names
    zf = zipfile.ZipFile(wheel)
    assert set(zf.read(f"{dist_info}/top_level.txt").decode().split()) == {"gwdata", "gwmodel"}
    assert "gwdata = gwdata.commands:main" in zf.read(f"{dist_info}/entry_points.txt").decode()


def test_readme_outputs_are_ignored_by_git():
    """The README's first command writes raw/ and out/ into the checkout; training writes runs/."""
    entries = {line.strip() for line in (REPO / ".gitignore").read_text().splitlines()}
    for folder in ("raw", "out", "runs", "demo_out", "bench_out"):
        assert f"/{folder}/" in entries or f"{folder}/" in entries, folder


def test_descriptions_promise_only_commands_that_exist():
    """The package description and `gwdata --help` may name a capability only once its command is registered."""
    from click.testing import CliRunner

    from gwdata.commands import cli
    registered = set(cli.list_commands(None))
    description = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["description"].lower()
    group_help = " ".join(CliRunner().invoke(cli, ["--help"]).output.split("Options:")[0].lower().split())
    for command, stems in {"train": ("train on", "training core", "trains "), "evaluate": ("evaluat",),
                           "validate": ("validat",), "demo": ("demo",)}.items():
        if command in registered:
            continue
        for where, text in (("pyproject description", description), ("gwdata --help", group_help)):
            assert not any(s in text for s in stems), f"{where} promises `{command}`, which is not a command yet"
