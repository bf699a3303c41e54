"""The task suite: two families x four tiers x five instructions, mirroring the paper's real-robot suite.

Families: "drawer" (drawer placing) and "clearing" (table clearing into the basket). Tiers: "basic"
(clean scene, explicit names), "distractors" (irrelevant or look-alike objects), "semantic" (attribute,
function or spatial references), "long_horizon" (several objects and receptacles). A task is data, not
code: what to spawn (tag queries with counts), which objects must end where (goals), and which must stay
on the table. Targets are resolved against the sampled scene, so "the object that is not a fruit" is
whichever object the seed put there. Success and progress are computed from simulator state in
`ervla.envs.tabletop.goals`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ervla.envs.tabletop.catalog import ObjectKind

Family = Literal["drawer", "clearing"]
Tier = Literal["basic", "distractors", "semantic", "long_horizon"]
FAMILIES: tuple[str, ...] = ("drawer", "clearing")
TIERS: tuple[str, ...] = ("basic", "distractors", "semantic", "long_horizon")
Receptacle = Literal["basket", "drawer", "upper drawer", "lower drawer"]  # "drawer" = either drawer
Select = Literal["all", "leftmost", "rightmost"]


@dataclass(frozen=True)
class Query:
    """Selects object kinds by semantic tags (see `ervla.envs.tabletop.catalog`)."""

    all_of: frozenset[str] = frozenset()  # the kind must carry every one of these tags
    none_of: frozenset[str] = frozenset()  # ... and none of these

    def matches(self, kind: ObjectKind) -> bool:
        return self.all_of <= kind.tags and not (self.none_of & kind.tags)


def q(*all_of: str, no: tuple[str, ...] | str = ()) -> Query:
    """Shorthand: q("toy_car", "blue"), q(no="fruit")."""
    return Query(frozenset(all_of), frozenset((no,) if isinstance(no, str) else no))


@dataclass(frozen=True)
class Spawn:
    """Put `count` distinct objects matching `query` on the table."""

    query: Query  # which kinds may be drawn
    count: tuple[int, int] = (1, 1)  # inclusive range of how many, drawn per episode


@dataclass(frozen=True)
class Goal:
    """The objects selected by `objects` (among those spawned) must end in `receptacle`."""

    objects: Query  # which spawned objects this goal is about
    receptacle: Receptacle  # where they must end up
    select: Select = "all"  # "leftmost"/"rightmost": only the one with the largest/smallest y (robot's left)


@dataclass(frozen=True)
class TaskSpec:
    """One instruction of the suite."""

    task_id: str  # "<family>/<tier>/<slug>", the name `ervla.envs.tabletop.make` accepts
    instruction: str  # the canonical instruction (paraphrased only under the language perturbation)
    spawns: tuple[Spawn, ...]  # what is on the table (the goals' targets and the tier's distractors)
    goals: tuple[Goal, ...]  # where objects must end
    keep_on_table: Query | None = None  # spawned objects matching this must stay on the table

    @property
    def family(self) -> str:
        return self.task_id.split("/")[0]

    @property
    def tier(self) -> str:
        return self.task_id.split("/")[1]


def _t(task_id: str, instruction: str, spawns, goals, keep: Query | None = None) -> TaskSpec:
    return TaskSpec(task_id, instruction, tuple(spawns), tuple(goals), keep)


def _s(query: Query, lo: int = 1, hi: int | None = None) -> Spawn:
    return Spawn(query, (lo, lo if hi is None else hi))


CAR, FRUIT, CAN, BOTTLE, WASTE, TOY = q("toy_car"), q("fruit"), q("can"), q("bottle"), q("waste"), q("toy")
NON_WASTE, NON_TOY, NON_FRUIT = q(no="waste"), q(no="toy"), q(no="fruit")

_D, _C = "drawer", "clearing"
_SUITE: tuple[TaskSpec, ...] = (
    # --- drawer placing ---------------------------------------------------------------------------
    _t(f"{_D}/basic/blue_car", "Put the blue toy car into the drawer.", [_s(q("toy_car", "blue"))],
       [Goal(q("toy_car", "blue"), "drawer")]),
    _t(f"{_D}/basic/red_car", "Put the red toy car into the drawer.", [_s(q("toy_car", "red"))],
       [Goal(q("toy_car", "red"), "drawer")]),
    _t(f"{_D}/basic/yellow_car", "Put the yellow toy car into the drawer.", [_s(q("toy_car", "yellow"))],
       [Goal(q("toy_car", "yellow"), "drawer")]),
    _t(f"{_D}/basic/green_car_upper", "Put the green toy car into the upper drawer.",
       [_s(q("toy_car", "green"))], [Goal(q("toy_car", "green"), "upper drawer")]),
    _t(f"{_D}/basic/apple_lower", "Put the apple into the lower drawer.", [_s(q("apple"))],
       [Goal(q("apple"), "lower drawer")]),
    _t(f"{_D}/distractors/car_among_fruit", "Put the toy car into the drawer.", [_s(CAR), _s(FRUIT, 2, 3)],
       [Goal(CAR, "drawer")]),
    _t(f"{_D}/distractors/blue_among_cars", "Put the blue toy car into the drawer.",
       [_s(q("toy_car", "blue")), _s(q("toy_car", no="blue"), 1, 2)], [Goal(q("toy_car", "blue"), "drawer")]),
    _t(f"{_D}/distractors/car_among_drinks", "Put the toy car into the drawer.",
       [_s(CAR), _s(CAN), _s(BOTTLE)], [Goal(CAR, "drawer")]),
    _t(f"{_D}/distractors/red_car_upper", "Put the red toy car into the upper drawer.",
       [_s(q("toy_car", "red")), _s(q("toy_car", no="red")), _s(FRUIT)],
       [Goal(q("toy_car", "red"), "upper drawer")]),
    _t(f"{_D}/distractors/apple_among_fruit", "Put the apple into the drawer.",
       [_s(q("apple")), _s(q("fruit", no="apple"), 2)], [Goal(q("apple"), "drawer")]),
    _t(f"{_D}/semantic/not_fruit", "Put away the object that is not a fruit.", [_s(CAR), _s(FRUIT, 2)],
       [Goal(NON_FRUIT, "drawer")]),
    _t(f"{_D}/semantic/toy_lower", "Put the toy into the lower drawer.", [_s(TOY), _s(NON_TOY, 1, 2)],
       [Goal(TOY, "lower drawer")]),
    _t(f"{_D}/semantic/toy_above_lower", "Put the toy into the drawer above the lower one.",
       [_s(TOY), _s(NON_TOY, 1, 2)], [Goal(TOY, "upper drawer")]),
    _t(f"{_D}/semantic/banana_coloured_car",
       "Put the toy car that has the colour of a banana into the drawer.",
       [_s(q("toy_car", "yellow")), _s(q("toy_car", no="yellow"), 1, 2)],
       [Goal(q("toy_car", "yellow"), "drawer")]),
    _t(f"{_D}/semantic/edible_lower", "Put the thing you can eat into the lower drawer.",
       [_s(FRUIT), _s(NON_FRUIT, 1, 2)], [Goal(FRUIT, "lower drawer")]),
    _t(f"{_D}/long_horizon/nontoys_upper_toys_second",
       "Put the non-toy items into the upper drawer, and put the toys into the second drawer.",
       [_s(TOY), _s(NON_TOY, 2)], [Goal(NON_TOY, "upper drawer"), Goal(TOY, "lower drawer")]),
    _t(f"{_D}/long_horizon/cars_upper_keep_fruit",
       "Put all toy cars into the upper drawer while leaving the fruits on the table.",
       [_s(CAR, 2), _s(FRUIT, 1, 2)], [Goal(CAR, "upper drawer")], keep=FRUIT),
    _t(f"{_D}/long_horizon/fruits_lower", "Put all fruits into the lower drawer.",
       [_s(FRUIT, 2), _s(NON_FRUIT)], [Goal(FRUIT, "lower drawer")]),
    _t(f"{_D}/long_horizon/red_blue_cars_lower", "Put the red and the blue toy cars into the lower drawer.",
       [_s(q("toy_car", "red")), _s(q("toy_car", "blue")), _s(q("toy_car", no=("red", "blue")))],
       [Goal(q("toy_car", "red"), "lower drawer"), Goal(q("toy_car", "blue"), "lower drawer")]),
    _t(f"{_D}/long_horizon/apple_upper_car_lower",
       "Put the apple into the upper drawer, then put the toy car into the lower drawer.",
       [_s(q("apple")), _s(CAR), _s(q("waste"))],
       [Goal(q("apple"), "upper drawer"), Goal(CAR, "lower drawer")]),
    # --- table clearing ---------------------------------------------------------------------------
    _t(f"{_C}/basic/empty_can", "Put the empty can into the basket.", [_s(CAN)], [Goal(CAN, "basket")]),
    _t(f"{_C}/basic/bottle", "Put the bottle into the basket.", [_s(BOTTLE)], [Goal(BOTTLE, "basket")]),
    _t(f"{_C}/basic/red_can", "Put the red can into the basket.", [_s(q("can", "red"))],
       [Goal(q("can", "red"), "basket")]),
    _t(f"{_C}/basic/green_bottle", "Put the green bottle into the basket.", [_s(q("bottle", "green"))],
       [Goal(q("bottle", "green"), "basket")]),
    _t(f"{_C}/basic/blue_bottle", "Put the blue bottle into the basket.", [_s(q("bottle", "blue"))],
       [Goal(q("bottle", "blue"), "basket")]),
    _t(f"{_C}/distractors/can_among_fruit_bottles", "Put the can into the basket.",
       [_s(CAN), _s(FRUIT, 1, 2), _s(BOTTLE)], [Goal(CAN, "basket")]),
    _t(f"{_C}/distractors/clear_bottle_cars", "Clear the bottle from the table.", [_s(BOTTLE), _s(CAR, 2)],
       [Goal(BOTTLE, "basket")]),
    _t(f"{_C}/distractors/red_can_among_cans", "Put the red can into the basket.",
       [_s(q("can", "red")), _s(q("can", no="red"), 1, 2)], [Goal(q("can", "red"), "basket")]),
    _t(f"{_C}/distractors/bottle_among_cans_fruit", "Put the bottle into the basket.",
       [_s(BOTTLE), _s(CAN), _s(FRUIT)], [Goal(BOTTLE, "basket")]),
    _t(f"{_C}/distractors/green_bottle_among", "Put the green bottle into the basket.",
       [_s(q("bottle", "green")), _s(q("bottle", no="green")), _s(CAR)],
       [Goal(q("bottle", "green"), "basket")]),
    _t(f"{_C}/semantic/thrown_away", "Remove the item that should be thrown away.",
       [_s(WASTE), _s(NON_WASTE, 2)], [Goal(WASTE, "basket")]),
    _t(f"{_C}/semantic/messy", "This table is too messy.", [_s(WASTE), _s(NON_WASTE, 2)],
       [Goal(WASTE, "basket")]),
    _t(f"{_C}/semantic/not_a_can", "Throw away the drink container that is not a can.",
       [_s(BOTTLE), _s(CAN, 1, 2)], [Goal(BOTTLE, "basket")]),
    _t(f"{_C}/semantic/aluminium", "Put the item made of aluminium into the basket.",
       [_s(CAN), _s(BOTTLE), _s(FRUIT)], [Goal(CAN, "basket")]),
    _t(f"{_C}/semantic/left_can", "Throw the can on the left into the basket.",
       [_s(CAN, 2), _s(NON_WASTE, 0, 1)], [Goal(CAN, "basket", select="leftmost")]),
    _t(f"{_C}/long_horizon/all_waste",
       "Clear all waste items from the table and place them into the basket.",
       [_s(WASTE, 2, 3), _s(NON_WASTE, 1, 2)], [Goal(WASTE, "basket")]),
    _t(f"{_C}/long_horizon/all_cans", "Put all cans into the basket.",
       [_s(CAN, 2), _s(BOTTLE), _s(FRUIT, 0, 1)], [Goal(CAN, "basket")]),
    _t(f"{_C}/long_horizon/bottles_keep_cans",
       "Put all bottles into the basket and leave the cans on the table.",
       [_s(BOTTLE, 2), _s(CAN, 1, 2)], [Goal(BOTTLE, "basket")], keep=CAN),
    _t(f"{_C}/long_horizon/waste_and_car",
       "Throw the waste into the basket and put the toy car into the drawer.",
       [_s(WASTE, 2), _s(CAR)], [Goal(WASTE, "basket"), Goal(CAR, "drawer")]),
    _t(f"{_C}/long_horizon/waste_basket_fruit_lower",
       "Put the waste into the basket, and put the fruit into the lower drawer.",
       [_s(WASTE, 1, 2), _s(FRUIT)], [Goal(WASTE, "basket"), Goal(FRUIT, "lower drawer")]),
)  # fmt: skip

TASKS: dict[str, TaskSpec] = {t.task_id: t for t in _SUITE}


def tier_tasks(family: str, tier: str) -> tuple[TaskSpec, ...]:
    """The tasks of one family and tier, in suite order."""
    if family not in FAMILIES or tier not in TIERS:
        raise ValueError(f"unknown family/tier {family!r}/{tier!r}; families are {FAMILIES}, tiers {TIERS}")
    return tuple(t for t in _SUITE if t.family == family and t.tier == tier)


def resolve_tasks(name: str) -> tuple[TaskSpec, ...]:
    """Tasks named by `name`: a task id, "<family>/<tier>", "<family>", or "all"."""
    if name in TASKS:
        return (TASKS[name],)
    parts = name.split("/")
    found = tuple(
        t
        for t in _SUITE
        if name == "all" or (len(parts) <= 2 and t.task_id.split("/")[: len(parts)] == parts)
    )
    if not found:
        raise KeyError(
            f"unknown task {name!r}; use a task id such as {next(iter(TASKS))!r}, '<family>/<tier>' "
            f"(families {FAMILIES}, tiers {TIERS}), a family, or 'all'"
        )
    return found
