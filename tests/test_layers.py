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


MAX_KERNEL_PARAMETERS = 8
"""Kernels take a few structured arguments (``wp.struct``s built once), not dozens of loose arrays."""
LAUNCHES = ("wp.launch", "warp.launch", "wp.launch_tiled", "warp.launch_tiled")


def _names_kernel(expr: ast.expr) -> bool:
    """``wp.kernel`` or ``wp.kernel(...)`` (as a decorator or called on a function)."""
    return ast.unparse(expr.func if isinstance(expr, ast.Call) else expr) in ("wp.kernel", "warp.kernel")


def kernels_of(tree: ast.Module) -> list[ast.FunctionDef]:
    """Every function made a Warp kernel: decorated, or passed to ``wp.kernel(...)`` by name."""
    defs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]
    wrapped = {call.args[0].id for call in ast.walk(tree)
               if isinstance(call, ast.Call) and isinstance(call.func, ast.Call) and _names_kernel(call.func)
               and call.args and isinstance(call.args[0], ast.Name)}
    return [d for d in defs if any(_names_kernel(x) for x in d.decorator_list) or d.name in wrapped]


def wide_kernels() -> list[str]:
    bad = []
    for module, path in modules():
        for kernel in kernels_of(ast.parse(path.read_text(), str(path))):
            count = len(kernel.args.posonlyargs) + len(kernel.args.args) + len(kernel.args.kwonlyargs)
            if count > MAX_KERNEL_PARAMETERS:
                bad.append(f"{module}.{kernel.name} takes {count} parameters")
    return bad


def raw_launches() -> list[str]:
    """Launches outside ``kernels/``: every launch goes behind a wrapper there, named for its job."""
    bad = []
    for module, path in modules():
        if module.split(".")[0] == "kernels":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and ast.unparse(node.func) in LAUNCHES:
                bad.append(f"{module}:{node.lineno} calls {ast.unparse(node.func)}")
    return bad


def test_no_kernel_takes_more_than_eight_parameters():
    assert wide_kernels() == []


def test_no_launch_outside_the_kernel_wrappers():
    assert raw_launches() == []


def _fake_packages(tmp_path, monkeypatch, files: dict[str, str]):
    for package in LAYERS:
        (tmp_path / package).mkdir(exist_ok=True)
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)


def test_kernel_check_sees_a_ninth_parameter(tmp_path, monkeypatch):
    """The checker itself: a decorated kernel of 9 parameters and a wrapped one of 9 are reported, 8 are not."""
    params = ", ".join(f"a{i}: int" for i in range(9))
    _fake_packages(tmp_path, monkeypatch, {
        "kernels/wide.py": f"import warp as wp\n\n@wp.kernel\ndef wide({params}):\n    pass\n\n"
                           f"@wp.kernel(enable_backward=False)\ndef fits({params.rsplit(', ', 1)[0]}):\n    pass\n",
        "train/made.py": f"import warp as wp\n\ndef made({params}):\n    pass\n\nk = wp.kernel(module='unique')(made)\n",
    })
    assert wide_kernels() == ["kernels.wide.wide takes 9 parameters", "train.made.made takes 9 parameters"]


def test_launch_check_sees_a_raw_launch(tmp_path, monkeypatch):
    """The checker itself: a launch in the package is reported, one in a kernels wrapper is not."""
    launch = "import warp as wp\n\ndef run(k, a):\n    wp.launch(k, dim=1, inputs=[a])\n"
    _fake_packages(tmp_path, monkeypatch, {"kernels/ok.py": launch, "bimanual_newton/raw.py": launch})
    assert raw_launches() == ["bimanual_newton.raw:4 calls wp.launch"]


HOME_PACKAGES = ("scenes", "kernels", "bimanual_newton", "train", "tools", "benchmarks", "tests")
"""Packages whose imports must name the defining module (the layered ones, the benchmarks and the tests)."""


def _module_file(module: str) -> Path | None:
    path = ROOT / Path(*module.split("."))
    return next((p for p in (path / "__init__.py", path.with_suffix(".py")) if p.exists()), None)


def _absolute(module: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module
    parts = module.split(".")[: len(module.split(".")) - node.level + (path.name == "__init__.py")]
    return ".".join(parts + ([node.module] if node.module else []))


def _bindings(module: str) -> tuple[set[str], set[str]]:
    """(names a module defines at its top level, names it imports from the project or by ``*``)."""
    path = _module_file(module)
    defined, imported = set(), set()
    statements = list(ast.parse(path.read_text(), str(path)).body)
    while statements:
        node = statements.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.ImportFrom):
            if _absolute(module, path, node).split(".")[0] in HOME_PACKAGES:
                imported.update(alias.asname or alias.name for alias in node.names)
        elif isinstance(node, (ast.If, ast.Try, ast.With, ast.For)):  # blocks at the top level
            statements += [s for block in ("body", "orelse", "finalbody") for s in getattr(node, block, [])]
            statements += [s for handler in getattr(node, "handlers", []) for s in handler.body]
        else:
            defined.update(n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store))
    return defined, imported - defined


