"""Hostile text is inert: YAML alias bombs are refused by name before they expand, errors quote a bounded
prefix of a value, JSON embedded in a page cannot end or swallow its script."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources

import pytest
import yaml

from ervla.untrusted import YAMLLimitError, json_for_html, load_yaml, quote


def laughs(levels: int, width: int = 9) -> str:
    """The billion-laughs pattern: each anchor lists the previous one `width` times (width^levels leaves)."""
    lines = ['l0: &l0 "lol"']
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]" for i in range(1, levels + 1)]
    return "\n".join(lines)


def spec_text(name: str) -> str:
    """robomimic_panda's spec with `name: <name>` (YAML text)."""
    d = yaml.safe_load(resources.files("ervla.specs").joinpath("robomimic_panda.yaml").read_text())
    d.pop("name")
    return f"name: {name}\n" + yaml.safe_dump(d)


def test_a_1kb_billion_laughs_is_refused_by_name():
    text = laughs(9)  # 9^9 = 387 million strings once expanded
    assert len(text) < 1100
    with pytest.raises(
        YAMLLimitError, match=r"^bomb.yaml: YAML aliases .* to 490329066, .*write the values out"
    ):
        load_yaml(text, "bomb.yaml")


def test_alias_bomb_in_a_spec_field_is_a_one_line_error(tmp_path):
    """Before: `name: *bomb` loaded and str() rendered every expanded leaf (9^6 here: ~5 MB; the issue's
    760-byte one: a 312 MB message and 1.9 GB of memory)."""
    from ervla.data.spec import resolve_spec

    path = tmp_path / "bomb.yaml"
    path.write_text(spec_text("{" + laughs(6).replace("\n", ", ") + "}"))
    with pytest.raises(YAMLLimitError) as e:
        resolve_spec(str(path))
    assert str(path) in str(e.value) and len(str(e.value)) < 400 and "\n" not in str(e.value)


def test_other_alias_shapes_are_refused_too():
    cases = {
        "self-reference": "a: &a [1, *a]",  # loaded as a recursive list before; json.dumps of it fails
        "mappings": "\n".join(
            ["d0: &d0 {x: 1}"]
            + [
                f"d{i}: &d{i} {{" + ", ".join(f"k{j}: *d{i - 1}" for j in range(9)) + "}"
                for i in range(1, 10)
            ]
        ),
        "deep nesting": "[" * 100_000,  # before: a RecursionError traceback after 1.5 s
    }
    for shape, text in cases.items():
        with pytest.raises(YAMLLimitError, match=r"^where: "):
            load_yaml(text, "where")
        print(shape, "refused")  # (the last one shown is the one before a failure)


def test_ordinary_aliases_and_the_builtin_specs_still_load():
    text = "K: &K [[100, 0, 32], [0, 100, 32], [0, 0, 1]]\nfront: {K: *K}\nside: {K: *K}\n"
    assert load_yaml(text, "spec")["side"]["K"][2] == [0, 0, 1]
    for p in resources.files("ervla.specs").iterdir():
        if p.name.endswith(".yaml"):
            assert load_yaml(p.read_text(), p.name) == yaml.safe_load(p.read_text())


def test_malformed_yaml_is_one_line_naming_the_file_and_line():
    with pytest.raises(ValueError, match=r"^s.yaml: not valid YAML: .+ at line \d+, column \d+$"):
        load_yaml("a: 1\nb: [2, 3\n", "s.yaml")


def test_quote_shows_a_bounded_prefix_and_the_size():
    assert quote("short") == "'short'"
    q = quote("x" * 10_000_000)
    assert q.startswith("'xxx") and q.endswith("... (10000000 characters)") and len(q) < 260
    nested: list = ["lol"]
    for _ in range(30):  # 9^30 leaves if rendered whole
        nested = [nested] * 9
    assert len(quote(nested)) < 260


def test_spec_and_override_errors_quote_a_bounded_prefix():
    from ervla.data.spec import ColumnRef
    from ervla.overrides import OverrideError, apply_overrides

    huge = "observation.state[" + "9" * 1_000_000
    with pytest.raises(ValueError, match="cannot parse column reference") as e:
        ColumnRef.parse(huge, "spec.arms.main.ee_pos")
    assert len(str(e.value)) < 500 and "(1000018 characters)" in str(e.value)

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        steps: int = 1  # a field to override

    with pytest.raises(OverrideError) as e:
        apply_overrides(Cfg(), ["steps=" + "z" * 1_000_000])
    assert len(str(e.value)) < 700 and "steps" in str(e.value) and "(1000000 characters)" in str(e.value)


def test_json_for_html_has_no_markup_and_round_trips():
    value = {
        "cot": "<!--<script>", "end": "</script><img src=x onerror=alert(1)>", "amp": "&lt;",
        "lines": "a\u2028b\u2029c", "k<": ["-->"],
    }  # fmt: skip
    text = json_for_html(value)
    assert not set(text) & {"<", ">", "&", "\u2028", "\u2029"}
    assert json.loads(text) == value
