"""The package's layering: no import cycle between formjax's modules (static, from the AST).

Function-level imports count too: a cycle hidden inside a function still ties two modules
together. The package ``formjax/__init__.py`` is left out (its namespace is lazy).
"""

import ast
import pathlib

import formjax

ROOT = pathlib.Path(formjax.__file__).resolve().parent


def _modules():
    mods = {}
    for path in ROOT.rglob("*.py"):
        parts = ("formjax", *path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def _imports(name, path, mods):
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.update(c for c in [target] + [f"{target}.{a.name}" for a in node.names])
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m in mods and m not in (name, "formjax")}


def _cycles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_sees_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_import_graph_has_no_cycle():
    mods = _modules()
    graph = {name: _imports(name, path, mods) for name, path in mods.items()}
    assert "formjax.engine" in graph["formjax.montecarlo"]  # the parser sees imports
    assert _cycles(graph) == []


#: the layers of README's "How the code is laid out", lowest first: a module imports only
#: from its own layer and the layers below it (function-level imports included)
LAYERS = {
    "problem": (
        "model graph stability dynamics sampling simulate examples nonlinearities formations "
        "adaptive"
    ),
    "theory": (
        "theorem1 synthesis_lmis synthesis_checks synthesis synthesis_autodiff certificates "
        "design_sprocedure design_continuation design validity"
    ),
    "simulation": (
        "runge_kutta metrics spread engine network_kernel adaptive_engine uncertainty_model "
        "uncertainty_loops uncertainty"
    ),
    "studies": "resources store cluster chunks montecarlo sweeps statistics protocols",
    "tuning": "tuning_objectives tuning_heldout tuning",
    "front ends": "scenario scenario_sweeps cli plotting",
}

#: ``plotting`` is imported by results' ``.plot()`` methods inside the method (matplotlib is
#: loaded only when a figure is drawn), from every layer; it reads results only, so its
#: own imports stay in the layers up to the simulation
PLOT_READS_UP_TO = "simulation"


def _layer_of(name):
    """Layer index of a formjax module (its top-level part), None for private ones."""
    top = name.split(".")[1]
    if top.startswith("_"):
        return None
    for i, mods in enumerate(LAYERS.values()):
        if top in mods.split():
            return i
    raise AssertionError(f"{name} is in no layer of LAYERS (add it, and to the README)")


def test_modules_import_only_from_their_layer_and_below():
    mods = _modules()
    upward = []
    for name, path in mods.items():
        if name == "formjax":
            continue
        mine = _layer_of(name)
        if name.startswith("formjax.plotting"):
            mine = list(LAYERS).index(PLOT_READS_UP_TO)
        for dep in _imports(name, path, mods):
            theirs = _layer_of(dep)
            if dep.startswith("formjax.plotting") and not _top_level_import(path, dep):
                continue  # a .plot() method's lazy import
            if mine is not None and theirs is not None and theirs > mine:
                upward.append(f"{name} -> {dep}")
    assert sorted(upward) == []


def _top_level_import(path, dep):
    """Whether module ``path`` imports ``dep`` (a formjax.plotting module) at module level."""
    tail = dep.split(".", 1)[1]
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.endswith(tail):
            return True
        if isinstance(node, ast.ImportFrom) and node.module == "plotting":
            return True
    return False


def test_readme_names_every_layer_module():
    readme = (ROOT.parent / "README.md").read_text()
    section = readme.split("## How the code is laid out", 1)[1].split("\n## ", 1)[0]
    for mods in LAYERS.values():
        for m in mods.split():
            assert f"`{m}" in section, m
