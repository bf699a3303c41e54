"""Procedural object catalog: toy cars, fruit, cans and bottles built from MuJoCo primitives.

Every object kind carries semantic tags (category, colour, function) that the task suite queries
("the object that is not a fruit", "the item that should be thrown away"), and the few geometric facts
the scripted expert needs (footprint radius, grasp height, which yaw grasps it). Sizes are toy scale so
that everything fits the parallel-jaw gripper (<= 9 cm opening) and the cabinet's drawers (<= 10 cm tall).
Nothing is downloaded: each kind is a function from a colour to a list of MJCF geoms in the body frame
(origin on the table surface under the object's centre, z up).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

Rgb = tuple[float, float, float]

# Named colours (linear RGB in [0, 1]); the names are what instructions say.
COLORS: dict[str, Rgb] = {
    "red": (0.80, 0.10, 0.10),
    "blue": (0.12, 0.25, 0.85),
    "yellow": (0.95, 0.80, 0.10),
    "green": (0.15, 0.65, 0.20),
    "purple": (0.50, 0.20, 0.70),
    "silver": (0.72, 0.74, 0.78),
    "brown": (0.45, 0.28, 0.12),
    "orange": (0.95, 0.50, 0.08),
}


@dataclass(frozen=True)
class Geom:
    """One primitive of an object, in the object's body frame."""

    type: str  # MuJoCo geom type: box, sphere, cylinder, capsule, ellipsoid
    size: tuple[float, ...]  # MuJoCo size parameters (half-sizes / radius, half-length) in metres
    pos: tuple[float, float, float]  # centre in the body frame (m); the body origin is on the table
    rgb: Rgb  # colour
    mass: float  # kg; the object's mass is the sum over its geoms
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # orientation in the body frame (rad, xyz)
    collide: bool = True  # False for purely visual detail (stems, caps) that would only add contacts


@dataclass(frozen=True)
class ObjectKind:
    """A graspable object type: how to build it and what it means."""

    key: str  # unique id, e.g. "toy_car/blue"
    name: str  # what instructions call it, e.g. "blue toy car"; unique within a scene
    category: str  # "toy_car", "fruit", "can" or "bottle"
    color: str  # colour name (a key of COLORS)
    tags: frozenset[str]  # semantic attributes the task queries use (category, colour, function)
    geoms: tuple[Geom, ...]  # primitives in the body frame
    radius: float  # footprint radius (m) for collision-free layout sampling and drawer slots
    height: float  # total height (m) standing on the table
    grasp_z: float  # TCP height above the object's base for a top-down grasp (m)
    grasp_width: float  # object width between the fingers at the grasp (m)
    yaw_symmetric: bool  # True when any gripper yaw grasps it (round objects); else grasp across y


def _toy_car(color: str) -> ObjectKind:
    rgb = COLORS[color]
    dark = tuple(0.6 * c for c in rgb)
    geoms = [
        Geom("box", (0.040, 0.020, 0.011), (0.0, 0.0, 0.020), rgb, 0.060),
        Geom("box", (0.022, 0.018, 0.010), (-0.004, 0.0, 0.040), dark, 0.020),  # cabin
        Geom("box", (0.006, 0.016, 0.006), (0.019, 0.0, 0.040), (0.6, 0.8, 0.9), 0.001, collide=False),
    ]
    for x in (-0.025, 0.025):  # wheels: cylinders with their axis along y, inside the body's width
        for y in (-0.016, 0.016):
            geoms.append(
                Geom("cylinder", (0.011, 0.005), (x, y, 0.011), (0.08, 0.08, 0.08), 0.004, (1.5708, 0, 0))
            )
    tags = {"toy_car", "car", "toy", "vehicle", color}
    return ObjectKind(
        f"toy_car/{color}", f"{color} toy car", "toy_car", color, frozenset(tags), tuple(geoms),
        radius=0.045, height=0.050, grasp_z=0.030, grasp_width=0.040, yaw_symmetric=False,
    )  # fmt: skip


