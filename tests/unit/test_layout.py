"""The tree shows the pipeline: no import circles, and the stages import only downwards.

capture -> pose -> sampling -> mapping -> outputs; the node itself (runtime, cli, ...) and the
synthetic scene may import any stage, no stage imports them. Lazy imports inside functions count.
The host and the node share gleam_common and protocol, never each other's modules.
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
STAGES = ("capture", "pose", "sampling", "mapping", "outputs")
PACKAGES = ("gleam_node", "gleam_host", "gleam_common", "gleam_demo", "protocol")


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            modules[_module_name(path)] = path
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    deps.add(full if full in modules else node.module)
            elif isinstance(node, ast.ImportFrom) and node.level:
                base = name.rsplit(".", node.level)[0] if path.name != "__init__.py" else name
                deps.add(f"{base}.{node.module}" if node.module else base)
            elif isinstance(node, ast.Import):
                deps.update(alias.name for alias in node.names)
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def test_no_import_circles():
    graph = _imports()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(module: str) -> None:
        state[module] = 1
        stack.append(module)
        for dep in sorted(graph[module]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep) :] + [dep]))
            elif dep not in state:
                visit(dep)
        stack.pop()
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module)
    assert not cycles, "import circles:\n" + "\n".join(cycles)


def test_stages_import_only_downwards():
    wrong = []
    for module, deps in _imports().items():
        parts = module.split(".")
        if parts[0] != "gleam_node" or len(parts) < 3 or parts[1] not in STAGES:
            continue
        rank = STAGES.index(parts[1])
        for dep in deps:
            dparts = dep.split(".")
            if dep.startswith(("gleam_host", "gleam_demo")):
                wrong.append(f"{module} -> {dep}")
            elif dparts[0] == "gleam_node" and len(dparts) > 1:
                if dparts[1] in STAGES and STAGES.index(dparts[1]) > rank:
                    wrong.append(f"{module} -> {dep} (a later stage)")
                elif dparts[1] not in STAGES and len(dparts) == 2:
                    wrong.append(f"{module} -> {dep} (the node itself)")
    assert not wrong, "stage imports against the flow:\n" + "\n".join(sorted(wrong))


def test_protocol_is_pure():
    impure = {"zmq", "asyncio", "cv2", "time", "socket", "gleam_node", "gleam_host"}
    found = []
    for path in (ROOT / "protocol").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in impure]
    assert not found, found


def _imports_of_package(package: str) -> list[str]:
    """Every ``module -> dependency`` of `package` (lazy imports in functions included), walked
    from the source, whatever the dependency (other packages of the repository or not)."""
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        name = _module_name(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found += [f"{name} -> {a.name}" for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.append(f"{name} -> {node.module}")
    return found


def test_gleam_host_imports_nothing_from_gleam_node():
    wrong = [e for e in _imports_of_package("gleam_host") if e.split(" -> ")[1].split(".")[0] == "gleam_node"]
    assert not wrong, "gleam_host reaches into the node:\n" + "\n".join(wrong)
    assert any(e.endswith("-> gleam_common.http") for e in _imports_of_package("gleam_host"))  # the walk sees


def test_gleam_common_imports_neither_program():
    wrong = [
        e
        for e in _imports_of_package("gleam_common")
        if e.split(" -> ")[1].split(".")[0] in ("gleam_node", "gleam_host", "gleam_demo")
    ]
    assert not wrong, wrong


def test_a_running_host_loads_no_gleam_node_module():
    # The import walk above, checked at run time too: every gleam_host module, then sys.modules.
    modules = sorted(_module_name(p) for p in (ROOT / "gleam_host").rglob("*.py") if p.name != "__main__.py")
    code = (
        f"import importlib, sys\nfor m in {modules!r}: importlib.import_module(m)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'gleam_node'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
