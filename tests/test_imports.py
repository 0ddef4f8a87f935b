"""No import cycles among the project's modules or its packages: every ``import`` and ``from ...
import`` of every module (at the top or inside a function: a lazy import that only hides a cycle
still couples the two modules) is an edge; the graph of the modules has no cycle, and neither has
the graph of the packages (``a -> b`` when a module of ``a`` imports one of ``b``), whose edges
all go down the layers ``qcp_envs < qcp_agents < baselines < eval, train < benchmarks``."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("qcp_envs", "qcp_agents", "baselines", "eval", "train", "benchmarks")
#: each package imports only those of the layers below its own (the peers of one layer: no cycle)
LAYERS = (("qcp_envs",), ("qcp_agents",), ("baselines",), ("eval", "train"), ("benchmarks",))


def project_modules(root: pathlib.Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, pathlib.Path]:
    modules = {}
    for package in packages:
        for path in (root / package).rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def import_graph(modules: dict[str, pathlib.Path]) -> dict[str, set[str]]:
    """module -> the project modules it imports (a name is resolved to its longest module prefix)."""
    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in modules.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                deps.update(resolve(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[:len(here) - node.level + 1] + [node.module or ""]).strip(".") if node.level \
                    else node.module
                deps.update(resolve(f"{base}.{alias.name}") for alias in node.names)
        graph[name] = deps - {None, name}
    return graph


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """package -> the other packages its modules import."""
    packages: dict[str, set[str]] = {}
    for module, deps in graph.items():
        package = module.split(".")[0]
        packages.setdefault(package, set()).update(d.split(".")[0] for d in deps)
    return {package: deps - {package} for package, deps in packages.items()}


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``"a.x -> b.y"`` for each import of a module of a higher or unlisted layer."""
    layer = {package: i for i, peers in enumerate(LAYERS) for package in peers}
    return sorted(f"{module} -> {dep}" for module, deps in graph.items() for dep in deps
                  if layer.get(dep.split(".")[0], len(LAYERS)) > layer.get(module.split(".")[0], -1))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_packages_import_no_cycle():
    modules = project_modules()
    assert {"qcp_envs.team_env", "qcp_agents.uct", "eval.claims", "benchmarks.failure_bench"} <= set(modules)
    assert cycles(import_graph(modules)) == []


def test_the_packages_import_down_their_layers_only():
    graph = import_graph(project_modules())
    assert set(package_graph(graph)) == {p for peers in LAYERS for p in peers} == set(PACKAGES)
    assert cycles(package_graph(graph)) == []
    assert upward_imports(graph) == []


def test_the_walk_sees_a_cycle_a_lazy_import_hides(tmp_path):
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "one.py").write_text("from pkg.two import X\n")
    (package / "two.py").write_text("X = 1\n\ndef f():\n    from . import one\n    return one\n")
    modules = {"pkg": package / "__init__.py", "pkg.one": package / "one.py", "pkg.two": package / "two.py"}
    graph = import_graph(modules)
    assert graph["pkg.one"] == {"pkg.two"} and graph["pkg.two"] == {"pkg.one"}
    assert cycles(graph) == [["pkg.one", "pkg.two"]]


def test_the_package_walk_sees_a_cycle_no_module_cycle_shows(tmp_path):
    """The back door of issue 37, as files: a game package's check that imports the agents inside
    a function, whose package imports the planners, which import the games. The modules' graph
    has no cycle; the packages' graph has one, and the import goes up the layers."""
    files = {"qcp_envs/__init__.py": "", "qcp_envs/core.py": "X = 1\n",
             "qcp_envs/testing.py": "def check_game(env_id):\n    import baselines\n    return baselines.make_agent\n",
             "qcp_agents/__init__.py": "", "qcp_agents/planner.py": "from qcp_envs.core import X\n",
             "baselines/__init__.py": "from qcp_agents.planner import X\n"}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(project_modules(tmp_path, ("qcp_envs", "qcp_agents", "baselines")))
    assert graph["qcp_envs.testing"] == {"baselines"} and graph["baselines"] == {"qcp_agents.planner"}
    assert cycles(graph) == []
    assert package_graph(graph) == {"qcp_envs": {"baselines"}, "baselines": {"qcp_agents"}, "qcp_agents": {"qcp_envs"}}
    assert cycles(package_graph(graph)) == [["baselines", "qcp_agents", "qcp_envs"]]
    assert upward_imports(graph) == ["qcp_envs.testing -> baselines"]
