"""Knowledge questions about simulator scenes, every answer read from the simulator's state (exact labels).

Why: the tiny VLM behind the CPU-scale ERVLA is randomly initialized, so knowledge truncation and knowledge
insulation have nothing to protect and the `semantic` tier ("the thing you can eat") cannot be solved from
action data. This module writes the vision-language data a VLM needs to know what our scenes contain:

    type        question (one of several wordings)                           answer
    identity    What is the object at [x1, y1, x2, y2] in the front view?    "blue toy car"
    colour      What colour is the toy car? / ... the object at [box] ...?   "blue"
    category    What kind of object is the apple?                            "fruit"
    attribute   Can you eat the pear? / Is the red can made of aluminium?    "yes" / "no"
    fact        What colour is a banana?  (no scene needed; shown anyway)    "yellow"
    reference   Which object on the table can you eat?                       "pear"
    spatial     Which object is furthest to the left? / Is the A left of B?  "red can" / "yes"
    inside      Where is the lemon? / Is the lemon in the basket?            "basket" / "no"
    count       How many fruits are on the table?                            "2"
    gripper     Is the gripper open or closed?                               "closed"
    box         Where is the apple in the wrist view? Give its box ...       "[412, 230, 530, 377]"

Labels: boxes come from the renderer's segmentation masks (occlusion-aware), locations from
`ervla.envs.tabletop.goals.where` after the scene settled, the gripper from the measured jaw closure,
left/right from the objects' y (the robot's left; the front camera looks along +x, so it is the image's
left too), and every semantic fact from the catalog's tags (`ervla.envs.tabletop.catalog`), the same tags
the task suite resolves its instructions with. "Left of" questions are only asked when the two objects are
>= 4 cm apart in y, so no label hangs on a millimetre.

Splits (`SPLITS`): `train` never shows a held-out kind (`HELDOUT_KINDS`: attribute-object pairs whose
attribute and object each appear elsewhere); `scenes` is new layouts of the training kinds (other seeds);
`compositions` is scenes that contain a held-out kind, asking only about it. Scene i of split s draws from
its own random stream (seed, split, i), so splits never share a scene.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ervla.envs.tabletop.catalog import CATALOG, COLORS, ObjectKind
from ervla.envs.tabletop.perturb import Perturbations, stream
from ervla.envs.tabletop.tasks import Spawn, TaskSpec, q

log = logging.getLogger(__name__)

QUESTION_TYPES = (
    "identity",
    "colour",
    "category",
    "attribute",
    "fact",
    "reference",
    "spatial",
    "inside",
    "count",
    "gripper",
    "box",
)
SHORT_TYPES = tuple(t for t in QUESTION_TYPES if t != "box")  # exact-match answers
SPLITS = ("train", "scenes", "compositions")
HELDOUT_KINDS = ("toy_car/green", "bottle/blue")  # green and blue appear on other kinds, cars and bottles too

CATEGORY_WORDS = {"toy_car": "toy car", "fruit": "fruit", "can": "can", "bottle": "bottle"}
CATEGORY_PLURAL = {"toy_car": "toy cars", "fruit": "fruits", "can": "cans", "bottle": "bottles"}
# world knowledge the semantic tier leans on: things that are not on our table, and their colours
COLOUR_FACTS = {
    "a banana": "yellow",
    "the sun": "yellow",
    "the sky": "blue",
    "the sea": "blue",
    "grass": "green",
    "a frog": "green",
    "a tomato": "red",
    "a strawberry": "red",
    "a plum": "purple",
    "an aubergine": "purple",
    "chocolate": "brown",
    "a tree trunk": "brown",
    "a carrot": "orange",
    "a pumpkin": "orange",
    "a spoon": "silver",
    "a coin": "silver",
}
# semantic properties by tag, as questions and as referring phrases ("the object that ...")
PROPERTIES = {
    "edible": ("Can you eat the {o}?", ("can you eat", "is edible", "is food")),
    "waste": ("Should the {o} be thrown away?", ("should be thrown away", "is waste", "is rubbish")),
    "aluminium": ("Is the {o} made of aluminium?", ("is made of aluminium", "is made of metal")),
    "plastic": ("Is the {o} made of plastic?", ("is made of plastic",)),
    "toy": ("Is the {o} a toy?", ("is a toy", "a child plays with")),
    "fruit": ("Is the {o} a fruit?", ("is a fruit",)),
    "drink": ("Is the {o} a drink container?", ("held a drink", "is a drink container")),
}


@dataclass(frozen=True)
class SceneConfig:
    """How knowledge scenes are sampled and rendered."""

    views: tuple[str, ...] = ("front", "wrist")  # cameras rendered per scene (the learn-cpu policy's views)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every view
    objects: tuple[int, int] = (1, 4)  # inclusive range of objects per scene
    p_closed: float = 0.3  # probability that the gripper is closed in a scene
    p_in_basket: float = 0.25  # probability that one object is dropped into the basket
    p_lighting: float = 0.3  # probability of a lighting change (strength 0.5): colour under other light
    ee_jitter: tuple[float, float, float] = (0.08, 0.15, 0.06)  # +- TCP start offset (m): wrist views vary
    max_questions: int = 10  # questions kept per scene (types balanced, see `select_questions`)
    max_boxes: int = 2  # of which at most this many box questions (long answers)
    min_pixels: int = 6  # an object is asked about in a view only with at least this many visible pixels
    heldout_kinds: tuple[str, ...] = HELDOUT_KINDS  # kinds the train split never shows


@dataclass
class SceneObject:
    """One object of a rendered scene and what the simulator says about it."""

    name: str  # unique in the scene, e.g. "blue toy car"
    kind: ObjectKind  # catalog entry (category, colour, tags)
    xy: tuple[float, float]  # settled position on the table (m)
    location: str  # "table", "basket", "upper drawer", "lower drawer" or "elsewhere"
    boxes: dict[str, list[int]] = field(default_factory=dict)  # view -> [x1, y1, x2, y2] on 0-1000


@dataclass
class Scene:
    """A rendered scene: images per view, objects with exact labels, the gripper state."""

    index: int  # scene index within its split
    split: str  # one of SPLITS
    images: dict[str, np.ndarray]  # view -> (H, W, 3) uint8
    objects: list[SceneObject]  # every object on the table (or in a receptacle)
    gripper_closed: bool  # measured jaw closure > 0.5
    focus: tuple[str, ...] = ()  # compositions split: the held-out objects the questions are about


@dataclass(frozen=True)
class QA:
    """One question with its exact answer."""

    type: str  # one of QUESTION_TYPES
    question: str  # the human turn
    answer: str  # the exact target
    options: int  # how many answers were plausible (chance = 1 / options; 0 = not a choice, e.g. boxes)
    about: tuple[str, ...] = ()  # object names the question concerns (held-out filtering)


def _kinds_for(cfg: SceneConfig) -> tuple[list[ObjectKind], list[ObjectKind]]:
    held = [CATALOG[k] for k in cfg.heldout_kinds]
    seen = [k for k in CATALOG.values() if k.key not in cfg.heldout_kinds]
    return seen, held


def sample_kinds(split: str, index: int, seed: int, cfg: SceneConfig) -> list[ObjectKind]:
    """The object kinds of scene `index` of `split` (distinct; compositions: one held-out kind first)."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r}; use one of {SPLITS}")
    rng = stream(seed + index, f"vlm/{split}/kinds")
    seen, held = _kinds_for(cfg)
    lo, hi = cfg.objects
    n = int(rng.integers(lo, hi + 1))
    out: list[ObjectKind] = []
    if split == "compositions":
        if not held:
            raise ValueError("the compositions split needs heldout_kinds; none are configured")
        out.append(held[int(rng.integers(len(held)))])
    pool = [k for k in seen if k not in out]
    picks = rng.choice(len(pool), size=max(0, n - len(out)), replace=False)
    out += [pool[int(i)] for i in picks]
    return out


