"""The package's internal import graph: circles, upward imports, private names imported across modules.

    .venv/bin/python scripts/import_graph.py            # counts and every finding
    .venv/bin/python scripts/import_graph.py --counts   # one line of counts

It reads the source with `ast` (nothing is imported), so it sees imports inside functions too: those run
later but still make a module depend on another, and a circle hidden in a function is still a circle.
The layers are `LAYERS` below (docs/design.md says why); tests/test_import_graph.py fails on a finding that
is not on its allow-list.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "ervla"
SRC = Path(__file__).resolve().parents[1] / "src"

# Layer of each room of the package (a top-level module or subpackage), lowest first. A module may import
# its own layer or lower ones, never a higher one. Rooms not listed are an error (a new room needs a layer).
LAYERS: dict[str, int] = {
    # 0 foundation: pure utilities with no knowledge of robots, models or commands
    "ervla": 0,
    "ervla.io_utils": 0,
    "ervla.geometry": 0,
    "ervla.overrides": 0,
    "ervla.hub": 0,
    "ervla.paths": 0,
    "ervla.integrity": 0,
    "ervla.locks": 0,
    "ervla.untrusted": 0,  # hostile text made inert: bounded quotes, bounded YAML, JSON inside HTML
    "ervla.progress": 0,  # progress bars only on a terminal
    "ervla.threads": 0,  # torch intra-op threads of an inference process (eval, serve)
    "ervla.stats": 0,
    # 1 the one in-memory episode format, its readers/writers, corpora and normalization
    "ervla.data": 1,
    # 2 producers and consumers of episodes that know nothing of policies: annotation, the simulator, models
    "ervla.annotate": 2,
    "ervla.viz": 2,  # pictures (captions, legends, colours) and the HTML viewer: data and annotations shown
    "ervla.envs": 2,  # simulated environments with their experts and recording (tabletop: the embedded one)
    "ervla.model": 2,
    # 3 a trained model as a policy, and the trainer that makes one
    "ervla.policy": 3,
    "ervla.train": 3,
    "ervla.vlm": 3,  # a trainer of the VLM alone (the trainer's optimizer groups and schedule)
    # 4 what runs a policy: closed-loop evaluation, the policy server
    "ervla.eval": 4,
    "ervla.serve": 4,
    # 5 workflows that compose the layers below: the demo and the studies (ervla.experiments), package-data
    # tools
    "ervla.experiments": 5,
    "ervla.specs": 5,
    # 6 commands: parse arguments and dispatch; nothing imports them but other commands. ervla.cli is the
    # package of the command table (ervla.cli.commands) and its parsing and dispatch (ervla.cli.app)
    "ervla.cli": 6,
    "ervla.__main__": 6,
}
COMMAND_LAYER = 6  # a module named `cli` (or `*_cli`) inside any room is a command: it sits in this layer

# Inside ervla.model (one room, layer 2) a folder per model family: the VLM side that every family shares
# knows no action model, and no family imports another, so a new family is one folder and one registry line.
# What the families share (base.py's ActionModel, config.py's ERVLAConfig, registry.py) sits at
# ervla.model's own level and may import any folder.
MODEL_VLM = "ervla.model.vlm"
MODEL_FAMILIES = ("ervla.model.ervla", "ervla.model.ar_fast")


@dataclass(frozen=True)
class Import:
    """One imported name (or module) of one import statement."""

    src: str  # the importing module, dotted
    dst: str  # the imported module, dotted (a `from m import sub` of a submodule names the submodule)
    name: str | None  # the imported name for `from m import name`; None for `import m`
    line: int  # line of the statement in src
    in_function: bool  # inside a function body (runs on call, not at import)
    type_only: bool  # under `if TYPE_CHECKING:` (never runs, but the importer still depends on dst)


def modules(src: Path = SRC) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package (a package is its __init__)."""
    out = {}
    for p in sorted((src / PACKAGE).rglob("*.py")):
        parts = list(p.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _walk(node: ast.AST, in_function: bool = False) -> Iterator[tuple[ast.AST, bool]]:
    for child in ast.iter_child_nodes(node):
        yield child, in_function
        inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        yield from _walk(child, inner)


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports(mods: dict[str, Path] | None = None) -> list[Import]:
    """Every import of a package module by a package module, `if TYPE_CHECKING:` blocks included."""
    mods = modules() if mods is None else mods
    out: list[Import] = []
    for mod, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        typing_only: set[int] = set()
        for node in ast.walk(tree):
            if _is_type_checking(node):
                typing_only |= {id(n) for n in ast.walk(node)}
        is_pkg = path.name == "__init__.py"
        for node, in_fn in _walk(tree):
            t = id(node) in typing_only
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name == PACKAGE or a.name.startswith(PACKAGE + "."):
                        out.append(Import(mod, a.name, None, node.lineno, in_fn, t))
            elif isinstance(node, ast.ImportFrom):
                base = _absolute(mod, is_pkg, node)
                if base is None or not (base == PACKAGE or base.startswith(PACKAGE + ".")):
                    continue
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    dst = sub if sub in mods else base
                    out.append(Import(mod, dst, a.name, node.lineno, in_fn, t))
    return out


def _absolute(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    parts = mod.split(".") if is_pkg else mod.split(".")[:-1]
    parts = parts[: len(parts) - (node.level - 1)]
    return ".".join([*parts, node.module] if node.module else parts)


def room(mod: str) -> str:
    """The top-level module or subpackage a module lives in (`ervla.data.corpus` -> `ervla.data`)."""
    parts = mod.split(".")
    return ".".join(parts[:2])


def layer(mod: str) -> int:
    leaf = mod.split(".")[-1]
    if leaf == "cli" or leaf.endswith("_cli"):
        return COMMAND_LAYER
    r = room(mod)
    if r not in LAYERS:
        raise KeyError(f"{mod}: its room {r} has no layer; add it to LAYERS in scripts/import_graph.py")
    return LAYERS[r]


def edges(imps: list[Import]) -> dict[str, set[str]]:
    g: dict[str, set[str]] = {}
    for i in imps:
        if i.src != i.dst:
            g.setdefault(i.src, set()).add(i.dst)
    return g


def circles(imps: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted, largest first."""
    g = edges(imps)
    nodes = sorted(set(g) | {d for ds in g.values() for d in ds})
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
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

    for v in nodes:
        if v not in index:
            visit(v)
    return sorted(out, key=lambda c: (-len(c), c))


def upward(imps: list[Import]) -> list[Import]:
    """Imports of a module in a higher layer than the importer's (one per src -> dst pair)."""
    seen: dict[tuple[str, str], Import] = {}
    for i in imps:
        if layer(i.dst) > layer(i.src):
            seen.setdefault((i.src, i.dst), i)
    return list(seen.values())


def private(imps: list[Import]) -> list[Import]:
    """`from m import _name` by a module other than m (and not m's own package __init__)."""
    out = []
    for i in imps:
        if i.name is None or not i.name.startswith("_") or i.name.startswith("__"):
            continue
        if i.dst == i.src or i.dst.startswith(i.src + "."):
            continue
        out.append(i)
    return out


def _model_folder(mod: str) -> str | None:
    for folder in (MODEL_VLM, *MODEL_FAMILIES):
        if mod == folder or mod.startswith(folder + "."):
            return folder
    return None


def crossings(imps: list[Import]) -> list[Import]:
    """Imports across ervla.model's folders (one per src -> dst pair): the VLM side importing any other part
    of ervla.model (its package __init__ included: that loads the families), a family importing another."""
    seen: dict[tuple[str, str], Import] = {}
    for i in imps:
        src, dst = _model_folder(i.src), _model_folder(i.dst)
        if src is None or src == dst or not (i.dst == "ervla.model" or i.dst.startswith("ervla.model.")):
            continue
        if src == MODEL_VLM or (src in MODEL_FAMILIES and dst in MODEL_FAMILIES):
            seen.setdefault((i.src, i.dst), i)
    return list(seen.values())


def report(imps: list[Import]) -> dict[str, object]:
    return {
        "imports": len(imps),
        "in_functions": sum(i.in_function for i in imps),
        "statements": len({(i.src, i.line) for i in imps}),
        "statements_in_functions": len({(i.src, i.line) for i in imps if i.in_function}),
        "circles": circles(imps),
        "upward": upward(imps),
        "private": private(imps),
        "crossings": crossings(imps),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", action="store_true", help="print one line of counts only")
    ap.add_argument("--src", type=Path, default=SRC, help="the folder that holds the package")
    a = ap.parse_args(argv)
    r = report(imports(modules(a.src)))
    circ, up, priv, cross = r["circles"], r["upward"], r["private"], r["crossings"]
    counts = (
        f"circles {len(circ)} (modules in them {sum(len(c) for c in circ)}), upward {len(up)}, "
        f"private {len(priv)}, model folders crossed {len(cross)}, "
        f"internal import statements {r['statements']} "
        f"({r['statements_in_functions']} inside functions), imported names {r['imports']} "
        f"({r['in_functions']} inside functions)"
    )
    if not a.counts:
        for c in circ:
            print("circle:", " <-> ".join(c))
        for i in up:
            print(f"upward: {i.src} (layer {layer(i.src)}) -> {i.dst} (layer {layer(i.dst)}), line {i.line}")
        for i in priv:
            print(f"private: {i.src} imports {i.dst}.{i.name}, line {i.line}")
        for i in cross:
            print(f"model folders crossed: {i.src} -> {i.dst}, line {i.line}")
    print(counts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
