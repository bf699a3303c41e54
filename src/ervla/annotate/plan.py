"""Episode-level planning (paper B.1): goal, plan, the subtask of every segment and anchor reasoning.

Every backend answers the same `PlanRequest` (instruction, segments, gripper events, vocabulary, anchor
frames, and keyframes for VLMs) with the same JSON answer, validated by `parse_answer`:

    {"goal": str,
     "plan": [{"id": 1, "subtask": str}, ...],             ids 1..n in execution order
     "segments": [{"segment": i, "subtask_id": j}, ...],  every segment once; ids non-decreasing, all used
     "reasoning": [{"frame": a, "text": str}, ...]}        one per anchor frame

Subtask spans are unions of consecutive segments; reasoning is written on anchor frames (the first frame
of every segment, plus one every `anchor_interval` steps inside long segments) and reused by the following
frames of the same span. The `rule` backend (here) is deterministic and offline; `openai` and
`transformers` live in `plan_vlm`.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ervla.annotate.config import PlanConfig
from ervla.annotate.segment import GripperEvent, Segment

ANSWER_SCHEMA: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["goal", "plan", "segments", "reasoning"],
    "properties": {
        "goal": {"type": "string"},
        "plan": {
            "type": "array",
            "items": {
                "type": "object",
                "additionalProperties": False,
                "required": ["id", "subtask"],
                "properties": {"id": {"type": "integer"}, "subtask": {"type": "string"}},
            },
        },
        "segments": {
            "type": "array",
            "items": {
                "type": "object",
                "additionalProperties": False,
                "required": ["segment", "subtask_id"],
                "properties": {"segment": {"type": "integer"}, "subtask_id": {"type": "integer"}},
            },
        },
        "reasoning": {
            "type": "array",
            "items": {
                "type": "object",
                "additionalProperties": False,
                "required": ["frame", "text"],
                "properties": {"frame": {"type": "integer"}, "text": {"type": "string"}},
            },
        },
    },
}


class PlanError(ValueError):
    """A planner answer failed validation; the message says what to fix (it is sent back to a VLM)."""


@dataclass(frozen=True)
class Subtask:
    """One entry of the plan and the steps it covers."""

    id: int  # 1-based position in the plan
    name: str  # e.g. "grasp the red block"
    start: int  # first step of its span
    end: int  # last step of its span (inclusive; the frame JSON's subtask_end)


@dataclass(frozen=True)
class EpisodePlan:
    """A validated episode plan."""

    goal: str  # Understanding.goal
    subtasks: tuple[Subtask, ...]  # contiguous spans covering [0, T)
    reasoning: tuple[tuple[int, str], ...]  # (anchor frame, subtask_reasoning), sorted by frame
    backend: str  # which planner produced it
    calls: int = 0  # model requests made for this episode (rule and cache hits: 0)
    cached: bool = False  # answered from the content-keyed cache
    fallback: bool = False  # a VLM failed (invalid answers or endpoint errors) and the rule plan was used
    reason: str = ""  # why the fallback happened (empty otherwise)

    @property
    def source(self) -> str:
        """Provenance written into every frame: "vlm", "rule" (the rule backend) or "fallback"."""
        return "fallback" if self.fallback else ("rule" if self.backend == "rule" else "vlm")

    def plan_list(self) -> list[dict[str, Any]]:
        """Planning.plan of the frame JSON."""
        return [{"id": s.id, "subtask": s.name} for s in self.subtasks]

    def per_frame(self, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T,) subtask index, (T,) span end (inclusive), (T,) index into `reasoning` (-1: none)."""
        starts = np.array([s.start for s in self.subtasks])
        ends = np.array([s.end for s in self.subtasks])
        t = np.arange(T)
        k = np.searchsorted(starts, t, side="right") - 1
        anchors = np.array([a for a, _ in self.reasoning], dtype=np.int64)
        if len(anchors) == 0:
            return k, ends[k], np.full(T, -1)
        r = np.searchsorted(anchors, t, side="right") - 1
        # reuse only within the span: an anchor before the span start belongs to another subtask
        ok = (r >= 0) & (anchors[np.maximum(r, 0)] >= starts[k])
        return k, ends[k], np.where(ok, r, -1)


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """Everything a planner sees about one episode."""

    instruction: str  # the task text
    length: int  # T
    fps: float  # steps per second
    arms: tuple[str, ...]  # arm names
    segments: tuple[Segment, ...]  # from the segmenter
    events: tuple[GripperEvent, ...]  # gripper transitions
    anchors: tuple[int, ...]  # frames that need reasoning
    vocabulary: tuple[str, ...] = ()  # candidate objects
    contacts: tuple[str | None, ...] = ()  # per close event: the object at the gripper (boxes), or None
    closed_at: dict[int, bool] = field(default_factory=dict)  # anchor -> gripper closed (any arm)
    visible: dict[int, tuple[str, ...]] = field(default_factory=dict)  # anchor -> objects seen
    keyframes: tuple[tuple[str, int, np.ndarray], ...] = ()  # (view, frame, image) for VLMs
    episode_key: str = ""  # content hash of the episode (cache key ingredient)