def _fruit(kind: str) -> ObjectKind:
    brown = COLORS["brown"]
    if kind == "apple":
        color, geoms = (
            "red",
            [
                Geom("sphere", (0.030,), (0, 0, 0.030), COLORS["red"], 0.080),
                Geom("cylinder", (0.003, 0.008), (0, 0, 0.062), brown, 0.001, collide=False),
            ],
        )
        r, h, gz = 0.032, 0.062, 0.032
    elif kind == "orange":
        color, geoms = "orange", [Geom("sphere", (0.032,), (0, 0, 0.032), COLORS["orange"], 0.090)]
        r, h, gz = 0.034, 0.064, 0.034
    elif kind == "lemon":
        lemon = Geom(
            "ellipsoid", (0.024, 0.024, 0.030), (0, 0, 0.024), (0.95, 0.9, 0.2), 0.06, (0, 1.5708, 0)
        )
        color, geoms = "yellow", [lemon]  # long axis along the body's x
        r, h, gz = 0.034, 0.048, 0.026
    elif kind == "pear":
        color, geoms = (
            "green",
            [
                Geom("sphere", (0.030,), (0, 0, 0.030), (0.55, 0.75, 0.20), 0.070),
                Geom("sphere", (0.020,), (0, 0, 0.060), (0.55, 0.75, 0.20), 0.020),
                Geom("cylinder", (0.003, 0.008), (0, 0, 0.083), brown, 0.001, collide=False),
            ],
        )
        r, h, gz = 0.032, 0.085, 0.035
    elif kind == "peach":
        color, geoms = "orange", [Geom("sphere", (0.029,), (0, 0, 0.029), (0.98, 0.62, 0.45), 0.070)]
        r, h, gz = 0.031, 0.058, 0.031
    else:
        raise ValueError(f"unknown fruit {kind!r}; use one of {FRUITS}")
    tags = {"fruit", "edible", kind, color}
    return ObjectKind(
        f"fruit/{kind}", kind, "fruit", color, frozenset(tags), tuple(geoms),
        radius=r, height=h, grasp_z=gz, grasp_width=2 * r - 0.004, yaw_symmetric=True,
    )  # fmt: skip


def _can(color: str) -> ObjectKind:
    geoms = (
        Geom("cylinder", (0.026, 0.040), (0, 0, 0.040), COLORS[color], 0.030),
        Geom("cylinder", (0.022, 0.003), (0, 0, 0.082), (0.8, 0.8, 0.82), 0.002, collide=False),
    )
    tags = {"can", "waste", "drink", "aluminium", "container", color}
    return ObjectKind(
        f"can/{color}", f"{color} can", "can", color, frozenset(tags), geoms,
        radius=0.030, height=0.085, grasp_z=0.055, grasp_width=0.052, yaw_symmetric=True,
    )  # fmt: skip


def _bottle(color: str) -> ObjectKind:
    rgb = COLORS[color]
    geoms = (
        Geom("cylinder", (0.022, 0.032), (0, 0, 0.032), rgb, 0.030),
        Geom("cylinder", (0.016, 0.008), (0, 0, 0.070), rgb, 0.004),  # shoulder
        Geom("cylinder", (0.009, 0.010), (0, 0, 0.086), rgb, 0.002, collide=False),  # neck
        Geom("cylinder", (0.010, 0.004), (0, 0, 0.098), (0.9, 0.9, 0.9), 0.001, collide=False),  # cap
    )
    tags = {"bottle", "waste", "drink", "plastic", "container", color}
    return ObjectKind(
        f"bottle/{color}", f"{color} bottle", "bottle", color, frozenset(tags), geoms,
        radius=0.026, height=0.102, grasp_z=0.050, grasp_width=0.044, yaw_symmetric=True,
    )  # fmt: skip


CAR_COLORS = ("red", "blue", "yellow", "green", "purple")
FRUITS = ("apple", "orange", "lemon", "pear", "peach")
CAN_COLORS = ("red", "silver", "green")
BOTTLE_COLORS = ("blue", "green", "brown")

_BUILDERS: tuple[tuple[Callable[[str], ObjectKind], tuple[str, ...]], ...] = (
    (_toy_car, CAR_COLORS),
    (_fruit, FRUITS),
    (_can, CAN_COLORS),
    (_bottle, BOTTLE_COLORS),
)

# Every object kind by key, in a fixed order (sampling is deterministic under a seed).
CATALOG: dict[str, ObjectKind] = {k.key: k for build, args in _BUILDERS for k in map(build, args)}


def object_kind(key: str) -> ObjectKind:
    """The catalog entry for `key` (e.g. "can/red"); the error lists the valid keys."""
    try:
        return CATALOG[key]
    except KeyError:
        raise KeyError(f"unknown object kind {key!r}; known kinds are {sorted(CATALOG)}") from None
