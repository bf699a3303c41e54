"""README.md and docs/*.md as tests: their code fences render, every command in them exists and parses,
and the cheap ones run as written, in order (page by page), on a small stand-in for what `make demo`
leaves in runs/demo/.

Expensive commands (simulation, training, evaluation, the demo itself) are parsed, not run; the training
ones also pass the pre-flight check (`ervla.train.cli.check_inputs`) against the demo layout, which is
where a README training command used to fail (the preset's backbone path did not exist). README stays a
guide (under 200 lines); the links, modules and repository paths the pages name exist.
"""

from __future__ import annotations

import importlib
import os
import re
import shlex
from pathlib import Path

import pytest

from ervla.cli import main, parse

ROOT = Path(__file__).parents[1]
README = (ROOT / "README.md").read_text()
# every page whose commands are checked: README first, then docs/ (results/ included), by path
PAGES = {"README.md": README} | {
    p.relative_to(ROOT).as_posix(): p.read_text() for p in sorted((ROOT / "docs").rglob("*.md"))
}
README_MAX_LINES = 200  # a guide; measurements and long explanations live in docs/
FENCE = re.compile(r"^```(\w*)$")
# commands run for real here: each takes well under a second on the stand-in
CHEAP = ("--version", "sim tasks", "corpus build", "corpus info", "view", "inspect runs/", "stats runs/")


def bash_commands(text: str) -> list[list[str]]:
    """argv of every command line in the ```bash blocks, comments removed, in README order."""
    out, inside = [], False
    for line in text.splitlines():
        m = FENCE.match(line.strip())
        if m:
            inside = not inside and m.group(1) == "bash"
            continue
        if inside and line.strip() and not line.lstrip().startswith("#"):
            out.append(shlex.split(line, comments=True))
    return out


COMMANDS = bash_commands(README)
PAGE_COMMANDS = [(page, argv) for page, text in PAGES.items() for argv in bash_commands(text)]


def ervla_argv(argv: list[str]) -> list[str] | None:
    """The arguments after `ervla` (console script or `torchrun ... -m ervla`), else None."""
    if argv[0] == ".venv/bin/ervla":
        return argv[1:]
    if argv[0] == ".venv/bin/torchrun":
        i = argv.index("-m")
        assert argv[i + 1] == "ervla", argv
        return argv[i + 2 :]
    return None


def _fence_lines(text: str) -> list[str]:
    """Lines outside code fences (indented blocks included)."""
    out, inside = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            inside = not inside
        elif not inside:
            out.append(line)
    return out


@pytest.mark.parametrize("page", PAGES)
def test_code_fences_are_well_formed(page):
    fences = [ln for ln in PAGES[page].splitlines() if "```" in ln]
    bad = [ln for ln in fences if not FENCE.match(ln.strip())]
    assert not bad, f"text on a fence line swallows what follows: {bad}"
    assert len(fences) % 2 == 0


@pytest.mark.parametrize("page", PAGES)
def test_every_command_names_a_real_program(page):
    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.M))
    commands = bash_commands(PAGES[page])
    if page == "README.md":
        assert len(commands) >= 10
    for argv in commands:
        if argv[0].startswith("scripts/"):  # a set-up script of this repository (scripts/setup_*.sh)
            assert (ROOT / argv[0]).is_file() and os.access(ROOT / argv[0], os.X_OK), argv
            continue
        assert argv[0] in (".venv/bin/ervla", ".venv/bin/torchrun", ".venv/bin/python", "make"), (
            f"{argv[0]!r}: write .venv/bin/... (a bare name is not on a fresh clone's PATH)"
        )
        if argv[0] == "make":
            assert set(argv[1:]) <= targets, argv
        if argv[0] == ".venv/bin/python":  # a script of this repository (benchmarks/...)
            assert (ROOT / argv[1]).is_file(), argv


@pytest.mark.parametrize(
    "argv",
    [a for _, a in PAGE_COMMANDS if ervla_argv(a) is not None],
    ids=[f"{p}: {shlex.join(a)}" for p, a in PAGE_COMMANDS if ervla_argv(a) is not None],
)
def test_every_ervla_command_parses(argv):
    parse(ervla_argv(argv))  # a stale flag exits 2 here