def anchor_frames(segments: tuple[Segment, ...], interval: int) -> tuple[int, ...]:
    """First frame of every segment plus one every `interval` steps inside it."""
    out: list[int] = []
    for s in segments:
        out += list(range(s.start, s.end, interval))
    return tuple(out)


# ============================================================================================ answers =====
def parse_answer(obj: Any, req: PlanRequest, backend: str, calls: int = 0, cached: bool = False):
    """A decoded JSON answer -> EpisodePlan, or PlanError naming the first problem."""
    if not isinstance(obj, dict):
        raise PlanError("the answer must be a JSON object with keys goal, plan, segments, reasoning")
    missing = {"goal", "plan", "segments", "reasoning"} - set(obj)
    if missing:
        raise PlanError(f"the answer is missing keys {sorted(missing)}")
    goal = obj["goal"]
    if not isinstance(goal, str) or not goal.strip():
        raise PlanError("goal must be a non-empty string")
    plan = obj["plan"]
    if not isinstance(plan, list) or not plan:
        raise PlanError("plan must be a non-empty list of {id, subtask}")
    names: dict[int, str] = {}
    for i, p in enumerate(plan):
        if (
            not isinstance(p, dict)
            or not isinstance(p.get("id"), int)
            or not isinstance(p.get("subtask"), str)
        ):
            raise PlanError(f"plan[{i}] must be {{'id': int, 'subtask': str}}, got {p!r}")
        if p["id"] != i + 1:
            raise PlanError(f"plan ids must be 1..{len(plan)} in order; plan[{i}].id is {p['id']}")
        if not p["subtask"].strip():
            raise PlanError(f"plan[{i}].subtask is empty")
        names[p["id"]] = p["subtask"].strip()
    S = len(req.segments)
    seg_ids: dict[int, int] = {}
    for i, s in enumerate(obj["segments"] if isinstance(obj["segments"], list) else []):
        if (
            not isinstance(s, dict)
            or not isinstance(s.get("segment"), int)
            or not isinstance(s.get("subtask_id"), int)
        ):
            raise PlanError(f"segments[{i}] must be {{'segment': int, 'subtask_id': int}}, got {s!r}")
        if not 0 <= s["segment"] < S or s["segment"] in seg_ids:
            raise PlanError(f"segments[{i}].segment is {s['segment']}; give every segment 0..{S - 1} once")
        if s["subtask_id"] not in names:
            raise PlanError(f"segments[{i}].subtask_id {s['subtask_id']} is not a plan id")
        seg_ids[s["segment"]] = s["subtask_id"]
    if len(seg_ids) != S:
        raise PlanError(f"segments must assign all {S} segments (0..{S - 1}); got {sorted(seg_ids)}")
    order = [seg_ids[i] for i in range(S)]
    if any(b < a for a, b in itertools.pairwise(order)):
        raise PlanError(f"subtask ids must not decrease along the segments; got {order}")
    if sorted(set(order)) != list(range(1, len(names) + 1)):
        raise PlanError(f"every plan id must cover at least one segment; segments use {sorted(set(order))}")
    reasons: dict[int, str] = {}
    for i, r in enumerate(obj["reasoning"] if isinstance(obj["reasoning"], list) else []):
        if (
            not isinstance(r, dict)
            or not isinstance(r.get("frame"), int)
            or not isinstance(r.get("text"), str)
        ):
            raise PlanError(f"reasoning[{i}] must be {{'frame': int, 'text': str}}, got {r!r}")
        if r["text"].strip():
            reasons[r["frame"]] = r["text"].strip()
    lost = [a for a in req.anchors if a not in reasons]
    if lost:
        raise PlanError(f"reasoning is missing for anchor frames {lost}; write one text per anchor")
    spans = []
    for j in range(1, len(names) + 1):
        segs = [req.segments[i] for i in range(S) if order[i] == j]
        spans.append(Subtask(j, names[j], segs[0].start, segs[-1].end - 1))
    reasoning = tuple((a, reasons[a]) for a in sorted(req.anchors))
    return EpisodePlan(goal.strip(), tuple(spans), reasoning, backend, calls, cached)


