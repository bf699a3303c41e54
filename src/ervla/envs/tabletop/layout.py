"""Per-episode sampling: which objects, where, and the perturbed cameras/lights/robot start/instruction.

Everything is a pure function of (task, episode seed, perturbations). Each purpose draws from its own
stream (`perturb.stream`): "objects" (identities), "positions" (base layout), "expert" (used by the
scripted expert), and one "perturb/<axis>" stream per perturbation axis.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ervla.envs.tabletop import perturb
from ervla.envs.tabletop.catalog import CATALOG, ObjectKind
from ervla.envs.tabletop.goals import TaskInstance, resolve_instance
from ervla.envs.tabletop.perturb import Perturbations, stream
from ervla.envs.tabletop.scene import Appearance, PlacedObject, SceneConfig, SceneLayout
from ervla.envs.tabletop.tasks import TaskSpec

OBJECT_REGION = ((0.22, 0.56), (-0.30, 0.16))  # x and y range of object centres on the table (m)
GRASP_CLEARANCE = 0.035  # free space kept between neighbouring objects for the fingers (m)
MAX_OBJECTS = 7  # extra distractors beyond this are dropped (the table gets too crowded to grasp)


@dataclass(frozen=True)
class EpisodeSetup:
    """What one episode starts from."""

    layout: SceneLayout  # the scene to compile
    task: TaskInstance  # resolved targets, instruction (possibly paraphrased) and subtasks
    seed: int  # the episode seed everything was drawn from


def _sample_kinds(spec: TaskSpec, rng: np.random.Generator) -> list[ObjectKind]:
    chosen: list[ObjectKind] = []
    for sp in spec.spawns:
        n = int(rng.integers(sp.count[0], sp.count[1] + 1))
        pool = [k for k in CATALOG.values() if sp.query.matches(k) and k not in chosen]
        if len(pool) < n:
            raise ValueError(
                f"task {spec.task_id!r}: spawn {sp.query} needs {n} distinct kinds but only {len(pool)} "
                "remain in the catalog; lower its count or widen the query"
            )
        chosen += [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]
    return chosen


def _keepouts(layout: SceneLayout, cfg: SceneConfig) -> list[tuple[float, float, float, float]]:
    """Table rectangles (x0, x1, y0, y1) that objects must not overlap: drawer sweep, basket."""
    cx, cy = layout.cabinet_xy
    D, W, _ = cfg.cabinet_size
    # The opening drawers and the gripper pulling them sweep this band in front of the cabinet.
    drawer = (cx - cfg.drawer_travel - 0.22, cx + D, cy - W / 2 - 0.03, cy + W / 2 + 0.03)
    bx, by = layout.basket_xy
    hx, hy, _ = cfg.basket_inner
    basket = (bx - hx - 0.03, bx + hx + 0.03, by - hy - 0.03, by + hy + 0.03)
    return [drawer, basket]


def _free(xy, r, placed, keepouts) -> bool:
    x, y = xy
    for x0, x1, y0, y1 in keepouts:
        if x0 - r < x < x1 + r and y0 - r < y < y1 + r:
            return False
    return all(np.hypot(x - px, y - py) >= r + pr + GRASP_CLEARANCE for (px, py), pr in placed)


def _region(spread: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """OBJECT_REGION shrunk about its centre to `spread` of each side (1 = the whole region, exactly)."""
    if spread == 1.0:
        return OBJECT_REGION
    return tuple(  # type: ignore[return-value]
        ((lo + hi) / 2 - spread * (hi - lo) / 2, (lo + hi) / 2 + spread * (hi - lo) / 2)
        for lo, hi in OBJECT_REGION
    )


def _place(kinds, rng, keepouts, placed, tries: int = 400, spread: float = 1.0):
    """Rejection-sample positions; returns [(xy, yaw)] or None when the table is too crowded.

    spread < 1 shrinks the sampling region and the yaw range about their centres; at 0 the first object
    sits at the region's centre with yaw 0, and each further one (several objects cannot share one spot)
    at the free candidate nearest to the centre along a fixed ring, so a layout is still one pure function
    of the task. The rng stream is drawn the same way at every spread, so spreads stay comparable."""
    (x0, x1), (y0, y1) = _region(spread)
    out = []
    placed = list(placed)
    for k in kinds:
        for i in range(tries):
            u = rng.uniform(size=2)
            xy = (float(x0 + u[0] * (x1 - x0)), float(y0 + u[1] * (y1 - y0)))
            if spread == 0.0:
                xy = _ring_point(i)
            if _free(xy, k.radius, placed, keepouts):
                break
        else:
            return None
        placed.append((xy, k.radius))
        out.append((xy, float(spread * rng.uniform(-np.pi, np.pi))))
    return out


def _ring_point(i: int) -> tuple[float, float]:
    """Deterministic candidates for spread 0: the region's centre, then points on growing rings."""
    (x0, x1), (y0, y1) = OBJECT_REGION
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    if i == 0:
        return cx, cy
    r = 0.06 * (1 + (i - 1) // 8)
    a = (i - 1) % 8 * np.pi / 4
    return float(cx + r * np.cos(a)), float(cy + r * np.sin(a))


def _spatially_unambiguous(spec: TaskSpec, kinds, poses) -> bool:
    """For "the can on the left"-style goals the chosen candidate must lead the next one by >= 8 cm in y."""
    for g in spec.goals:
        if g.select == "all":
            continue
        ys = sorted(p[0][1] for k, p in zip(kinds, poses, strict=True) if g.objects.matches(k))
        if len(ys) >= 2 and ((ys[-1] - ys[-2]) if g.select == "leftmost" else (ys[1] - ys[0])) < 0.08:
            return False
    return True


def _extra_distractors(spec: TaskSpec, kinds, n: int, rng) -> list[ObjectKind]:
    """Kinds the instruction cannot refer to: they match no goal query and no keep-on-table query."""
    queries = [g.objects for g in spec.goals] + ([spec.keep_on_table] if spec.keep_on_table else [])
    pool = [k for k in CATALOG.values() if k not in kinds and not any(qq.matches(k) for qq in queries)]
    n = min(n, len(pool), max(0, MAX_OBJECTS - len(kinds)))
    return [pool[i] for i in rng.choice(len(pool), size=n, replace=False)] if n else []


def sample_episode(
    spec: TaskSpec,
    seed: int,
    perturbations: Perturbations | None = None,
    scene: SceneConfig | None = None,
    spread: float = 1.0,
) -> EpisodeSetup:
    """The layout, resolved task and instruction for episode `seed` of `spec` (default: no perturbation).
    spread in [0, 1] scales the randomization of object positions and yaws (`EnvConfig.layout_spread`)."""
    if not 0.0 <= spread <= 1.0:
        raise ValueError(f"layout spread={spread}; use a fraction in [0, 1] (0 fixed, 1 fully random)")
    pz = perturbations or Perturbations()
    scene = scene or SceneConfig()
    kinds = _sample_kinds(spec, stream(seed, "objects"))
    base = SceneLayout(objects=())
    rng_pos = stream(seed, "positions")
    for _ in range(50):
        poses = _place(kinds, rng_pos, _keepouts(base, scene), [], spread=spread)
        if poses is not None and _spatially_unambiguous(spec, kinds, poses):
            break
    else:
        raise RuntimeError(f"task {spec.task_id!r} seed {seed}: could not place {len(kinds)} objects")
    layout = base
    all_kinds = list(kinds)
    if pz.layout > 0:
        rng = stream(seed, "perturb/layout")
        s = pz.layout
        cx, cy = base.cabinet_xy
        bx, by = base.basket_xy
        layout = replace(
            base,
            cabinet_xy=(cx + 0.02 * s * rng.uniform(-1, 1), cy + 0.04 * s * rng.uniform(0, 1)),
            basket_xy=(bx + 0.04 * s * rng.uniform(-1, 1), by - 0.04 * s * rng.uniform(0, 1)),
        )
        keep = _keepouts(layout, scene)
        jittered: list = []
        for i, (k, (xy, yaw)) in enumerate(zip(kinds, poses, strict=True)):
            # Neighbours: the already-jittered objects and the base positions of those still to come.
            others = [(p, kk.radius) for kk, (p, _) in zip(kinds[:i], jittered, strict=True)]
            others += [(p, kk.radius) for kk, (p, _) in zip(kinds[i + 1 :], poses[i + 1 :], strict=True)]
            for _ in range(20):
                cand = tuple((np.asarray(xy) + perturb.uniform_sym(rng, 0.06 * s, 2)).tolist())
                if _in_region(cand) and _free(cand, k.radius, others, keep):
                    xy = cand
                    break
            jittered.append((xy, yaw))
        placed = [(p, k.radius) for k, (p, _) in zip(kinds, jittered, strict=True)]
        extra = _extra_distractors(spec, kinds, round(3 * s), rng)
        extra_poses = _place(extra, rng, keep, placed) or []
        poses = jittered + extra_poses
        all_kinds = kinds + extra[: len(extra_poses)]
        if not _spatially_unambiguous(spec, all_kinds, poses):  # keep "the can on the left" well-defined
            poses, all_kinds = jittered, list(kinds)
    objects = tuple(
        PlacedObject(k.key, k.name, xy, yaw) for k, (xy, yaw) in zip(all_kinds, poses, strict=True)
    )
    layout = replace(layout, objects=objects)
    if pz.camera > 0:
        rng = stream(seed, "perturb/camera")
        layout = replace(
            layout, cameras=tuple(perturb.perturb_camera(c, pz.camera, rng) for c in layout.cameras)
        )
    appearance = Appearance()
    if pz.lighting > 0:
        appearance = perturb.perturb_lighting(appearance, pz.lighting, stream(seed, "perturb/lighting"))
    if pz.table > 0:
        appearance = perturb.perturb_table(appearance, pz.table, stream(seed, "perturb/table"))
    layout = replace(layout, appearance=appearance)
    if pz.robot_init > 0:
        pos, euler, closure = perturb.perturb_robot(
            layout.ee_pos, layout.ee_euler, pz.robot_init, stream(seed, "perturb/robot_init")
        )
        layout = replace(layout, ee_pos=pos, ee_euler=euler, gripper=closure)
    instruction = spec.instruction
    if pz.language > 0:
        instruction = perturb.paraphrase(instruction, pz.language, stream(seed, "perturb/language"))
    task = resolve_instance(spec, objects, instruction)
    return EpisodeSetup(layout, task, int(seed))


def _in_region(xy) -> bool:
    (x0, x1), (y0, y1) = OBJECT_REGION
    return x0 - 0.03 <= xy[0] <= x1 + 0.03 and y0 - 0.03 <= xy[1] <= y1 + 0.03
