"""SIGKILL of a driver with a 2-worker pool leaves no live child behind after 5 s."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path


def children(pid: int) -> set[int]:
    """Live descendants of pid (zombies excluded), from /proc."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()
        if fields[0] != "Z":
            parent[int(d.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier} - out
        out |= frontier
    return out


def alive(pids: set[int]) -> set[int]:
    out = set()
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text()
        except OSError:
            continue
        if state[state.rfind(")") + 2] != "Z":
            out.add(p)
    return out


SLOW_PLANNER = """
import time
import ervla.annotate.plan_vlm as _pv

_slow = _pv.RulePlanner.plan
_pv.RulePlanner.plan = lambda self, req: (time.sleep(30), _slow(self, req))[1]
"""


def kill_when_busy(script: str, args: list[str], env: dict | None = None, want: int = 2,
                   timeout_s: float = 60.0) -> set[int]:  # fmt: skip
    """Run script, wait until it has >= want children and they had a second to start, SIGKILL it;
    return the children still alive 5 s later."""
    env = {**os.environ, **(env or {})}
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script), *args], env=env)
    try:
        t0 = time.monotonic()
        kids: set[int] = set()
        while time.monotonic() - t0 < timeout_s and proc.poll() is None:
            kids = children(proc.pid)
            if len(kids) >= want:
                break
            time.sleep(0.1)
        assert len(kids) >= want, f"the driver never started {want} workers (has {kids})"
        time.sleep(1.5)  # workers import and start their tasks
        kids |= children(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5.0
        while alive(kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = alive(kids)
        for p in left:  # never leave debris, even when the test fails
            os.kill(p, signal.SIGKILL)
        return left
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sigkill_of_annotate_with_two_workers_leaves_no_child(synthetic_dataset, tmp_path):
    # every process (the spawned workers too) runs sitecustomize at start-up: it makes planning hang,
    # so the workers are mid-task when the driver is killed
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(SLOW_PLANNER)
    script = """
        import sys
        from ervla.annotate.runner import annotate_dataset
        annotate_dataset(sys.argv[1], out=sys.argv[2], workers=2, progress=False)
    """
    path = os.pathsep.join([str(tmp_path / "site"), os.environ.get("PYTHONPATH", "")])
    left = kill_when_busy(script, [str(synthetic_dataset), str(tmp_path / "ecot")], {"PYTHONPATH": path})
    assert not left, f"processes outlived their killed driver: {left}"


def test_sigkill_of_sim_generate_with_two_workers_leaves_no_child(tmp_path):
    script = """
        import sys
        from pathlib import Path
        from ervla.envs.tabletop.generate import GenerateArgs, generate
        generate(GenerateArgs(family="clearing", tier="basic", episodes=40, workers=2, image_size=(32, 32),
                              out=Path(sys.argv[1])))
    """
    left = kill_when_busy(script, [str(tmp_path / "ds")])
    assert not left, f"simulator workers outlived their killed driver: {left}"