# ======================================================================================== instruction =====
_PREPS = ("on top of", "in front of", "next to", "inside of", "into", "onto", "inside", "beside", "behind")
_PREPS += ("under", "near", "toward", "towards", "on", "in", "to", "from", "at")
_PARTICLES = {"up", "down", "on", "off", "over", "out", "away"}
_ARTICLE = re.compile(r"\b(the|a|an)\s+")


@dataclass(frozen=True)
class Clause:
    """One imperative of an instruction: verb, object, optional preposition and target."""

    verb: str  # "put", "pick up", "turn on"
    obj: str  # "red block"
    prep: str = ""  # "next to"
    target: str = ""  # "green bowl"


def normalize_goal(text: str) -> str:
    """Instruction -> goal text: trimmed, lower-case first letter, no trailing period."""
    t = " ".join(text.strip().split()).rstrip(".!")
    return t[:1].lower() + t[1:] if t else t


def parse_instruction(text: str) -> list[Clause]:
    """'turn on the stove and put the moka pot on it' -> [Clause(turn on, stove), Clause(put, moka pot, on,
    stove)]; pronouns ("it", "them") resolve to the previous clause's object."""
    out: list[Clause] = []
    for part in re.split(
        r"\s*(?:,\s*)?(?:\band then\b|\bthen\b|\band\b|;|\.)\s*", normalize_goal(text).lower()
    ):
        words = part.split()
        if len(words) < 2:
            continue
        verb, rest = words[0], words[1:]
        if rest and rest[0] in _PARTICLES and len(rest) > 1:
            verb, rest = f"{verb} {rest[0]}", rest[1:]
        body = " ".join(rest)
        obj, prep, target = body, "", ""
        for p in _PREPS:
            m = re.search(rf"\s\b{re.escape(p)}\b\s", f" {body} ")
            if m and m.start() > 0:
                obj, prep, target = body[: m.start() - 1], p, body[m.end() - 1 :]
                break
        obj, target = _ARTICLE.sub("", obj).strip(), _ARTICLE.sub("", target).strip()
        if obj in ("it", "them") and out:
            obj = out[-1].obj
        if target in ("it", "them") and out:
            target = out[-1].obj
        if obj:
            out.append(Clause(verb, obj, prep, target))
    return out


def same_object(a: str, b: str) -> bool:
    """Loose match of object names: 'upper drawer' ~ 'drawer', 'red block' ~ 'the red block'."""
    ta, tb = set(a.lower().split()), set(b.lower().split())
    return bool(ta and tb) and (ta <= tb or tb <= ta)


# =========================================================================================== rule =========
def _cycles(events: tuple[GripperEvent, ...]) -> list[tuple[GripperEvent, GripperEvent | None]]:
    """Close events paired with the next open event of the same arm, in close order."""
    out = []
    for i, e in enumerate(events):
        if e.kind != "close":
            continue
        nxt = next((o for o in events[i + 1 :] if o.arm == e.arm and o.kind == "open"), None)
        out.append((e, nxt))
    return out


def _transport_name(obj: str, clauses: list[Clause], seen: int, cfg: PlanConfig) -> str:
    for c in clauses:
        if same_object(obj, c.obj):
            if c.verb in ("pick", "pick up", "lift", "grab", "grasp", "take"):
                return f"lift the {obj}"
            tail = f" {c.prep} the {c.target}" if c.target else ""
            return f"{c.verb} the {obj}{tail}"
    if any(k in obj for k in cfg.articulated):
        return f"{'close' if seen % 2 else 'open'} the {obj}"
    return f"move the {obj}"