def _through_reexport(module: str, name: str) -> bool:
    """``module.name`` is a name ``module`` only imports (a package's ``__init__`` may: it is the public face)."""
    path = _module_file(module)
    if path is None or path.name == "__init__.py" or name.startswith("__") or _module_file(f"{module}.{name}"):
        return False
    defined, imported = _bindings(module)
    return name not in defined and (name in imported or "*" in imported)


def reexport_users() -> set[tuple[str, str, str]]:
    """(file, module, name) for every ``from module import name``, and every read of ``alias.name`` on an imported
    project module, that reaches ``name`` through a module that does not define it (patched names excepted)."""
    found = set()
    for package in HOME_PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("").parts
            module = ".".join(rel[:-1] if rel[-1] == "__init__" else rel)
            tree = ast.parse(path.read_text(), str(path))
            aliases, patched = {}, set()
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom):
                    source = _absolute(module, path, node)
                    if source.split(".")[0] not in HOME_PACKAGES:
                        continue
                    for alias in node.names:
                        if _module_file(f"{source}.{alias.name}"):
                            aliases[alias.asname or alias.name] = f"{source}.{alias.name}"
                        elif _through_reexport(source, alias.name):
                            found.add((path.relative_to(ROOT).as_posix(), source, alias.name))
                elif isinstance(node, ast.Import):
                    aliases.update({a.asname: a.name for a in node.names if a.asname and a.name.split(".")[0] in HOME_PACKAGES})
                elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) and isinstance(node.value, ast.Name):
                    patched.add((node.value.id, node.attr))
                elif (isinstance(node, ast.Call) and ast.unparse(node.func).endswith("setattr") and len(node.args) > 1
                      and isinstance(node.args[0], ast.Name) and isinstance(node.args[1], ast.Constant)):
                    patched.add((node.args[0].id, node.args[1].value))
            for node in ast.walk(tree):
                if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                        and (node.value.id, node.attr) not in patched
                        and _through_reexport(aliases[node.value.id], node.attr)):
                    found.add((path.relative_to(ROOT).as_posix(), aliases[node.value.id], node.attr))
    return found


def test_every_name_is_imported_from_its_home():
    """A name comes from the module that defines it (``SceneConfig`` from ``scenes.config``, not through
    ``scenes.scene``); only a package's ``__init__`` re-exports. A chain of re-exports is how a light
    module ends up loading Warp."""
    assert sorted(reexport_users()) == []


def test_home_check_sees_a_reexport(tmp_path, monkeypatch):
    """The checker itself: a name imported through a module that imports it, directly or as an attribute,
    is reported; from its home, from a package's ``__init__``, or patched on the module, it is not."""
    monkeypatch.setattr(sys.modules[__name__], "HOME_PACKAGES", ("scenes", "train"))
    _fake_packages(tmp_path, monkeypatch, {
        "scenes/__init__.py": "from .config import Home\n", "scenes/config.py": "class Home:\n    pass\n",
        "scenes/scene.py": "from .config import Home\n\nSCENE = Home()\n",
        "train/a.py": "from scenes.scene import Home, SCENE\nfrom scenes.config import Home\nfrom scenes import Home\n",
        "train/b.py": "import scenes.scene as s\nfrom scenes import scene\n\ns.Home, scene.SCENE\n",
        "train/c.py": "from scenes import scene\n\nscene.Home = None\nscene.Home\nmonkeypatch.setattr(scene, 'Home', 1)\n",
    })
    assert reexport_users() == {("train/a.py", "scenes.scene", "Home"), ("train/b.py", "scenes.scene", "Home")}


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


@pytest.mark.slow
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


SIMULATOR = ("warp", "newton", "mujoco", "mujoco_warp")


