"""The layering rules of docs/developing.md, checked on the source (ast, nothing imported):
models import no higher layer, no private helper crosses a package border, no import cycles;
and loading a model file imports neither the calibration nor the simulator."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from conftest import cli_env

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "raycal"

#: the compiled extension modules of raycal.core (cpp/python/_*.cpp)
COMPILED = {p.stem for p in (SRC.parent / "cpp" / "python").glob("_*.cpp")}
#: packages a camera model must not depend on (higher layers)
ABOVE_MODELS = ("calibrate", "io", "sim", "cli", "analysis", "runtime", "detect")


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(SRC).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _is_package(mod: str) -> bool:
    return MODULES.get(mod, Path()).name == "__init__.py"


def _imports(mod: str):
    """``(line, target module, imported name or None, at module level)`` of every import in
    ``mod``, relative imports resolved; ``from pkg import sub`` targets the submodule ``pkg.sub``."""
    tree = ast.parse(MODULES[mod].read_text(), str(MODULES[mod]))
    base = mod.split(".") if _is_package(mod) else mod.split(".")[:-1]
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "raycal":
                    yield node.lineno, a.name, None, id(node) in top_level
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                src = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            if src.split(".")[0] != "raycal":
                continue
            for a in node.names:
                sub = f"{src}.{a.name}"
                yield node.lineno, (sub if sub in MODULES else src), a.name, id(node) in top_level


def _package(mod: str) -> str:
    """The subpackage of raycal a module belongs to (``raycal.models.brown`` → ``models``)."""
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_source_tree_is_found():
    # the checks below would pass vacuously on an empty tree
    assert len(MODULES) > 80 and COMPILED >= {"_models", "_runtime"} and "raycal.models.base" in MODULES and "raycal.tables" in MODULES


def test_models_import_no_higher_layer():
    bad = [f"{m}:{ln} imports {t}" for m in MODULES if _package(m) == "models"
           for ln, t, _, _ in _imports(m) if _package(t) in ABOVE_MODELS]
    assert not bad, "\n".join(bad)


def test_tables_and_runtime_sit_low():
    """The tables import nothing of raycal (numpy only); the runtime only the tables, the
    compiled core and the errors, so embedding a rectifier needs no calibration code."""
    bad = [f"{m}:{ln} imports {t}" for m in MODULES if _package(m) == "tables"
           for ln, t, _, _ in _imports(m) if _package(t) != "tables"]
    bad += [f"{m}:{ln} imports {t}" for m in MODULES if _package(m) == "runtime"
            for ln, t, _, _ in _imports(m) if _package(t) not in ("runtime", "tables", "core", "errors")]
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_a_package():
    """``from raycal.A... import _x`` inside raycal.B is a private helper used across packages.
    The compiled extension modules (``raycal.core._models`` ...) are named by the build and are
    the core package's interface, not helpers."""
    bad = []
    for m in MODULES:
        for ln, t, name, _ in _imports(m):
            if name is None or not name.startswith("_") or name.startswith("__"):
                continue
            if t == "raycal.core" and name in COMPILED:
                continue
            if _package(t) != _package(m):
                bad.append(f"{m}:{ln} imports {name} from {t}")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    """Every import counts, also the ones inside functions: a lazy import hides a cycle, it does
    not remove the dependency."""
    graph = {m: sorted({t for _, t, _, _ in _imports(m) if t in MODULES and t != m}) for m in MODULES}
    cycles, state, stack = [], {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_the_checks_see_a_violation(tmp_path):
    """The parser resolves relative imports: a private helper and a cycle written into a copy of
    two modules are found (so the checks above cannot pass by reading nothing)."""
    global MODULES
    saved = MODULES
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("from ..models.base import _hidden\nfrom ..sim import b\n")
    b.write_text("def f():\n    from ..sim import a\n")
    try:
        MODULES = dict(saved, **{"raycal.sim.a": a, "raycal.sim.b": b})
        imps = list(_imports("raycal.sim.a"))
        assert (1, "raycal.models.base", "_hidden", True) in imps
        assert (2, "raycal.sim.b", "b", True) in imps
        assert list(_imports("raycal.sim.b")) == [(2, "raycal.sim.a", "a", False)]
    finally:
        MODULES = saved


def test_model_registry_lists_exactly_the_registered_classes():
    import importlib

    from raycal.models import registry
    for mod in sorted(set(registry.MODULES.values())):
        importlib.import_module(mod)
    assert sorted(registry._REGISTRY) == sorted(registry.MODULES)
    for name in registry.MODULES:
        assert registry.get(name).kind == name


def test_loading_a_model_imports_neither_calibration_nor_simulator(tmp_path):
    """``raycal.load`` of a pinhole and of a free-function model file, in a fresh interpreter
    (the files are written by another one)."""
    write = ("import raycal\n"
             "from raycal.models import registry\n"
             f"raycal.save(registry.get('pinhole').example_model(), r'{tmp_path}/p.json')\n"
             f"raycal.save(registry.get('pinhole+ff').example_model(), r'{tmp_path}/f.json')\n")
    load = ("import sys, raycal\n"
            f"m, f = raycal.load(r'{tmp_path}/p.json'), raycal.load(r'{tmp_path}/f.json')\n"
            "assert m.kind == 'pinhole' and f.kind == 'pinhole+ff', (m.kind, f.kind)\n"
            "bad = sorted(n for n in sys.modules if n.split('.')[:2] in (['raycal', 'sim'], ['raycal', 'calibrate']))\n"
            "print(' '.join(bad) or 'clean')\n")
    for code in (write, load):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=cli_env())
        assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "clean"


def test_tests_read_no_data_outside_the_repository():
    """The tests run on any clone: no test reads the development sets beside the repository
    (``../shared/data``, benchmarks only) or skips because raycal's own modules are missing."""
    bad = []
    for p in sorted(Path(__file__).parent.glob("*.py")):
        if p.name == Path(__file__).name:
            continue
        tree = ast.parse(p.read_text(), str(p))
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value == "shared":
                bad.append(f"{p.name}:{node.lineno} names the 'shared' data folder")
            if (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "importorskip"
                    and node.args and isinstance(node.args[0], ast.Constant)
                    and str(node.args[0].value).startswith("raycal")):
                bad.append(f"{p.name}:{node.lineno} importorskip of {node.args[0].value}")
    assert not bad, "\n".join(bad)