def build_world(split: str, index: int, seed: int, cfg: SceneConfig = SceneConfig()) -> Any:
    """Sample and settle scene `index` of `split` -> the MuJoCo `World` (its objects, gripper and receptacles
    are what every label is read from)."""
    from ervla.envs.tabletop.layout import sample_episode
    from ervla.envs.tabletop.world import World

    kinds = sample_kinds(split, index, seed, cfg)
    rng = stream(seed + index, f"vlm/{split}/scene")
    spec = TaskSpec(
        f"vlm/{split}/{index}", "", tuple(Spawn(q(*sorted(k.tags), no=_others(k))) for k in kinds), ()
    )
    pz = Perturbations(lighting=0.5) if rng.random() < cfg.p_lighting else Perturbations()
    setup = sample_episode(spec, int(rng.integers(2**31 - 1)), pz)
    layout = setup.layout
    objects = list(layout.objects)
    if objects and rng.random() < cfg.p_in_basket:  # drop one object into the basket (it settles inside)
        i = int(rng.integers(len(objects)))
        bx, by = layout.basket_xy
        objects[i] = replace(objects[i], xy=(bx + rng.uniform(-0.02, 0.02), by + rng.uniform(-0.02, 0.02)))
    ee = tuple(float(p + rng.uniform(-j, j)) for p, j in zip(layout.ee_pos, cfg.ee_jitter, strict=True))
    closed = bool(rng.random() < cfg.p_closed)
    layout = replace(layout, objects=tuple(objects), ee_pos=ee, gripper=1.0 if closed else 0.0)
    return World(layout)


