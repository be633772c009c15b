"""Layers without circles (issue #35): a ratchet on the package's internal imports.

Target layering, lowest first (an import may point only to the same or a lower layer)::

    core < catalog < sim | control | models < metrics < experiment < report | analysis < cli

Every ``.py`` file under ``ddbench/`` and ``baselines/`` is parsed with :mod:`ast` (nothing is imported).
Every internal import is an edge importer -> imported module, wherever it stands: at module level, in a
class body, under ``if TYPE_CHECKING:`` or inside a function or method (an import inside a function is
still a dependency; it only hides it). ``from x import y`` points to the submodule ``x.y`` when there is
one, else to ``x``; relative imports are resolved. A parent package that Python runs on the way
(``ddbench/models/ddpm/__init__.py`` for ``ddbench.models.ddpm.unet``) is an edge too when its
``__init__`` imports anything (an empty one is no dependency) and it is not a package of the importer
itself (which Python has started already).

**Function-level imports** are allowed only for the optional heavy dependencies in
:data:`FUNCTION_LEVEL_ALLOWED`; any other import inside a function fails the test (it hides a dependency or
defers a cost the module should state).

Two kinds of violation are measured: an **upward edge** (the importer's layer is below the imported
module's) and a **cycle** (a strongly connected component of more than one module over all edges).
The ones that exist today are debts listed in ``tests/unit/layer_debts.toml``. This test fails on a violation
that is not listed and on a listed debt that no longer exists, so the list can only shrink and stays exact.

``python tests/unit/test_layers.py`` prints the counts and every debt; ``--prune`` rewrites the debt file
keeping only debts that still exist (shrunk cycles replace the cycle they came from); it never adds one.
"""

from __future__ import annotations

import ast
import sys
import tomllib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("ddbench", "baselines")
DEBTS = Path(__file__).resolve().with_name("layer_debts.toml")

#: third-party packages a function may import (optional extras or heavy, rarely used): nothing else
FUNCTION_LEVEL_ALLOWED = ("ray", "optuna", "plotly")

#: layers, lowest first; layers of equal rank may import each other
RANK: dict[str, int] = {
    "core": 0,
    "catalog": 1,
    "sim": 2, "control": 2, "models": 2,
    "metrics": 3,
    "experiment": 4,
    "report": 5, "analysis": 5,
    "cli": 6,
}

#: modules matched exactly (a package root would otherwise swallow every module below it)
EXACT: dict[str, str] = {
    "ddbench": "core",   # __init__: GRAVITY and the conventions, nothing else
}

#: module-name prefix -> layer; a prefix matches the module itself and every module below it, the
#: longest prefix wins. A module no prefix matches fails the test: a new top-level module or folder
#: must be placed here. Placed by what the module does, not by the folder it sits in today.
LAYER_OF: dict[str, str] = {
    # --- core: shared types, formats and infrastructure with no knowledge of any named thing
    "ddbench.types": "core",
    "ddbench.config": "core",
    "ddbench.errors": "core",
    "ddbench.registry": "core",
    "ddbench.plugins": "core",       # a component's distribution and source hash (registry, provenance)
    "ddbench.signature": "core",     # construct a registered component with the kwargs it accepts
    "ddbench.io": "core",
    "ddbench.provenance": "core",
    "ddbench.device": "core",        # cpu | cuda | auto
    "ddbench.progress": "core",      # one-line progress records
    "ddbench.sim.rng": "core",       # per-trial random streams (the brief's "rng")
    "ddbench.accel.build": "core",   # compile a C source once per machine, load it with ctypes (sim + models)
    "ddbench.accel.gcpause": "core",  # pause the cyclic GC over a hot loop (training and flight loops)
    # the flight-log format, the residual H (eq. 3), the windows models train on, real-log importers:
    # formats and their readers, used by every layer above
    "ddbench.data": "core",
    # --- catalog: what can be named (trajectories, winds, vehicles, scenarios, definitions)
    "ddbench.catalog": "catalog",
    "ddbench.definitions": "catalog",
    "ddbench.trajectories": "catalog",
    "ddbench.sim.vehicle": "catalog",
    "ddbench.sim.scenario": "catalog",
    "ddbench.sim.wind": "catalog",
    "ddbench.sim.wind_model": "catalog",  # the wind interface both of them build on
    "ddbench.sim.regimes": "catalog",  # the Markov-chain regime wind, one of the named winds of sim.wind
    # --- sim, control, models: the simulator, the controllers, the residual models and what serves them
    "ddbench.sim": "sim",
    "ddbench.control": "control",
    "ddbench.models": "models",
    "ddbench.accel": "models",       # the compiled DDPM paths (U-Net, sampler, training tape, flat Adam)
    "ddbench.testing": "models",     # the residual-model contract as checks, and its synthetic data
    "baselines": "models",           # GP, SN-DNN, GPT models; the L1 controller
    # --- metrics: every RMSE, CI, τ, dip and crash-rate interval (ddbench.metrics, issue 35 item 3); experiment,
    # report and analysis call it. Its error norms (metrics.errors: pure numpy) are also a model's validation
    # score during training, so they sit with core, below the models.
    "ddbench.metrics": "metrics",
    "ddbench.metrics.errors": "core",
    # --- experiment: tasks, the matrix, executors, the store, training, tuning, pipelines
    "ddbench.eval": "experiment",
    "ddbench.train": "experiment",
    "ddbench.tune": "experiment",
    "ddbench.resumable": "experiment",
    "ddbench.cache_transfer": "experiment",  # `cache export/import`: the artefact cache to another machine  # resumable pipeline stages of `reproduce` (not the simulator's sim/stage.py)
    "ddbench.reproduce": "cli",  # an entry point like the CLI (`make reproduce`): it drives experiment, report and analysis
    "ddbench.benchmarks": "experiment",  # `ddbench bench`: every speed measurement (suite, harness, scripts)
    "ddbench.data.collect": "experiment",  # flies the PID over a collect spec (eval.closed_loop)
    "ddbench.data.importers": "experiment",  # `data import`: real logs in, against a vehicle of the catalog
    # --- report, analysis
    "ddbench.report": "report",
    "ddbench.data.summary": "report",  # `ddbench data show`: statistics and plots of a log folder
    "ddbench.trajectories.figures": "report",  # pictures of the trajectories for docs/
    "ddbench.analysis": "analysis",
    # --- cli
    "ddbench.cli": "cli",
}


