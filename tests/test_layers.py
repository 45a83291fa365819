"""The package's layers: no import cycle (counting imports inside functions), and the live
path (`run` on a stream) loads nothing of the offline lab, the agent, the detector zoo or
torch."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "edge_buffet"
#: what a run on the device must not load
OFFLINE = ("edge_buffet.lab", "edge_buffet.rl", "edge_buffet.zoo")
#: the layers, bottom up: a module imports (anywhere in it) only its own layer and those below
LAYERS = ("core", "data", "detectors", "stream", "lab", "rl", "zoo")
#: layers that do not import each other although they share a rank
PEERS = {("rl", "zoo"), ("zoo", "rl")}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, anywhere in it (functions too)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package
                    for _ in range(node.level - 1):
                        up = up.rpartition(".")[0]
                    base = f"{up}.{base}" if base else up
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for name in names:
                target = resolve(name) if name.startswith("edge_buffet") else None
                if target and target != mod:
                    edges[mod].add(target)
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(edges) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_in_the_package():
    mods = _modules()
    edges = _imports(mods)
    assert len(mods) > 40 and edges["edge_buffet.lab.env"]  # the graph is read
    assert "edge_buffet.core.timeline" in edges["edge_buffet.lab.env"]
    assert _cycles(edges) == []


def _layer_breaches(edges: dict[str, set[str]]) -> list[str]:
    def rank(module: str) -> int | None:
        parts = module.split(".")
        return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None

    out = []
    for mod in sorted(edges):
        for target in sorted(edges[mod]):
            a, b = rank(mod), rank(target)
            layer_a, layer_b = mod.split(".")[1:2], target.split(".")[1:2]
            if a is None:
                continue  # the CLI and the package root sit above every layer
            if b is None or b > a or (tuple(layer_a + layer_b) in PEERS):
                out.append(f"{mod} -> {target}")
    return out


def test_the_layer_check_finds_an_upward_import():
    edges = {"edge_buffet.core.x": {"edge_buffet.stream.y"}, "edge_buffet.stream.y": set()}
    assert _layer_breaches(edges) == ["edge_buffet.core.x -> edge_buffet.stream.y"]
    assert _layer_breaches({"edge_buffet.lab.a": {"edge_buffet.core.b"}}) == []
    assert _layer_breaches({"edge_buffet.rl.a": {"edge_buffet.cli"}}) == [
        "edge_buffet.rl.a -> edge_buffet.cli"
    ]


def test_each_layer_imports_only_those_below_it():
    """core < data < detectors < stream < lab < rl, zoo: the live path (stream) imports
    nothing of the lab, the agent or the zoo, and nothing below it imports the live path,
    even inside a function."""
    edges = _imports(_modules())
    assert {m.split(".")[1] for m in edges if m.count(".")} >= set(LAYERS)
    assert _layer_breaches(edges) == []


def test_a_live_run_loads_nothing_offline(tmp_path):
    """The bundled demo run (the live path's CLI, sources, buffet, policy, scheduler and
    sinks) in a fresh interpreter: no module of the lab, the agent, the detector zoo, the
    env, or torch is loaded."""
    code = (
        "import sys\n"
        "from edge_buffet.cli import main\n"
        f"rc = main(['run', '--frames', '3', '--out', {str(tmp_path / 'o')!r}, '--no-compare', "
        "'--quiet'])\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] == 'torch' or "
        f"m.startswith({OFFLINE!r}))\n"
        "print(rc, bad)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    ).stdout
    assert out.strip().splitlines()[-1] == "0 []", out