@pytest.fixture
def demo_layout(tmp_path, monkeypatch, tiny_backbone_dir):
    """cwd with what `make demo` leaves that the pages use: runs/demo/dataset (2 synthetic annotation-free
    episodes), its corpus runs/demo/corpus (so a page that rebuilt it in place would be refused, as it is
    after a real `make demo`) and runs/demo/tiny-backbone."""
    from ervla.data.corpus import convert_dataset
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    monkeypatch.chdir(tmp_path)
    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=str(i)) for i in range(2)]
    write_lerobot_dataset(eps, tmp_path / "runs/demo/dataset")
    convert_dataset(tmp_path / "runs/demo/dataset", str(tmp_path / "runs/demo/corpus"), "demo")
    (tmp_path / "runs/demo/tiny-backbone").symlink_to(tiny_backbone_dir)
    return tmp_path


@pytest.mark.parametrize("page", PAGES)
def test_cheap_commands_run_in_order_and_training_passes_preflight(page, demo_layout, capsys):
    from ervla.train.cli import TrainArgs, check_inputs, resolve_config

    ran = 0
    for argv in bash_commands(PAGES[page]):
        args = ervla_argv(argv)
        if args is None:
            continue
        line = shlex.join(args)
        if line.startswith(CHEAP):
            assert main(args) == 0, (line, capsys.readouterr().err)
            ran += 1
        elif args[0] == "train" and "--resume" not in args:
            parsed = parse(args)
            assert isinstance(parsed, TrainArgs)
            check_inputs(resolve_config(parsed))  # corpus from `corpus build` above, the demo's backbone
    if page == "README.md":
        assert ran >= 4


def test_setup_script_announces_each_step():
    """`make setup` used to print nothing for ~14 min while it built .venv/ (pip -q, output filtered)."""
    import subprocess

    script = (ROOT / "scripts" / "setup_env.sh").read_text()
    assert subprocess.run(["bash", "-n", str(ROOT / "scripts" / "setup_env.sh")]).returncode == 0
    assert "pip install -q" not in script
    steps = re.findall(r'echo "setup: \[(\d)/3\]', script)
    assert steps == ["1", "2", "3"]


def test_readme_is_a_guide():
    """README is the guide (issue 25): the two set-up commands first, then under 200 lines in all."""
    lines = README.splitlines()
    assert len(lines) < README_MAX_LINES, f"README has {len(lines)} lines; move details to docs/"
    assert COMMANDS[:2] == [["make", "demo"], ["make", "test"]]
    assert "../shared" not in README, "a user's clone has no ../shared: cite the paper, link docs/"


@pytest.mark.parametrize("page", PAGES)
def test_commands_live_in_bash_fences(page):
    """A command outside a ```bash block (an indented block, a bare line) would escape every check here."""
    loose = [
        ln.strip()
        for ln in _fence_lines(PAGES[page])
        if re.match(r"\s*(\.venv/bin/|ervla |make |scripts/\S+\.sh)", ln)
    ]
    assert not loose, f"{page}: put these in a ```bash block (then they are tested): {loose}"


LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES)
def test_links_resolve(page):
    base = (ROOT / page).parent
    for target in LINK.findall(PAGES[page]):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        path = (base / target.split("#")[0]).resolve()
        assert path.exists(), f"{page}: link to {target}, which does not exist"


def test_docs_index_links_every_page():
    index = PAGES["docs/README.md"]
    linked = {(ROOT / "docs" / t.split("#")[0]).resolve() for t in LINK.findall(index)}
    pages = {(ROOT / p).resolve() for p in PAGES if p.startswith("docs/") and p != "docs/README.md"}
    assert not pages - linked, f"docs/README.md does not link {sorted(pages - linked)}"


MODULE = re.compile(r"`(ervla(?:_client)?(?:\.\w+)+)`")
REPO_PATH = re.compile(r"`((?:src|benchmarks|scripts|tests|docs|clients)/[\w./-]+)`")


def _resolve(dotted: str) -> object:
    """`ervla.a.b.Name.attr` -> the object: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)
        return obj
    raise ModuleNotFoundError(dotted)


@pytest.mark.parametrize("page", PAGES)
def test_named_modules_and_paths_exist(page):
    """A module, function or file a page names in backticks exists: a moved module fails here, not a user."""
    text = PAGES[page]
    missing = []
    for dotted in sorted(set(MODULE.findall(text))):
        try:
            _resolve(dotted)
        except (ImportError, AttributeError):
            missing.append(dotted)
    missing += [p for p in sorted(set(REPO_PATH.findall(text))) if not (ROOT / p).exists()]
    assert not missing, f"{page} names what does not exist (moved?): {missing}"
