"""Packaging: what pyproject.toml declares is what the project imports, the PyOpenGL exception
is handled by setup.sh and documented, and the installed environment has exactly that one
`pip check` complaint (README, "Installation")."""
from __future__ import annotations

import ast
import importlib.metadata as md
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"
SETUP = ROOT / "setup.sh"
PIN_LINE = "pyrender 0.1.45 has requirement PyOpenGL==3.1.0, but you have"  # pip check's words


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _dist_name(requirement: str) -> str:
    return _norm(re.match(r"[A-Za-z0-9_.-]+", requirement).group(0))


def _project() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["project"]


def _comments() -> dict[str, str]:
    """Requirement -> the comment lines right above it (or on its line) in pyproject.toml."""
    out, pending = {}, []
    for line in PYPROJECT.read_text().splitlines():
        s = line.strip()
        if s.startswith("#"):
            pending.append(s.lstrip("# "))
            continue
        m = re.match(r'"([^"]+)",?\s*(#.*)?$', s)
        if m:
            out[m.group(1)] = " ".join(pending + ([m.group(2).lstrip("# ")] if m.group(2) else []))
        pending = []
    return out


def _imported(folders: list[str]) -> set[str]:
    """Top-level modules imported anywhere (also inside functions) under ``folders``."""
    names: set[str] = set()
    for folder in folders:
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
                if isinstance(node, ast.Import):
                    names |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names.add(node.module.split(".")[0])
    return names


def _modules_of() -> dict[str, set[str]]:
    """Installed distribution (normalised) -> the top-level modules it provides."""
    out: dict[str, set[str]] = {}
    for module, dists in md.packages_distributions().items():
        for d in dists:
            out.setdefault(_norm(d), set()).add(module)
    return out


def _unused(requirements: list[str], imported: set[str], declared: set[str]) -> list[str]:
    """Requirements none of whose modules is imported and that carry no 'indirect: <dist>' comment
    naming a declared dependency that needs them."""
    modules, comments, bad = _modules_of(), _comments(), []
    for req in requirements:
        name = _dist_name(req)
        mods = modules.get(name)
        assert mods, f"{req}: not installed here, so its modules are unknown (run setup.sh)"
        if mods & imported:
            continue
        m = re.search(r"indirect:\s*([A-Za-z0-9_.-]+)", comments.get(req, ""))
        if m and _norm(m.group(1)) in declared:
            continue
        bad.append(f"{req} (provides {sorted(mods)})")
    return bad


def test_every_runtime_dependency_is_imported_by_the_project():
    deps = _project()["dependencies"]
    declared = {_dist_name(r) for r in deps}
    assert not _unused(deps, _imported(["datagen", "drpose", "pipelines"]), declared)
    assert "networkx" not in declared  # nothing imports it; torch and pyrender require it themselves


def test_extras_are_imported_where_they_are_used():
    extras = _project()["optional-dependencies"]
    declared = {_dist_name(r) for group in extras.values() for r in group}
    assert not _unused(extras["dev"], _imported(["tests"]), declared)
    assert [_dist_name(r) for r in extras["tb"]] == ["tensorboard"]


def test_missing_tensorboard_message_names_the_extra(monkeypatch):
    from pipelines.curves import tensorboard_problem

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # the import fails
    msg = tensorboard_problem()
    assert msg is not None and "pip install -e .[tb]" in msg and "\n" not in msg


def test_pyopengl_exception_is_resolved_by_setup_sh_and_documented():
    pins = [r for r in (md.requires("pyrender") or []) if _dist_name(r) == "pyopengl"]
    declared = {_dist_name(r) for r in _project()["dependencies"]}
    if any("==3.1.0" in r.replace(" ", "").replace("(", "").replace(")", "") for r in pins):
        # pip cannot override a dependency's pin: declaring PyOpenGL>=3.1.7 would make
        # `pip install -e .` fail with ResolutionImpossible, so setup.sh upgrades it after.
        assert "pyopengl" not in declared
    lines = SETUP.read_text().splitlines()
    install = next(i for i, s in enumerate(lines) if re.search(r"pip_ install -e \"\.\[", s))
    upgrade = next(i for i, s in enumerate(lines) if 'install "PyOpenGL>=3.1.7"' in s)
    assert install < upgrade, "setup.sh must upgrade PyOpenGL after installing the package"
    check = next(i for i, s in enumerate(lines) if "pip check 2>&1 | pip_check_lines" in s)
    assert upgrade < check, "setup.sh runs pip check after the upgrade"
    readme = (ROOT / "README.md").read_text()  # what pip alone gives and the one exception
    assert "`pip install -e .` alone" in readme and PIN_LINE.split(",")[0] in readme


def _pip_check_lines(output: str) -> list[str]:
    """setup.sh's pip_check_lines (the function, cut out of the script) run on ``output``."""
    m = re.search(r"^pip_check_lines\(\) \{\n.*?^\}\n", SETUP.read_text(), re.S | re.M)
    assert m, "setup.sh defines pip_check_lines"
    r = subprocess.run(["bash", "-c", m.group(0) + "pip_check_lines"], input=output, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_setup_sh_stops_only_on_broken_requirements():
    pin = PIN_LINE + " pyopengl 3.1.9."
    assert _pip_check_lines(pin + "\n") == []  # the documented exception
    assert _pip_check_lines("No broken requirements found.\n") == []
    # pip >= 24.1 also checks wheel tags and misfires on some multi-platform wheels
    # (pypa/pip#13709): said, but no reason to fail an install
    assert _pip_check_lines(f"{pin}\nfoo-bin 1.4.0 is not supported on this platform\n") == [
        "warning: foo-bin 1.4.0 is not supported on this platform"]
    # pip's own notes on stderr, e.g. after an interrupted install
    assert _pip_check_lines("WARNING: Ignoring invalid distribution ~orch (/v/site-packages)\n") == [
        "warning: WARNING: Ignoring invalid distribution ~orch (/v/site-packages)"]
    assert _pip_check_lines("trimesh 4.0.0 requires numpy, which is not installed.\n"
                            "scipy 1.10.0 has requirement numpy<1.27, but you have numpy 2.1.0.\n") == [
        "error: trimesh 4.0.0 requires numpy, which is not installed.",
        "error: scipy 1.10.0 has requirement numpy<1.27, but you have numpy 2.1.0."]


def test_installed_environment_has_only_the_documented_pip_check_exception():
    import OpenGL

    version = tuple(int(x) for x in OpenGL.__version__.split(".")[:3])
    assert version >= (3, 1, 7), f"PyOpenGL {OpenGL.__version__}: run setup.sh (the OSMesa fallback needs >= 3.1.7)"
    r = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True, timeout=120)
    if "No module named pip" in r.stderr:
        pytest.fail("this environment has no pip; run the tests from the venv setup.sh makes")
    problems = [s for s in r.stdout.splitlines() if s.strip() and not s.startswith(PIN_LINE)
                and not s.startswith("No broken requirements")]
    assert problems == [], problems