def observe(world: Any, split: str, index: int, cfg: SceneConfig = SceneConfig()) -> Scene:
    """Render a settled `World` and read every label back from it (see the module docstring)."""
    from ervla.envs.tabletop.goals import where
    from ervla.envs.tabletop.render import CameraRig, boxes_from_mask
    from ervla.envs.tabletop.vqa import grid_box

    H, W = cfg.image_size
    rig = CameraRig(world, H, W)
    try:
        images = {v: rig.rgb(v) for v in cfg.views}
        segs = {v: rig.segmentation(v) for v in cfg.views}
    finally:
        rig.close()
    names = list(world.entity_names)
    scene_objects = []
    for o in world.layout.objects:
        p = world.object_pos(o.name)
        xy = (float(p[0]), float(p[1]))
        scene_objects.append(SceneObject(o.name, world.objects[o.name], xy, where(world, o.name)))
    for v, seg in segs.items():
        boxes = boxes_from_mask(seg, len(names))
        counts = np.bincount(seg.ravel().clip(0), minlength=len(names) + 1)
        for so in scene_objects:
            j = names.index(so.name)
            if counts[j + 1] >= cfg.min_pixels and np.isfinite(boxes[j]).all():
                so.boxes[v] = grid_box(boxes[j], H, W)
    focus = tuple(so.name for so in scene_objects if so.kind.key in cfg.heldout_kinds)
    if split != "compositions":
        focus = ()
    return Scene(index, split, images, scene_objects, world.gripper_closure() > 0.5, focus)


def render_scene(split: str, index: int, seed: int, cfg: SceneConfig = SceneConfig()) -> Scene:
    """Sample, settle and render scene `index` of `split`; every label is read back from the simulator."""
    return observe(build_world(split, index, seed, cfg), split, index, cfg)


def _others(kind: ObjectKind) -> tuple[str, ...]:
    """Tags that exclude every other kind sharing all of `kind`'s tags (a query for exactly `kind`)."""
    extra = set()
    for k in CATALOG.values():
        if k is not kind and kind.tags <= k.tags:
            extra |= k.tags - kind.tags
    return tuple(sorted(extra))


def _box_text(box: Sequence[int]) -> str:
    return "[" + ", ".join(str(int(v)) for v in box) + "]"


def _the(name: str) -> str:
    return f"the {name}"