def test_the_toy_learner_loads_no_simulator():
    """The learner's modules (update, networks, replay, relabelling, mirror map) import without Warp
    or Newton, so ``python -m train.sac --env toy`` runs on torch alone."""
    code = ("import sys, train.replay, train.relabel, bimanual_newton.mirror, train.sac, train.networks; "
            f"print([m for m in {SIMULATOR!r} if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"the learner pulled in {r.stdout.strip()}"


_TOY_RUN = """
import runpy, sys
sys.argv = ["train.sac", "--env", "toy", "--device", "cpu", "--num-envs", "2", "--max-iterations", "1", "--log-dir", sys.argv[1]]
try:
    runpy.run_module("train.sac", run_name="__main__", alter_sys=True)
finally:
    print("loaded:", [m for m in {simulator!r} if m in sys.modules])
"""


def test_a_toy_training_run_loads_no_simulator(tmp_path):
    """``python -m train.sac --env toy`` trains an iteration and saves its checkpoint on torch alone."""
    r = subprocess.run([sys.executable, "-c", _TOY_RUN.format(simulator=SIMULATOR), str(tmp_path / "run")], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    assert r.stdout.strip().splitlines()[-1] == "loaded: []", r.stdout[-500:]


@pytest.mark.parametrize("module", ["bimanual_newton.toy", "bimanual_newton.contract", "bimanual_newton.reward",
                                    "bimanual_newton.config", "scenes.config"])
def test_torch_modules_load_no_simulator(module):
    """The toy env, the env contract, the reward twin and the configs are pure torch (or plain
    Python): no Warp, Newton or MuJoCo, so a learner on the toy never loads the simulator."""
    heavy = ["warp", "newton", "mujoco", "mujoco_warp"]
    code = f"import sys, {module}; print([m for m in {heavy!r} if m in sys.modules])"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"{module} pulled in {r.stdout.strip()}"


def test_end_reasons_have_one_meaning():
    """Each end code the kernels write indexes its own name in the one tuple of names."""
    from kernels import task
    from scenes.layout import END_REASONS

    codes = {"running": task.END_NONE, "success": task.END_SUCCESS, "time limit": task.END_TIME_LIMIT,
             "idle": task.END_IDLE, "block fell": task.END_FELL, "pad hit table": task.END_TABLE_HIT,
             "non-finite state": task.END_NONFINITE}
    assert {name: END_REASONS.index(name) for name in codes} == {name: int(code) for name, code in codes.items()}


def test_curriculum_slots_have_one_meaning():
    """The kernels' curriculum and pacing slots are the indices of their names in ``scenes.layout``."""
    import kernels.curriculum as cur
    from scenes.layout import CURRICULUM_SLOTS, PACING_SLOTS

    for slot, name in enumerate(CURRICULUM_SLOTS):
        assert int(getattr(cur, "CURRICULUM_" + {"table_gap": "GAP", "opposite_goal_prob": "OPPOSITE",
                                                 "object_count": "OBJECTS"}[name])) == slot
    for slot, name in enumerate(PACING_SLOTS):
        assert int(getattr(cur, f"PACING_{name.upper()}")) == slot
    assert cur.PACING_SIZE == len(PACING_SLOTS)


def test_both_envs_satisfy_the_contract():
    """The sim env and the toy env have every member the runner and the evaluation use, with the
    curriculum and statistics as torch tensors (no Warp array at the learner's call sites)."""
    import torch

    from bimanual_newton.contract import VecEnv
    from bimanual_newton.env import make_env
    from bimanual_newton.toy import ToyEnv

    for env in (make_env(2, device="cpu"), ToyEnv(2)):
        assert isinstance(env, VecEnv), type(env).__name__
        for name in ("curriculum", "curriculum_stats", "episode_stats"):
            assert isinstance(getattr(env, name), torch.Tensor), (type(env).__name__, name)
        k = env.max_objects
        assert env.curriculum.shape == (3,) and env.episode_stats.shape == env.curriculum_stats.shape == (k + 1, k + 1, 2)
        assert env.curriculum.tolist() == list(env.curriculum_values.values())


def test_every_public_name_resolves_to_its_module():
    """``bimanual_newton.<name>`` for each name of ``__all__`` is the object its module defines."""
    import importlib

    import bimanual_newton

    for name in bimanual_newton.__all__:
        module = importlib.import_module(f"bimanual_newton.{bimanual_newton._EXPORTS[name]}")
        assert getattr(bimanual_newton, name) is getattr(module, name), name


def imported_modules(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules ``path`` imports at any depth of its code (relative imports resolved)."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return {name for name in names if name in known and name != module}


def test_no_import_cycle_among_the_modules():
    """No module reaches itself through imports (lazy ones inside functions included): ``python -m
    train.sac`` runs ``train/sac/__main__.py``, so the SAC code never imports the command line."""
    paths = dict(modules())
    graph = {m: imported_modules(p, m, set(paths)) for m, p in paths.items()}
    assert "train.cli" in graph["train.sac.__main__"] and "train.cli" not in graph["train.sac"]
    cycles = []

    def visit(node, stack, done):
        if node in stack:
            cycles.append(" -> ".join(stack[stack.index(node):] + [node]))
            return
        if node in done:
            return
        for nxt in sorted(graph[node]):
            visit(nxt, stack + [node], done)
        done.add(node)

    done: set[str] = set()
    for m in sorted(graph):
        visit(m, [], done)
    assert cycles == []
