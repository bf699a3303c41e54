"""Seeded perturbations along seven axes (after LIBERO-Plus), each with a strength knob in [0, 1].

All are off by default (strength 0), so training data is generated without them; evaluation turns any
combination on. Each axis draws from its own random stream, derived from the episode seed and the axis
name, so switching one axis on changes what that axis controls and nothing else: the same seed gives the
same objects, instruction, cameras, lights and robot start on every other axis.

Strength 1 means (each draw is uniform within the bound, scaled linearly by the strength):
  camera      static cameras orbit up to 15 deg in azimuth and 8 deg in elevation around their target,
              move up to 12 % closer/farther, aim up to 3 cm off, change fovy up to 5 deg, roll 0.05 rad
  robot_init  start TCP offset up to (10, 12, 8) cm, yaw up to 0.5 rad, roll/pitch up to 0.15 rad,
              jaws start up to half closed
  language    each rewrite family (verb/preposition wording, noun synonyms, a polite frame) is applied
              with probability = strength; at 1 every applicable rewrite is made
  lighting    key light intensity +-50 %, direction tilted up to 35 deg, colour tint up to 0.25,
              ambient and headlight +-0.2
  table       table colour shifted up to 0.35 per channel, texture swapped for a checker or gradient
              with probability = strength, floor colour shifted up to 0.3
  noise       Gaussian noise on observations only: RGB sigma 12 (uint8 units), EE position 5 mm,
              EE rotation 0.03 rad, gripper 0.03
  layout      objects jittered up to 6 cm, cabinet/basket shifted up to 4 cm, round(3 * strength) extra
              distractors (never ones the instruction could refer to)
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.tabletop.scene import Appearance, CameraPose

AXES = ("camera", "robot_init", "language", "lighting", "table", "noise", "layout")


def stream(seed: int, name: str) -> np.random.Generator:
    """An independent, reproducible random stream for (episode seed, purpose)."""
    return np.random.default_rng(
        np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFF, zlib.crc32(name.encode())])
    )


@dataclass(frozen=True)
class Perturbations:
    """Strength per axis in [0, 1]; 0 = off. See the module docstring for what 1 means on each axis."""

    camera: float = 0.0  # static camera viewpoint
    robot_init: float = 0.0  # robot initial state (TCP pose, jaw opening)
    language: float = 0.0  # paraphrases of the instruction
    lighting: float = 0.0  # key light intensity, direction, colour; ambient
    table: float = 0.0  # table texture/colour and background (floor) colour
    noise: float = 0.0  # sensor noise on images and proprioception
    layout: float = 0.0  # object layout jitter, receptacle shift, extra distractors

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"perturbation {f.name!r} is {v!r}; give a strength in [0, 1] (0 = off)")

    @property
    def active(self) -> dict[str, float]:
        """The axes that are on, with their strengths."""
        return {a: getattr(self, a) for a in AXES if getattr(self, a) > 0}

    @classmethod
    def parse(cls, text: str) -> Perturbations:
        """From "camera=0.5,lighting=1" (or "all=0.3", or "" for none)."""
        kw: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, val = part.partition("=")
            if not sep:
                raise ValueError(f"perturbation {part!r} needs a strength, e.g. '{part}=0.5'")
            keys = AXES if key.strip() == "all" else (key.strip(),)
            for k in keys:
                if k not in AXES:
                    raise ValueError(f"unknown perturbation axis {k!r}; axes are {AXES} (or 'all')")
                kw[k] = float(val)
        return cls(**kw)


def uniform_sym(rng: np.random.Generator, bound, size=None) -> np.ndarray:
    """Uniform draws in [-bound, bound]."""
    return rng.uniform(-1.0, 1.0, size=size) * np.asarray(bound)


# --- camera ---------------------------------------------------------------------------------------
def perturb_camera(cam: CameraPose, s: float, rng: np.random.Generator) -> CameraPose:
    """Orbit the camera around its target, change distance, aim, fovy and roll."""
    target = np.asarray(cam.target) + uniform_sym(rng, 0.03 * s, 3)
    v = np.asarray(cam.eye) - np.asarray(cam.target)
    r = np.linalg.norm(v)
    az, el = np.arctan2(v[1], v[0]), np.arcsin(v[2] / r)
    az += np.deg2rad(15.0) * s * rng.uniform(-1, 1)
    el = np.clip(el + np.deg2rad(8.0) * s * rng.uniform(-1, 1), np.deg2rad(10), np.deg2rad(85))
    r *= 1.0 + 0.12 * s * rng.uniform(-1, 1)
    eye = target + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    fovy = cam.fovy + 5.0 * s * rng.uniform(-1, 1)
    roll = cam.roll + 0.05 * s * rng.uniform(-1, 1)
    return replace(
        cam, eye=tuple(eye.tolist()), target=tuple(target.tolist()), fovy=float(fovy), roll=float(roll)
    )


# --- robot initial state ----------------------------------------------------------------------------
def perturb_robot(ee_pos, ee_euler, s: float, rng: np.random.Generator):
    """(pos, euler, closure) of a perturbed start: offset TCP, tilted/yawed jaws, partly closed."""
    pos = np.asarray(ee_pos) + uniform_sym(rng, np.array([0.10, 0.12, 0.08]) * s, 3)
    pos[2] = max(pos[2], 0.15)  # never start inside the objects
    off = uniform_sym(rng, np.array([0.15, 0.15, 0.5]) * s, 3)
    rot = Rotation.from_euler("xyz", off) * Rotation.from_euler("xyz", ee_euler)
    closure = float(rng.uniform(0.0, 0.5 * s))
    return tuple(pos.tolist()), tuple(rot.as_euler("xyz").tolist()), closure


# --- lighting and table -----------------------------------------------------------------------------
def _clip3(x) -> tuple[float, float, float]:
    return tuple(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0).tolist())


def perturb_lighting(ap: Appearance, s: float, rng: np.random.Generator) -> Appearance:
    scale = 1.0 + 0.5 * s * rng.uniform(-1, 1)
    tint = 1.0 + uniform_sym(rng, 0.25 * s, 3)
    d = np.asarray(ap.light_dir, dtype=np.float64)
    d /= np.linalg.norm(d)
    axis = np.cross(d, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    d = Rotation.from_rotvec(axis * np.deg2rad(35.0) * s * rng.uniform(0, 1)).apply(d)
    d[2] = min(d[2], -0.2)  # keep it shining down onto the table
    amb = np.asarray(ap.ambient) + 0.2 * s * rng.uniform(-1, 1)
    head = float(np.clip(ap.headlight + 0.2 * s * rng.uniform(-1, 1), 0.0, 1.0))
    return replace(
        ap,
        light_diffuse=_clip3(np.asarray(ap.light_diffuse) * scale * tint),
        light_dir=tuple(d.tolist()),
        ambient=_clip3(amb),
        headlight=head,
    )


def perturb_table(ap: Appearance, s: float, rng: np.random.Generator) -> Appearance:
    rgb = _clip3(np.asarray(ap.table_rgb) + uniform_sym(rng, 0.35 * s, 3))
    rgb2 = _clip3(np.asarray(rgb) * rng.uniform(0.6, 0.9))
    texture = ap.table_texture
    if rng.uniform() < s:
        texture = str(rng.choice(["checker", "gradient"]))
        rgb2 = _clip3(rng.uniform(0.1, 0.9, 3))
    floor = _clip3(np.asarray(ap.floor_rgb) + uniform_sym(rng, 0.3 * s, 3))
    return replace(
        ap,
        table_rgb=rgb,
        table_rgb2=rgb2,
        table_texture=texture,
        table_texrepeat=float(ap.table_texrepeat * rng.uniform(1 - 0.5 * s, 1 + s)),
        floor_rgb=floor,
    )


# --- language -----------------------------------------------------------------------------------------
_WORDING = (  # verb and preposition rewording (meaning-preserving)
    (r"^Put ", ("Place ", "Move ", "Set ")),
    (r"\binto the\b", ("in the", "inside the")),
    (r"^Throw ", ("Toss ",)),
    (r"^Clear ", ("Take ",)),
    (r"^Remove ", ("Get rid of ",)),
    (r"^This table is too messy\.$", ("The table is too messy.", "This table is a mess.")),
)
_SYNONYMS = (  # noun-phrase synonyms
    (r"\btoy cars\b", ("toy vehicles", "model cars")),
    (r"\btoy car\b", ("toy vehicle", "model car", "little car")),
    (r"\bbasket\b", ("bin", "waste basket")),
    (r"\bupper drawer\b", ("top drawer",)),
    (r"\blower drawer\b", ("bottom drawer",)),
    (r"\bthe drawer\b(?! above)", ("the cabinet drawer",)),
    (r"\bbottles\b", ("plastic bottles",)),
    (r"\bbottle\b", ("plastic bottle",)),
    (r"\b(the|empty|red|green|silver) can\b", (r"\1 soda can", r"\1 tin can")),
    (r"\bfruits\b", ("pieces of fruit",)),
)
_IMPERATIVE_FRAMES = ("Please {lc}", "Could you {lc_q}?", "Can you {lc_q}?", "I would like you to {lc}")
_DECLARATIVE_FRAMES = ("Hey, {lc}", "Look, {lc}", "{s} Can you help?")


def _rewrite(text: str, rules, rng: np.random.Generator) -> str:
    for pattern, choices in rules:
        if re.search(pattern, text):
            text = re.sub(pattern, str(rng.choice(list(choices))), text, count=1)
    return text


def paraphrase(instruction: str, s: float, rng: np.random.Generator) -> str:
    """A meaning-preserving rewording of `instruction`; each rewrite family applies with probability s."""
    text = instruction
    # Draw all three coins first so that the strength alone decides which families apply.
    coins = rng.uniform(size=3) < s
    if coins[0]:
        text = _rewrite(text, _WORDING, rng)
    if coins[1]:
        text = _rewrite(text, _SYNONYMS, rng)
    if coins[2]:
        lc = text[0].lower() + text[1:]
        imperative = not instruction.startswith("This ")
        frame = str(rng.choice(list(_IMPERATIVE_FRAMES if imperative else _DECLARATIVE_FRAMES)))
        text = frame.format(s=text, lc=lc, lc_q=lc.rstrip("."))
    return text


# --- sensor noise -------------------------------------------------------------------------------------
def noisy_image(img: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 -> same with Gaussian noise of sigma 12 * s."""
    noise = rng.normal(0.0, 12.0 * s, size=img.shape)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def noisy_proprio(pos: np.ndarray, rot: np.ndarray, grip: float, s: float, rng: np.random.Generator):
    """Noisy copies of EE position (3,), rotation (3, 3) and gripper closure."""
    pos = pos + rng.normal(0.0, 0.005 * s, 3)
    rot = Rotation.from_rotvec(rng.normal(0.0, 0.03 * s, 3)).as_matrix() @ rot
    grip = float(np.clip(grip + rng.normal(0.0, 0.03 * s), 0.0, 1.0))
    return pos, rot, grip
