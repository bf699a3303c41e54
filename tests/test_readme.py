"""README.md as a test: its code fences render, every command in it exists and parses, and the cheap ones
run as written, in order, on a small stand-in for what `make demo` leaves in runs/demo/.

Expensive commands (simulation, training, evaluation, the demo itself) are parsed, not run; the training
ones also pass the pre-flight check (`ervla.train.cli.check_inputs`) against the demo layout, which is
where a README training command used to fail (the preset's backbone path did not exist).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from ervla.cli import main, parse

ROOT = Path(__file__).parents[1]
README = (ROOT / "README.md").read_text()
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


def ervla_argv(argv: list[str]) -> list[str] | None:
    """The arguments after `ervla` (console script or `torchrun ... -m ervla`), else None."""
    if argv[0] == ".venv/bin/ervla":
        return argv[1:]
    if argv[0] == ".venv/bin/torchrun":
        i = argv.index("-m")
        assert argv[i + 1] == "ervla", argv
        return argv[i + 2 :]
    return None


def test_code_fences_are_well_formed():
    fences = [ln for ln in README.splitlines() if "```" in ln]
    bad = [ln for ln in fences if not FENCE.match(ln.strip())]
    assert not bad, f"text on a fence line swallows what follows: {bad}"
    assert len(fences) % 2 == 0


def test_every_command_names_a_real_program():
    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.M))
    assert len(COMMANDS) >= 10
    for argv in COMMANDS:
        assert argv[0] in (".venv/bin/ervla", ".venv/bin/torchrun", ".venv/bin/python", "make"), (
            f"{argv[0]!r}: write .venv/bin/... (a bare name is not on a fresh clone's PATH)"
        )
        if argv[0] == "make":
            assert set(argv[1:]) <= targets, argv
        if argv[0] == ".venv/bin/python":  # a script of this repository (benchmarks/...)
            assert (ROOT / argv[1]).is_file(), argv


@pytest.mark.parametrize("argv", [a for a in COMMANDS if ervla_argv(a) is not None], ids=shlex.join)
def test_every_ervla_command_parses(argv):
    parse(ervla_argv(argv))  # a stale flag exits 2 here


@pytest.fixture
def demo_layout(tmp_path, monkeypatch, tiny_backbone_dir):
    """cwd with runs/demo/dataset (2 synthetic annotated-free episodes) and runs/demo/tiny-backbone."""
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    monkeypatch.chdir(tmp_path)
    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=str(i)) for i in range(2)]
    write_lerobot_dataset(eps, tmp_path / "runs/demo/dataset")
    (tmp_path / "runs/demo/tiny-backbone").symlink_to(tiny_backbone_dir)
    return tmp_path


def test_cheap_commands_run_in_order_and_training_passes_preflight(demo_layout, capsys):
    from ervla.train.cli import TrainArgs, check_inputs, resolve_config

    ran = 0
    for argv in COMMANDS:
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
    assert ran >= 4


def test_setup_script_announces_each_step():
    """`make setup` used to print nothing for ~14 min while it built .venv/ (pip -q, output filtered)."""
    import subprocess

    script = (ROOT / "scripts" / "setup_env.sh").read_text()
    assert subprocess.run(["bash", "-n", str(ROOT / "scripts" / "setup_env.sh")]).returncode == 0
    assert "pip install -q" not in script
    steps = re.findall(r'echo "setup: \[(\d)/3\]', script)
    assert steps == ["1", "2", "3"]
