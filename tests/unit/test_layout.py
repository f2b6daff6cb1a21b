"""The tree shows the pipeline: no import circles, and the stages import only downwards.

capture -> pose -> sampling -> mapping -> outputs; the node itself (runtime, cli, ...) and the
synthetic scene may import any stage, no stage imports them. Lazy imports inside functions count.
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
STAGES = ("capture", "pose", "sampling", "mapping", "outputs")
PACKAGES = ("gleam_node", "gleam_host", "gleam_demo", "protocol")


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
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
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
