"""pyproject.toml declares exactly what the code imports, in the extra of its stage;
requirements.txt pins all of it; a missing optional dependency is one line naming its extra."""

import ast
import functools
import importlib.metadata as md
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

ROOT = Path(__file__).resolve().parents[1]
# declared without a direct import, and why
RUNTIME_ONLY = {"onnx": "torch.onnx.export writes the ONNX twins with it"}
# extras left out of requirements.txt (hardware-specific backends)
NOT_LOCKED = {"gpu"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _req_name(req: str) -> str:
    return _norm(re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req).group(1))


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _declared() -> dict[str, str]:
    """distribution -> "core" or the extra that declares it (self-references like flope[ml] skipped)."""
    proj = _pyproject()
    out = {_req_name(r): "core" for r in proj["dependencies"]}
    for extra, reqs in proj["optional-dependencies"].items():
        for r in reqs:
            if _req_name(r) != "flope":
                out.setdefault(_req_name(r), extra)
    return out


def _imported_modules(folder: Path) -> dict[str, set[str]]:
    """top-level module -> files importing it, for every import that is neither stdlib nor flope."""
    # the test suite's own helper modules (conftest, e2e drivers) and the tests package
    local = ({p.stem for p in folder.rglob("*.py")} | {folder.name}) if folder.name == "tests" else set()
    found: dict[str, set[str]] = {}
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in ("flope", "__future__") or top in local:
                    continue
                found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


@functools.lru_cache(maxsize=None)
def _module_distributions() -> dict:
    return md.packages_distributions()


def _distributions(module: str, declared: dict[str, str]) -> list[str]:
    """The distributions that provide ``module`` (its own name when it is not installed)."""
    dists = [_norm(d) for d in _module_distributions().get(module, [])]
    return dists or [_norm(module)]


def test_every_import_of_flope_is_declared_in_its_stage():
    declared = _declared()
    missing = {}
    for module, files in _imported_modules(ROOT / "flope").items():
        if not any(d in declared for d in _distributions(module, declared)):
            missing[module] = sorted(files)[:3]
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_every_declared_dependency_is_imported():
    declared = _declared()
    by_flope = {d for m in _imported_modules(ROOT / "flope") for d in _distributions(m, declared)}
    by_tests = {d for m in _imported_modules(ROOT / "tests") for d in _distributions(m, declared)}
    unused = [d for d, extra in declared.items()
              if d not in RUNTIME_ONLY and d not in (by_tests if extra == "test" else by_flope)]
    assert not unused, f"declared in pyproject.toml but never imported: {unused}"


def test_optional_modules_name_the_extra_that_declares_them():
    from flope._optional import EXTRA_OF_MODULE

    declared = _declared()
    for module, extra in EXTRA_OF_MODULE.items():
        dists = _distributions(module, declared)
        assert any(declared.get(d) == extra for d in dists), f"{module}: {dists} not in extra [{extra}]"
    optional = {_norm(m) for m in EXTRA_OF_MODULE}
    core_but_optional = [m for m in _imported_modules(ROOT / "flope")
                         if declared.get(_distributions(m, declared)[0]) == "core" and _norm(m) in optional]
    assert not core_but_optional
    assert _pyproject()["license"] == "AGPL-3.0-or-later"
    assert _pyproject()["scripts"]["flope"] == "flope.cli:main"


def test_requirements_pin_everything_declared():
    pins = {}
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"requirements.txt: {line!r} is not pinned (name==version)"
            pins[_norm(name)] = version
    for dist, extra in _declared().items():
        if extra not in NOT_LOCKED:
            assert dist in pins, f"requirements.txt does not pin {dist} (pyproject: {extra})"
    for dist in ("tqdm", "robot-descriptions", "spatialgeometry"):     # their dependents' dependencies
        assert dist not in _declared()


BLOCKER = """
import importlib.abc, sys
class _Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {hidden}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, _Hide())
"""


def _run_hidden(hidden: set[str], code: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), COLUMNS="200")
    return subprocess.run([sys.executable, "-c", BLOCKER.format(hidden=sorted(hidden)) + code, *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)


ALL_OPTIONAL = {"torch", "torchvision", "ultralytics", "onnx", "onnxruntime", "transformers", "matplotlib",
                "viser", "roboticstoolbox", "spatialmath", "gsplat", "openvino", "ray", "fsspec"}


def test_core_imports_without_any_extra():
    r = _run_hidden(ALL_OPTIONAL, "import flope, flope.cli, flope.scene, flope.plant, flope.render, flope.views, "
                                  "flope.dataset; print('ok')")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


MAIN = "import sys\nfrom flope.cli import main\nsys.exit(main())\n"


@pytest.mark.parametrize("argv, module, extra", [
    (["train", "pose", "no-dataset"], "torch", "ml"),
    (["pollinate-view", "no-log"], "viser", "annotate"),
])
def test_a_missing_extra_is_one_line_naming_it(argv, module, extra):
    r = _run_hidden({module}, MAIN, *argv)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1] == f'error: this command needs {module}: pip install "flope[{extra}]"'
    assert "Traceback" not in r.stderr and "ModuleNotFoundError" not in r.stderr


def test_debug_shows_the_traceback_instead():
    r = _run_hidden({"torch"}, MAIN, "--debug", "train", "pose", "no-dataset")
    assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr and "error: this command" not in r.stderr


def test_require_names_the_extra():
    r = _run_hidden({"torch"}, "from flope._optional import require\nrequire('torch.nn')\n")
    assert r.returncode == 1 and 'this command needs torch: pip install "flope[ml]"' in r.stderr
    from flope._optional import MissingDependencyError, require

    assert require("json").dumps([]) == "[]"
    with pytest.raises(ModuleNotFoundError):               # not an optional dependency: no extra to name
        require("flope_no_such_module")
    assert issubclass(MissingDependencyError, ModuleNotFoundError)
