"""The package's layering: scenes -> kernels -> bimanual_newton -> tools/train, each module importable alone.

Checked from the source (every ``import`` statement, ``TYPE_CHECKING`` blocks included) and by
importing every module in a fresh interpreter, so an import cycle hidden by the test session's
import order still fails here.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"scenes": 0, "kernels": 1, "bimanual_newton": 2, "tools": 3, "train": 3}
"""Rank of each top-level package: a module may import only from packages of lower or equal rank."""


def modules() -> list[tuple[str, Path]]:
    out = []
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out.append((".".join(parts[:-1] if parts[-1] == "__init__" else parts), path))
    return out


def imported_packages(path: Path, module: str) -> set[str]:
    """Top-level package names that ``path`` imports (relative imports resolved against ``module``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: stays inside the module's own top-level package
                names.add(module.split(".")[0])
            elif node.module:
                names.add(node.module.split(".")[0])
    return names


def layer_violations() -> list[str]:
    bad = []
    for module, path in modules():
        own = LAYERS[module.split(".")[0]]
        for package in imported_packages(path, module) & set(LAYERS):
            if LAYERS[package] > own:
                bad.append(f"{module} imports {package} (layer {LAYERS[package]} above {own})")
    return bad


def test_no_module_imports_from_a_layer_above():
    assert layer_violations() == []


def test_layer_check_sees_a_climbing_import(tmp_path, monkeypatch):
    """The checker itself: a kernels module importing the package is reported."""
    (tmp_path / "kernels").mkdir()
    (tmp_path / "kernels" / "bad.py").write_text("if False:\n    from bimanual_newton.config import EnvConfig\n")
    for package in LAYERS:
        (tmp_path / package).mkdir(exist_ok=True)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert layer_violations() == ["kernels.bad imports bimanual_newton (layer 2 above 1)"]


_FORK_IMPORTER = """
import importlib, os, sys, traceback
import numpy, torch, warp, newton, mujoco, mujoco_warp, rsl_rl, tensordict  # third-party, loaded once
failures = []
for name in sys.argv[1:]:
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: none of the project's modules is loaded yet
        os.close(read)
        try:
            importlib.import_module(name)
            code = 0
        except BaseException:
            os.write(write, traceback.format_exc().strip().splitlines()[-1].encode())
            code = 1
        os._exit(code)
    os.close(write)
    message = os.read(read, 4096).decode()
    _, status = os.waitpid(pid, 0)
    if status != 0:
        failures.append(f"{name}: {message}")
print("\\n".join(failures))
sys.exit(1 if failures else 0)
"""


def test_every_module_imports_on_its_own():
    """Each module is imported first in a process that has loaded none of the project's modules
    (forked from one that holds only the third-party libraries, so the check stays fast)."""
    names = [m for m, _ in modules()]
    r = subprocess.run([sys.executable, "-c", _FORK_IMPORTER, *names], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]


@pytest.mark.parametrize("module", ["bimanual_newton.spaces", "bimanual_newton", "scenes.spaces", "scenes.layout"])
def test_layout_modules_stay_light(module):
    """The layout (what a learner needs to slice tensors) loads without Newton, Warp, torch or rsl-rl."""
    heavy = ["newton", "warp", "torch", "rsl_rl", "tensordict"]
    code = f"import sys, {module}; print([m for m in {heavy!r} if m in sys.modules])"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"{module} pulled in {r.stdout.strip()}"