def scene_questions(scene: Scene, rng: np.random.Generator) -> list[QA]:
    """Every question the scene supports, with exact answers (see the module docstring)."""
    from ervla.data.vqa import box_question

    objs = scene.objects
    on_table = [o for o in objs if o.location == "table"]
    names = [o.name for o in objs]
    all_names = sorted({k.name for k in CATALOG.values()})
    out: list[QA] = []
    for o in objs:
        k = o.kind
        cat = CATEGORY_WORDS[k.category]
        for view, box in o.boxes.items():
            out.append(
                QA(
                    "identity",
                    f"What is the object at {_box_text(box)} in the {view} view?",
                    o.name,
                    len(all_names),
                    (o.name,),
                )
            )
            out.append(
                QA(
                    "colour",
                    f"What colour is the object at {_box_text(box)} in the {view} view?",
                    k.color,
                    len(COLORS),
                    (o.name,),
                )
            )
            out.append(QA("box", box_question(o.name, view), _box_text(box), 0, (o.name,)))
        same_cat = [x for x in objs if x.kind.category == k.category]
        if len(same_cat) == 1 and k.category != "fruit":
            out.append(QA("colour", f"What colour is the {cat}?", k.color, len(COLORS), (o.name,)))
        if k.category == "fruit":
            out.append(QA("colour", f"What colour is the {o.name}?", k.color, len(COLORS), (o.name,)))
        out.append(
            QA("category", f"What kind of object is the {o.name}?", cat, len(CATEGORY_WORDS), (o.name,))
        )
        prop = str(rng.choice(sorted(PROPERTIES)))
        out.append(
            QA(
                "attribute",
                PROPERTIES[prop][0].format(o=o.name),
                "yes" if prop in k.tags else "no",
                2,
                (o.name,),
            )
        )
        out.append(QA("inside", f"Where is the {o.name}?", o.location, 4, (o.name,)))
        recept = "basket" if rng.random() < 0.5 else str(rng.choice(["upper drawer", "lower drawer"]))
        ans = "yes" if o.location == recept else "no"
        out.append(QA("inside", f"Is the {o.name} in the {recept}?", ans, 2, (o.name,)))
    # referring expressions that pick exactly one object (how the semantic tier names its targets)
    if len(objs) >= 2:
        for prop, (_, phrases) in PROPERTIES.items():
            match = [o for o in objs if prop in o.kind.tags]
            if len(match) == 1:
                phrase = str(rng.choice(phrases))
                out.append(
                    QA(
                        "reference",
                        f"Which object on the table {phrase}?",
                        match[0].name,
                        len(objs),
                        (match[0].name,),
                    )
                )
            non = [o for o in objs if prop not in o.kind.tags]
            if len(non) == 1 and prop in ("fruit", "toy", "edible", "waste"):
                word = {"fruit": "a fruit", "toy": "a toy", "edible": "edible", "waste": "waste"}[prop]
                out.append(
                    QA("reference", f"Which object is not {word}?", non[0].name, len(objs), (non[0].name,))
                )
        for thing, colour in COLOUR_FACTS.items():
            match = [o for o in objs if o.kind.color == colour]
            if len(match) == 1 and rng.random() < 0.3:
                out.append(
                    QA(
                        "reference",
                        f"Which object has the colour of {thing}?",
                        match[0].name,
                        len(objs),
                        (match[0].name,),
                    )
                )
        cars = [o for o in objs if o.kind.category == "toy_car"]
        if len(cars) >= 1:
            thing = str(rng.choice(sorted(COLOUR_FACTS)))
            match = [o for o in cars if o.kind.color == COLOUR_FACTS[thing]]
            if len(match) == 1:
                out.append(
                    QA(
                        "reference",
                        f"Which toy car has the colour of {thing}?",
                        match[0].name,
                        len(cars) + 1,
                        (match[0].name,),
                    )
                )
    thing = str(rng.choice(sorted(COLOUR_FACTS)))
    out.append(QA("fact", f"What colour is {thing}?", COLOUR_FACTS[thing], len(COLORS)))
    # spatial relations on the table (y is the robot's left)
    if len(on_table) >= 2:
        left = max(on_table, key=lambda o: o.xy[1])
        right = min(on_table, key=lambda o: o.xy[1])
        ys = sorted(o.xy[1] for o in on_table)
        if ys[-1] - ys[-2] >= 0.04:
            out.append(
                QA("spatial", "Which object is furthest to the left?", left.name, len(on_table), (left.name,))
            )
        if ys[1] - ys[0] >= 0.04:
            out.append(
                QA(
                    "spatial",
                    "Which object is furthest to the right?",
                    right.name,
                    len(on_table),
                    (right.name,),
                )
            )
        a, b = (on_table[int(i)] for i in rng.choice(len(on_table), 2, replace=False))
        if abs(a.xy[1] - b.xy[1]) >= 0.04:
            ans = "yes" if a.xy[1] > b.xy[1] else "no"
            out.append(
                QA("spatial", f"Is the {a.name} to the left of the {b.name}?", ans, 2, (a.name, b.name))
            )
        # nearest to the basket: only when the nearest is clearly nearest (>= 4 cm margin)
        from ervla.envs.tabletop.scene import SceneLayout

        bxy = np.array(SceneLayout(objects=()).basket_xy)
        d = sorted((float(np.linalg.norm(np.array(o.xy) - bxy)), o.name) for o in on_table)
        if d[1][0] - d[0][0] >= 0.04:
            out.append(
                QA("spatial", "Which object is nearest to the basket?", d[0][1], len(on_table), (d[0][1],))
            )
    # counting (on the table only: what a "clear the table" task needs)
    for cat, plural in CATEGORY_PLURAL.items():
        n = sum(o.kind.category == cat for o in on_table)
        if n or rng.random() < 0.3:
            out.append(
                QA(
                    "count",
                    f"How many {plural} are on the table?",
                    str(n),
                    5,
                    tuple(o.name for o in on_table if o.kind.category == cat),
                )
            )
    out.append(QA("count", "How many objects are on the table?", str(len(on_table)), 5, tuple(names)))
    out.append(
        QA("gripper", "Is the gripper open or closed?", "closed" if scene.gripper_closed else "open", 2)
    )
    if scene.focus:  # compositions: only what concerns a held-out object
        out = [x for x in out if set(x.about) & set(scene.focus)]
    return out


def select_questions(qas: list[QA], rng: np.random.Generator, k: int, max_boxes: int) -> list[QA]:
    """Up to `k` questions, round-robin over the types present (so rare types are not drowned by the
    per-object ones), at most `max_boxes` box questions, in a random order."""
    by_type: dict[str, list[QA]] = {}
    for x in qas:
        by_type.setdefault(x.type, []).append(x)
    for v in by_type.values():
        rng.shuffle(v)
    types = [t for t in QUESTION_TYPES if t in by_type]
    rng.shuffle(types)
    out: list[QA] = []
    boxes = 0
    while len(out) < k and any(by_type.get(t) for t in types):
        for t in types:
            if len(out) >= k or not by_type.get(t):
                continue
            if t == "box" and boxes >= max_boxes:
                by_type[t] = []
                continue
            out.append(by_type[t].pop())
            boxes += t == "box"
    rng.shuffle(out)
    return out
