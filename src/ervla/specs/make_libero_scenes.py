"""Regenerate the per-scene calibration of `libero_lerobot.yaml` from LIBERO's own MJCF scenes.

Run it with the LIBERO side environment (scripts/setup_libero.sh), from the repository root:

    .libero/venv/bin/python -m ervla.specs.make_libero_scenes > /tmp/libero_scenes.yaml

(with `PYTHONPATH=src` when ervla is not installed there). For each LIBERO problem class (one "scene":
tabletop, kitchen, living room, study, floor) it builds one task of the original suites (libero_spatial,
libero_object, libero_goal, libero_10, libero_90), takes the compiled scene's MJCF (`sim.model.get_xml()`,
which holds the agentview pose the problem class sets), parses its cameras with `ervla.data.mjcf`, checks the
parsed pose against MuJoCo's own `cam_xpos` / `cam_xmat` (they must agree to 1e-6) and prints K for the
stored 256x256 frames and the OpenCV camera-to-world pose, plus the task text -> scene table read from every
bddl file of those suites. Nothing here runs in the test suite.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import numpy as np

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
SCENES = {  # bddl problem class -> scene name used in the spec
    "LIBERO_Tabletop_Manipulation": "tabletop",
    "LIBERO_Kitchen_Tabletop_Manipulation": "kitchen",
    "LIBERO_Living_Room_Tabletop_Manipulation": "living_room",
    "LIBERO_Study_Tabletop_Manipulation": "study",
    "LIBERO_Floor_Manipulation": "floor",
    "LIBERO_Coffee_Table_Manipulation": "coffee_table",
}
IMAGE_SIZE = 256  # the LeRobot copies store 256x256 frames


def normalize_task(text: str) -> str:
    """The key the reader looks tasks up by (ervla.data.spec.normalize_task does the same)."""
    return " ".join(text.lower().replace("_", " ").split()).rstrip(".")


def bddl_table(root: Path) -> tuple[dict[str, set[str]], dict[str, Path]]:
    """task text -> the scenes it occurs in, and scene -> one bddl file of it."""
    tasks: dict[str, set[str]] = {}
    example: dict[str, Path] = {}
    for suite in SUITES:
        for f in sorted((root / suite).glob("*.bddl")):
            text = f.read_text()
            problem = re.search(r"\(problem\s+(\w+)\)", text).group(1)
            language = re.search(r"\(:language\s+([^)]*)\)", text).group(1)
            scene = SCENES[problem]
            tasks.setdefault(normalize_task(language), set()).add(scene)
            # the RLDS/LeRobot copies take the task text from the file name, minus the "<ROOM>_SCENE<n>_"
            # prefix (LIBERO's benchmark does the same): often not the bddl's own (:language) text
            tasks.setdefault(normalize_task(re.sub(r"^.*SCENE\d+_", "", f.stem)), set()).add(scene)
            example.setdefault(scene, f)
    return tasks, example


def main() -> None:
    from ervla.envs.libero.suites import ensure_config_path

    ensure_config_path()
    import libero.libero as ll
    from libero.libero.envs import OffScreenRenderEnv

    from ervla.data.mjcf import parse_mjcf_cameras
    from ervla.geometry import opengl_to_opencv, pose_matrix

    root = Path(ll.__file__).parent / "bddl_files"
    tasks, example = bddl_table(root)
    out, calib = ["scenes:"], {}
    for scene, bddl in sorted(example.items()):
        env = OffScreenRenderEnv(
            bddl_file_name=str(bddl), camera_heights=IMAGE_SIZE, camera_widths=IMAGE_SIZE
        )
        env.reset()
        sim = env.sim
        cams = parse_mjcf_cameras(sim.model.get_xml())
        out.append(f"  {scene}:  # from {bddl.parent.name}/{bddl.name}")
        for view, name in (("agentview", "agentview"), ("wrist", "robot0_eye_in_hand")):
            mc = cams[name]
            i = sim.model.camera_name2id(name)
            K = mc.K(IMAGE_SIZE, IMAGE_SIZE)
            if abs(mc.fovy - float(sim.model.cam_fovy[i])) > 1e-9:
                raise SystemExit(f"{scene}/{name}: parsed fovy {mc.fovy} != MuJoCo {sim.model.cam_fovy[i]}")
            entry = f"    {view}: {{image_size: [{IMAGE_SIZE}, {IMAGE_SIZE}], K: {np.round(K, 6).tolist()}"
            if not mc.moving:
                T_sim = pose_matrix(
                    np.array(sim.data.cam_xpos[i]), np.array(sim.data.cam_xmat[i]).reshape(3, 3)
                )
                err = float(np.abs(T_sim - mc.T_world_cam_gl).max())
                if err > 1e-6:
                    raise SystemExit(f"{scene}/{name}: parsed MJCF pose differs from MuJoCo's by {err:g}")
                T = opengl_to_opencv(mc.T_world_cam_gl)
                entry += f", T_world_cam: {np.round(T, 9).tolist()}"
                calib[scene] = (K, T)
            out.append(entry + "}")
        env.close()
    out.append("scene_by_task:")
    for task, scenes in sorted(tasks.items()):
        first = sorted(scenes)[0]
        same = all(
            np.allclose(calib[first][0], calib[s][0]) and np.allclose(calib[first][1], calib[s][1], atol=1e-9)
            for s in scenes
        )
        if same:  # a task text in several scenes is fine while their calibrations agree
            out.append(f"  {task}: {first}")
        else:
            out.append(f"  # {task!r} occurs in scenes {sorted(scenes)} with different calibration: left out")
    sys.stdout.write("\n".join(out) + "\n")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