def rule_plan(req: PlanRequest, cfg: PlanConfig) -> EpisodePlan:
    """Deterministic plan from gripper cycles: approach X, grasp X, <transport X>, release X and retreat."""
    clauses = parse_instruction(req.instruction)
    goal = normalize_goal(req.instruction) or "complete the task"
    S = len(req.segments)
    starts = np.array([s.start for s in req.segments])
    seg_of = lambda f: int(np.searchsorted(starts, f, side="right") - 1)  # noqa: E731
    names: list[str | None] = [None] * S
    holding: dict[int, str] = {}  # segment -> object held during it (reasoning)
    seen: dict[str, int] = {}
    suffix = (lambda arm: f" with the {arm} arm") if len(req.arms) > 1 else (lambda arm: "")
    for k, (close, opened) in enumerate(_cycles(req.events)):
        obj = req.contacts[k] if k < len(req.contacts) and req.contacts[k] else None
        if obj is None:
            obj = clauses[min(k, len(clauses) - 1)].obj if clauses else "object"
        sfx = suffix(close.arm)
        c = seg_of(close.frame)
        o = S if opened is None else max(seg_of(opened.frame), c + 1)
        if names[c] is not None:  # closing inside an already named segment: start at the next one
            c += 1
            o = max(o, c + 1)
        if c >= S:
            continue
        for i in range(c):
            if names[i] is None:
                names[i] = f"approach the {obj}{sfx}"
        names[c] = f"grasp the {obj}{sfx}"
        transport = _transport_name(obj, clauses, seen.get(obj, 0), cfg) + sfx
        seen[obj] = seen.get(obj, 0) + 1
        for i in range(c, min(o, S)):
            holding[i] = obj
            if names[i] is None:
                names[i] = transport
        if o < S and names[o] is None:
            names[o] = f"release the {obj} and retreat{sfx}"
    for i in range(S):  # leftovers continue the previous subtask (the first ones: the goal itself)
        if names[i] is None:
            names[i] = names[i - 1] if i > 0 else None
    if names and names[0] is None:
        first = next((n for n in names if n is not None), goal)
        names = [n if n is not None else first for n in names]
    plan: list[dict[str, Any]] = []
    segs: list[dict[str, int]] = []
    for i, n in enumerate(names):
        if not plan or plan[-1]["subtask"] != n:
            plan.append({"id": len(plan) + 1, "subtask": n})
        segs.append({"segment": i, "subtask_id": len(plan)})
    span_of = {s["segment"]: s["subtask_id"] for s in segs}
    texts = []
    for a in req.anchors:
        i = seg_of(a)
        j = span_of[i] - 1
        texts.append({"frame": a, "text": _rule_reasoning(req, plan, j, a, holding.get(i))})
    return parse_answer({"goal": goal, "plan": plan, "segments": segs, "reasoning": texts}, req, "rule")


def _rule_reasoning(
    req: PlanRequest, plan: list[dict[str, Any]], j: int, frame: int, held: str | None
) -> str:
    """Template reasoning for one anchor: progress, gripper state, what is visible, what comes next."""
    done = [p["subtask"] for p in plan[:j]]
    if not done:
        parts = ["No subtask has been completed yet."]
    else:
        recent = done[-2:]
        more = f" (and {len(done) - 2} earlier)" if len(done) > 2 else ""
        parts = [f"Completed so far: {'; '.join(recent)}{more}."]
    closed = req.closed_at.get(frame, False)
    if closed and held:
        parts.append(f"The gripper is closed on the {held}.")
    else:
        parts.append(f"The gripper is {'closed' if closed else 'open'}.")
    seen = req.visible.get(frame, ())
    if seen:
        parts.append("Visible: " + ", ".join(f"the {s}" for s in seen) + ".")
    nxt = f", and then {plan[j + 1]['subtask']}" if j + 1 < len(plan) else ", which completes the task"
    parts.append(f"The robot now needs to {plan[j]['subtask']}{nxt}.")
    return " ".join(parts)
