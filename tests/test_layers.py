"""The package's import rules, read from the source (AST), not from what happens to be imported.

* Layers: a module imports only modules of its own layer or of lower layers (``LAYERS``).
* No import cycles between modules (imports under ``if TYPE_CHECKING:`` excluded).
* torch and gpytorch only on the training side: the ``flatgp_torch.gp`` modules that are not the
  numpy runtime, and the train pipeline. Nothing on the runtime side imports a training module.
* The public names declared for type checkers equal the lazily exported ones.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "flatgp_torch"

# Lowest layer first. A module belongs to the first entry that equals it or is a package prefix of it.
LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "flatgp_torch._version",
        "flatgp_torch._array",
        "flatgp_torch._psd",
        "flatgp_torch.atomic",
        "flatgp_torch.platform_record",
    ),
    ("flatgp_torch.execution", "flatgp_torch.schema", "flatgp_torch.strict_yaml"),
    ("flatgp_torch.systems", "flatgp_torch.references", "flatgp_torch.gp.np_kernels"),
    ("flatgp_torch.gp.defaults",),
    ("flatgp_torch.gp.posterior_file", "flatgp_torch.sensors", "flatgp_torch.flat_chains"),
    (
        "flatgp_torch.gp",
        "flatgp_torch.estimation",
        "flatgp_torch.batch_estimation",
        "flatgp_torch.control",
    ),
    ("flatgp_torch.simulation",),
    ("flatgp_torch.config_plant",),
    ("flatgp_torch.config_schema",),
    ("flatgp_torch.config", "flatgp_torch.figures", "flatgp_torch.rundir", "flatgp_torch.data"),
    ("flatgp_torch.report",),
    ("flatgp_torch.pipelines",),
    ("flatgp_torch.cli",),
    ("flatgp_torch",),
)
# The torch-free half of the GP side (numpy runtime, shared defaults): never torch, never a training module.
RUNTIME = (
    "flatgp_torch.gp.defaults",
    "flatgp_torch.gp.np_kernels",
    "flatgp_torch.gp.posterior_file",
    "flatgp_torch.gp.posterior",
    "flatgp_torch.gp.variance_factor",
    "flatgp_torch.gp.inverse_posterior",
    "flatgp_torch.gp.multi_output_file",
    "flatgp_torch.gp.inverse_posterior_file",
    "flatgp_torch.gp.prior_mean",
    "flatgp_torch.gp.multi_output_posterior",
)
# Modules outside flatgp_torch.gp that may import torch or the GP training modules.
TRAINING_OUTSIDE_GP = ("flatgp_torch.pipelines.train", "flatgp_torch.pipelines.gp_fits")
# Entry points that may import the training side (they dispatch to the train pipeline).
ENTRY_POINTS = ("flatgp_torch", "flatgp_torch.cli")
TORCH_PACKAGES = ("torch", "gpytorch", "linear_operator")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_type_checking_block(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(module: str) -> set[str]:
    """Every module ``module`` imports (package-internal ones resolved to module names)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if _is_type_checking_block(child):
                continue
            if isinstance(child, ast.Import):
                found.update(alias.name for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                submodules = {f"{child.module}.{a.name}" for a in child.names} & MODULES.keys()
                found.update(submodules)
                if len(submodules) < len(child.names):  # names defined in the module itself
                    found.add(child.module)
            visit(child)

    visit(ast.parse(MODULES[module].read_text()))
    found.discard(module)
    return found


def _internal_imports(module: str) -> set[str]:
    return {name for name in _imports(module) if name in MODULES}


def _layer(module: str) -> int:
    for index, entries in enumerate(LAYERS):
        if any(module == e or module.startswith(e + ".") for e in entries):
            return index
    raise AssertionError(f"{module} is in no layer of LAYERS: add it")


def _is_training(module: str) -> bool:
    if module.startswith("flatgp_torch.gp.") and module not in RUNTIME:
        return True
    return module in TRAINING_OUTSIDE_GP


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_only_its_own_or_lower_layers(module: str) -> None:
    higher = {m for m in _internal_imports(module) if _layer(m) > _layer(module)}
    # A package's __init__ may re-export its own submodules (lazily or for type checkers).
    higher = {m for m in higher if not m.startswith(module + ".")}
    assert not higher, f"{module} (layer {_layer(module)}) imports higher layers: {sorted(higher)}"


def test_no_import_cycles() -> None:
    graph = {m: {d for d in _internal_imports(m) if not d.startswith(m + ".")} for m in MODULES}
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in graph[node]:
            if state.get(dep) == 1:
                cycle = [*stack[stack.index(dep) :], dep] if dep in stack else [node, dep]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if dep not in state:
                visit(dep, [*stack, dep])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


@pytest.mark.parametrize("module", sorted(m for m in MODULES if not _is_training(m)))
def test_torch_only_on_the_training_side(module: str) -> None:
    imported = _imports(module)
    torch_like = {n for n in imported if n.split(".")[0] in TORCH_PACKAGES}
    training = {n for n in imported if n in MODULES and _is_training(n)}
    if module in ENTRY_POINTS:
        training = set()
    assert not torch_like and not training, f"{module} imports {sorted(torch_like | training)}"


def test_runtime_and_controllers_never_import_torch() -> None:
    code = (
        "import sys, flatgp_torch as fg, flatgp_torch.control as c\n"
        "import flatgp_torch.gp.posterior, flatgp_torch.control.controllers, flatgp_torch.simulation\n"
        "c.solve_filter; fg.load_posterior\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'gpytorch'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("package", ["flatgp_torch", "flatgp_torch.control"])
def test_type_checking_names_equal_the_lazy_exports(package: str) -> None:
    tree = ast.parse(MODULES[package].read_text())
    declared: set[str] = set()
    for node in tree.body:
        if _is_type_checking_block(node):
            for child in ast.walk(node):
                if isinstance(child, ast.ImportFrom):
                    declared.update(a.asname or a.name for a in child.names)
    module = importlib.import_module(package)
    public = set(module.__all__) - {"__version__"}
    assert declared == public
    for name in sorted(public):
        assert getattr(module, name) is not None
