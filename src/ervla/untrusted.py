"""Text from files and people we do not control, made inert: quoted in errors with a bounded prefix, read
from YAML with a bound on what aliases expand to, and embedded in HTML pages as data that cannot end or
swallow the page's scripts.

A dataset, a spec or a command-line value may be hostile (an `<img onerror=...>` camera name, CoT text
with `<!--<script>`, a billion-laughs YAML): each helper here bounds what such text can cost or do.
"""

from __future__ import annotations

import json
import reprlib
from typing import Any

import yaml

QUOTE_CHARS = 200  # characters of a user value an error message shows (the rest is counted, not shown)
YAML_ALIAS_NODES = 100_000  # nodes YAML aliases may add beyond those written (specs need none)


class YAMLLimitError(ValueError):
    """A YAML document whose aliases expand past `YAML_ALIAS_NODES` nodes, refer to themselves, or that
    nests deeper than the parser can follow (a billion-laughs alias bomb is one)."""


def quote(value: Any, limit: int = QUOTE_CHARS) -> str:
    """`value` as an error message shows it: its repr, cut to about `limit` characters, with the total
    size when cut. Containers are summarised without being rendered whole (an alias bomb renders to GB)."""
    if isinstance(value, str):
        if len(value) <= limit:
            return repr(value)
        return f"{value[:limit]!r}... ({len(value)} characters)"
    if isinstance(value, bytes | bytearray):
        shown = repr(bytes(value[:limit]))
        return shown if len(value) <= limit else f"{shown}... ({len(value)} bytes)"
    r = reprlib.Repr()  # bounded depth and width: the cost does not grow with the value
    r.maxlevel, r.maxstring, r.maxother, r.maxlong = 3, max(8, limit // 4), max(8, limit // 4), 40
    r.maxlist = r.maxtuple = r.maxdict = r.maxset = r.maxfrozenset = r.maxdeque = r.maxarray = 8
    text = r.repr(value)
    if len(text) > limit:
        text = text[:limit] + "..."
    if "..." in text and isinstance(value, list | tuple | dict | set):
        text += f" ({len(value)} items)"
    return text


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _expanded_nodes(root: yaml.Node, where: str) -> tuple[int, int]:
    """(nodes the document expands to, distinct nodes written); no recursion, each node visited once."""
    sizes: dict[int, int] = {}
    open_: set[int] = set()  # nodes whose subtree is being counted: meeting one again is a cycle
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, closing = stack.pop()
        k = id(node)
        if closing:
            open_.discard(k)
            sizes[k] = 1 + sum(sizes[id(c)] for c in _children(node))
            continue
        if k in sizes:
            continue
        if k in open_:
            raise YAMLLimitError(
                f"{where}: a YAML alias refers to the node that contains it (line "
                f"{node.start_mark.line + 1}); write the value out instead of the alias"
            )
        open_.add(k)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in sizes)
    return sizes[id(root)], len(sizes)


# libyaml when present: it caps nesting at 1000 levels in microseconds, where the pure-Python scanner is
# quadratic in nesting depth (5 s for 2000 '[') before Python's recursion limit stops it
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _BoundedLoader(_SAFE_LOADER):  # type: ignore[misc,valid-type]
    """SafeLoader that counts what aliases expand to before building any Python object."""

    where = "YAML"
    max_alias_nodes = YAML_ALIAS_NODES

    def construct_document(self, node: yaml.Node) -> Any:
        total, distinct = _expanded_nodes(node, self.where)
        if total - distinct > self.max_alias_nodes:
            raise YAMLLimitError(
                f"{self.where}: YAML aliases (*name) expand {distinct} written nodes to {_magnitude(total)}, "
                f"over the limit of {self.max_alias_nodes} added nodes (an alias bomb?); write the values "
                "out instead of aliasing them"
            )
        return super().construct_document(node)


def _magnitude(n: int) -> str:
    """A node count for a message: exact when short, else its order of magnitude (it can be 10^1000)."""
    return str(n) if n < 10**12 else f"about 10^{int(n.bit_length() * 0.30103)}"


def load_yaml(text: str, where: str, max_alias_nodes: int = YAML_ALIAS_NODES) -> Any:
    """`yaml.safe_load(text)` that refuses alias bombs, self-referring aliases and too-deep nesting
    (YAMLLimitError), and malformed YAML with a one-line ValueError naming `where` and the line."""
    loader = _BoundedLoader(text)
    loader.where, loader.max_alias_nodes = where, max_alias_nodes
    try:
        return loader.get_single_data()
    except RecursionError:
        raise YAMLLimitError(f"{where}: YAML nests deeper than the parser follows; flatten it") from None
    except yaml.MarkedYAMLError as e:
        if "nesting depth" in (e.problem or ""):  # libyaml's own bound on nesting
            raise YAMLLimitError(f"{where}: YAML nests deeper than the parser follows; flatten it") from None
        line = (
            f" at line {e.problem_mark.line + 1}, column {e.problem_mark.column + 1}"
            if e.problem_mark
            else ""
        )
        raise ValueError(f"{where}: not valid YAML: {(e.problem or e.context or '')[:120]}{line}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{where}: not valid YAML: {' '.join(str(e).split())[:120]}") from None
    finally:
        loader.dispose()


def json_for_html(value: Any) -> str:
    """JSON to put inside `<script type="application/json">`: `<`, `>` and `&` as \\u escapes (JSON means
    the same, but no `</script>`, `<!--` or `<script` can end or swallow the script), U+2028/2029 too."""
    text = json.dumps(value, ensure_ascii=True)  # ensure_ascii already escapes U+2028/2029
    for ch, esc in (
        ("<", "\\u003c"),
        (">", "\\u003e"),
        ("&", "\\u0026"),
        ("\u2028", "\\u2028"),
        ("\u2029", "\\u2029"),
    ):
        text = text.replace(ch, esc)
    return text