@dataclass
class Graph:
    modules: dict[str, Path]
    #: (importer, imported) -> {(lineno, kind)}, kind "top" or "function"
    edges: dict[tuple[str, str], set[tuple[int, str]]] = field(default_factory=lambda: defaultdict(set))
    function_imports: int = 0   # import statements inside a function or method naming an internal module
    #: (module, line, imported name) of every import inside a function, third-party ones included
    function_sites: list[tuple[str, int, str]] = field(default_factory=list)

    def kinds(self, edge: tuple[str, str]) -> set[str]:
        return {k for _, k in self.edges[edge]}


def find_modules(root: Path, packages: tuple[str, ...]) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package ``__init__``)."""
    mods: dict[str, tuple[Path, bool]] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            mods[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return mods


def import_sites(tree: ast.AST, package: str, in_function: bool = False):
    """Yield (statement, absolute names it imports, inside a function?) for every import in ``tree``.

    ``package`` is the package relative imports start from. ``from x import y`` yields ``x.y``, which
    :func:`build_graph` resolves to the submodule when there is one, else to ``x``."""
    for child in ast.iter_child_nodes(tree):
        if isinstance(child, ast.Import):
            yield child, [alias.name for alias in child.names], in_function
        elif isinstance(child, ast.ImportFrom):
            source = child.module or ""
            if child.level:
                base = package.split(".") if package else []
                if child.level - 1 > len(base):
                    continue   # beyond the top package: not ours
                base = base[: len(base) - (child.level - 1)]
                source = ".".join(base + ([child.module] if child.module else []))
            yield child, [source if a.name == "*" else f"{source}.{a.name}" for a in child.names], in_function
        yield from import_sites(child, package, in_function or isinstance(
            child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))


def build_graph(root: Path = REPO, packages: tuple[str, ...] = PACKAGES) -> Graph:
    mods = find_modules(root, packages)
    graph = Graph({m: p for m, (p, _) in mods.items()})

    def resolve(name: str) -> str | None:
        """The longest internal module that ``name`` starts with (``pkg.mod.attr`` -> ``pkg.mod``)."""
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    trees = {mod: ast.parse(path.read_text(encoding="utf-8"), filename=str(path)) for mod, (path, _) in mods.items()}
    importing_init = {m for m, (_, is_pkg) in mods.items() if is_pkg and any(
        isinstance(n, (ast.Import, ast.ImportFrom)) for n in ast.walk(trees[m]))}

    def parents(target: str, importer: str) -> list[str]:
        """The packages Python runs on the way to ``target`` that import something and that the importer
        does not sit in."""
        out, name = [], target.rpartition(".")[0]
        while name:
            if name in importing_init and not (importer == name or importer.startswith(name + ".")):
                out.append(name)
            name = name.rpartition(".")[0]
        return out

    for mod, (path, is_pkg) in mods.items():
        for node, names, in_function in import_sites(trees[mod], mod if is_pkg else mod.rpartition(".")[0]):
            targets = {t for t in map(resolve, names) if t is not None and t != mod}
            targets |= {p for t in targets for p in parents(t, mod)}
            for target in targets:
                graph.edges[(mod, target)].add((node.lineno, "function" if in_function else "top"))
            graph.function_imports += bool(targets) and in_function
            if in_function:
                graph.function_sites += [(mod, node.lineno, n) for n in names]
    return graph


def layer_of(module: str, exact: dict[str, str] = EXACT, table: dict[str, str] = LAYER_OF) -> str | None:
    if module in exact:
        return exact[module]
    best = max((p for p in table if module == p or module.startswith(p + ".")), key=len, default=None)
    return table[best] if best is not None else None


def upward_edges(graph: Graph, exact: dict[str, str] = EXACT, table: dict[str, str] = LAYER_OF,
                 rank: dict[str, int] = RANK) -> set[tuple[str, str]]:
    out = set()
    for a, b in graph.edges:
        la, lb = layer_of(a, exact, table), layer_of(b, exact, table)
        if la is not None and lb is not None and rank[la] < rank[lb]:
            out.add((a, b))
    return out


def cycles(graph: Graph) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    succ: dict[str, list[str]] = defaultdict(list)
    for a, b in sorted(graph.edges):
        succ[a].append(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[frozenset[str]] = []
    counter = 0
    for start in sorted(graph.modules):
        if start in index:
            continue
        work = [(start, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on_stack.add(v)
            for j in range(i, len(succ[v])):
                w = succ[v][j]
                if w not in index:
                    work.append((v, j + 1))
                    work.append((w, 0))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(frozenset(comp))
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[v])
    return found


def fmt_edge(edge: tuple[str, str]) -> str:
    return f"{edge[0]} -> {edge[1]}"


def parse_edge(text: str) -> tuple[str, str]:
    a, _, b = text.partition("->")
    return a.strip(), b.strip()


def load_debts(path: Path = DEBTS) -> tuple[set[tuple[str, str]], list[frozenset[str]]]:
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    return {parse_edge(e) for e in data.get("upward", [])}, [frozenset(c) for c in data.get("cycles", [])]


def where(graph: Graph, edge: tuple[str, str]) -> str:
    path = graph.modules[edge[0]].relative_to(REPO) if graph.modules[edge[0]].is_relative_to(REPO) \
        else graph.modules[edge[0]]
    sites = ", ".join(f"{path}:{line} ({kind})" for line, kind in sorted(graph.edges[edge]))
    return f"{fmt_edge(edge)}   [{layer_of(edge[0])} -> {layer_of(edge[1])}; {sites}]"


def summary(graph: Graph, up: set, cyc: list) -> str:
    function_only = sum(1 for e in graph.edges if graph.kinds(e) == {"function"})
    largest = max((len(c) for c in cyc), default=0)
    return (f"layers: {len(graph.modules)} modules, {len(graph.edges)} internal import edges "
            f"({function_only} only inside functions), {graph.function_imports} function-level internal "
            f"imports, {len(up)} upward edges, {len(cyc)} cycles (largest: {largest} modules)")


def render_debts(up: set[tuple[str, str]], cyc: list[frozenset[str]]) -> str:
    lines = [
        "# Known layering debts of ddbench (issue #35), checked by tests/unit/test_layers.py.",
        "#",
        "# upward: an import from a lower layer to a higher one (\"importer -> imported\"; the layers and",
        "#   the module -> layer table are in tests/unit/test_layers.py). cycles: each strongly connected",
        "#   component of more than one module over all internal imports (function-level ones included).",
        "#",
        "# This list may only SHRINK. The test fails on any upward edge or cycle not listed here, and on a",
        "# listed one that no longer exists: when you remove a debt, remove its line (`python",
        "# tests/unit/test_layers.py --prune` does it). Never add a line to make a new violation pass.",
        "",
        "upward = [",
        *[f'  "{fmt_edge(e)}",' for e in sorted(up)],
        "]",
        "",
        "cycles = [",
    ]
    for comp in sorted(cyc, key=lambda c: (-len(c), sorted(c))):
        lines.append("  [")
        lines.extend(f'    "{m}",' for m in sorted(comp))
        lines.append("  ],")
    lines.append("]")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- tests


def test_layers_ratchet():
    graph = build_graph()
    unmapped = sorted(m for m in graph.modules if layer_of(m) is None)
    assert not unmapped, ("modules with no layer (add them to LAYER_OF in tests/unit/test_layers.py):\n  "
                          + "\n  ".join(unmapped))
    up, cyc = upward_edges(graph), cycles(graph)
    print("\n" + summary(graph, up, cyc))

    known_up, known_cyc = load_debts()
    problems = []
    new_up = sorted(up - known_up)
    if new_up:
        problems.append("upward imports not in tests/unit/layer_debts.toml (a lower layer importing a higher "
                        "one; move the code or invert the dependency):\n  "
                        + "\n  ".join(where(graph, e) for e in new_up))
    new_cyc = [c for c in cyc if c not in known_cyc]
    for c in new_cyc:
        grown = [k for k in known_cyc if k < c]
        shrunk = [k for k in known_cyc if c < k]
        what = ("a cycle that shrank from a listed one: replace that entry with this one" if shrunk
                else "a listed cycle grew into this one" if grown else "a new import cycle")
        inner = sorted(e for e in graph.edges if e[0] in c and e[1] in c)
        problems.append(f"{what} ({len(c)} modules):\n  " + "\n  ".join(sorted(c))
                        + "\n  edges inside it:\n    " + "\n    ".join(fmt_edge(e) for e in inner))
    gone_up = sorted(known_up - up)
    if gone_up:
        problems.append("listed upward debts that no longer exist (delete them from tests/unit/layer_debts.toml):"
                        "\n  " + "\n  ".join(fmt_edge(e) for e in gone_up))
    gone_cyc = [k for k in known_cyc if k not in cyc]
    for k in gone_cyc:
        problems.append("listed cycle that no longer exists as such (delete or replace it in "
                        "tests/unit/layer_debts.toml):\n  " + "\n  ".join(sorted(k)))
    assert not problems, "\n\n".join(problems)


def test_functions_import_only_the_optional_heavy_dependencies():
    """Issue 35 item 1: every import stands at module level, except ray, optuna and plotly."""
    graph = build_graph()
    hidden = sorted(f"{m}:{line}: {name}" for m, line, name in graph.function_sites
                    if name.split(".")[0] not in FUNCTION_LEVEL_ALLOWED)
    assert not hidden, ("imports inside functions (move them to module level; only "
                        f"{', '.join(FUNCTION_LEVEL_ALLOWED)} may be imported inside one):\n  " + "\n  ".join(hidden))


def test_checker_finds_a_hidden_upward_import_and_a_cycle(tmp_path):
    pkg = tmp_path / "fake"
    pkg.mkdir()
    (pkg / "low.py").write_text("import os\n\n\ndef helper():\n"
                                "    from fake.high import run\n    return run\n")
    (pkg / "mid.py").write_text("from . import high\n")
    (pkg / "high.py").write_text("import fake.mid\n\n\ndef run():\n    return fake.mid\n")
    table = {"fake.low": "core", "fake.mid": "experiment", "fake.high": "experiment"}

    graph = build_graph(tmp_path, ("fake",))
    assert set(graph.edges) == {("fake.low", "fake.high"), ("fake.mid", "fake.high"),
                                ("fake.high", "fake.mid")}
    assert graph.kinds(("fake.low", "fake.high")) == {"function"}
    assert graph.function_imports == 1
    assert upward_edges(graph, {}, table) == {("fake.low", "fake.high")}
    assert cycles(graph) == [frozenset({"fake.mid", "fake.high"})]
    assert layer_of("fake.other", {}, table) is None          # an unplaced module is reported
    assert layer_of("fake.low.deeper", {}, table) == "core"   # a prefix covers what lies below it


if __name__ == "__main__":
    g = build_graph()
    missing = sorted(m for m in g.modules if layer_of(m) is None)
    if missing:
        sys.exit("unmapped modules: " + ", ".join(missing))
    u, c = upward_edges(g), cycles(g)
    print(summary(g, u, c))
    if "--prune" in sys.argv[1:]:
        ku, kc = load_debts()
        keep_c = [x for x in c if any(x <= k for k in kc)]
        DEBTS.write_text(render_debts(u & ku, keep_c), encoding="utf-8")
        print(f"rewrote {DEBTS} (kept {len(u & ku)} upward edges, {len(keep_c)} cycles)")
    else:
        print("\nupward edges:")
        for e in sorted(u):
            print("  " + where(g, e))
        print("\ncycles:")
        for x in sorted(c, key=len, reverse=True):
            print(f"  {len(x)}: " + ", ".join(sorted(x)))


def test_a_parent_package_that_imports_is_an_edge_and_an_empty_one_is_not(tmp_path):
    """``import fake.full.a`` runs ``fake/full/__init__.py`` first: when that file imports something, the
    importer depends on it too (the DDPM package's re-exports once made such a loop); an empty one does not."""
    pkg = tmp_path / "fake"
    for sub, init in (("full", "from fake.full.b import y\n"), ("empty", '"""docstring only"""\n')):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text(init)
        (pkg / sub / "a.py").write_text("x = 1\n")
        (pkg / sub / "b.py").write_text("y = 2\n")
    (pkg / "__init__.py").write_text("")
    (pkg / "user.py").write_text("import fake.full.a\nimport fake.empty.a\n")
    graph = build_graph(tmp_path, ("fake",))
    assert {t for (m, t) in graph.edges if m == "fake.user"} == {"fake.full.a", "fake.full", "fake.empty.a"}
    assert ("fake.full.a", "fake.full") not in graph.edges       # a module of the package: already started
