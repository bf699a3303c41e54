"""VLM planner backends: any OpenAI-compatible chat endpoint (`openai`) and a local transformers VLM
(`transformers`). Both send the same prompt (instruction, proposed segments, gripper events, candidate
objects, anchor frames, keyframe images) and expect the JSON answer of `plan.ANSWER_SCHEMA`.

One request per episode; an answer that is not JSON, has no choices, or fails `parse_answer` is sent back
with the error and asked again, at most `max_retries` times, then the rule plan is used (`fallback="rule"`)
or the episode fails (`fallback="error"`). Validated answers are cached under a key that hashes the prompt
text, the keyframe pixels, the backend and the model, so a rerun of the same episode makes no new requests.

Endpoint failures are `PlannerError`s: transient ones (HTTP 429/5xx, timeouts, refused connections) are
re-sent with exponential backoff (`openai.http_retries`), then fall back to the rule plan or fail the
episode, by `fallback`; permanent ones (other 4xx) fail the episode at once. Either way only that episode
fails: the annotator records it and goes on, and a rerun retries it. Every HTTP request counts as a call,
re-sends included, and a request that times out is abandoned by closing its connection.
"""

from __future__ import annotations

import base64
import hashlib
import http.client
import io
import json
import logging
import os
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ervla.annotate.config import PlanConfig
from ervla.annotate.plan import ANSWER_SCHEMA, EpisodePlan, PlanError, PlanRequest, parse_answer, rule_plan
from ervla.io_utils import atomic_write_json

logger = logging.getLogger(__name__)
PROMPT_VERSION = "ervla-ecot-plan/1"  # bump when the prompt changes: old cache entries stop matching

SYSTEM = (
    "You annotate robot demonstrations for embodied chain-of-thought training. You see one episode: "
    "the instruction, motion segments proposed from end-effector and gripper signals, and keyframes. "
    "Produce a globally consistent goal, a subtask plan, the subtask of every segment, and short "
    "reasoning for the listed anchor frames. Answer with a single JSON object and nothing else."
)


# ============================================================================================ prompt ======
def png_bytes(image: np.ndarray, max_side: int) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes, downscaled so that the longer side is at most max_side."""
    img = Image.fromarray(np.asarray(image, dtype=np.uint8))
    scale = max_side / max(img.size)
    if scale < 1:
        img = img.resize(
            (max(1, round(img.width * scale)), max(1, round(img.height * scale))), Image.BILINEAR
        )
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def prompt_text(req: PlanRequest) -> str:
    """The user message text (the images follow it, in `req.keyframes` order)."""
    lines = [
        f'Task instruction: "{req.instruction}"',
        f"The episode has {req.length} steps at {req.fps:g} Hz; arm(s): {', '.join(req.arms)}.",
        "Proposed segments (proposals only: consecutive segments may belong to the same subtask):",
    ]
    for i, s in enumerate(req.segments):
        g0 = "closed" if req.closed_at.get(s.start, False) else "open"
        lines.append(
            f"  segment {i}: steps {s.start}-{s.end - 1}, begins with {s.cause}, gripper {g0} at start"
        )
    if req.events:
        ev = ", ".join(
            f"step {e.frame} {e.arm} {'closes' if e.kind == 'close' else 'opens'}" for e in req.events
        )
        lines.append(f"Gripper events: {ev}.")
    if req.vocabulary:
        lines.append(f"Candidate objects: {', '.join(req.vocabulary)}.")
    if req.keyframes:
        lines.append(
            "Keyframes, in the order of the images: "
            + ", ".join(f"step {f} ({v})" for v, f, _ in req.keyframes)
        )
    lines += [
        "Write:",
        "- goal: the task goal in one sentence.",
        "- plan: the subtasks in execution order, ids 1..n, short imperative phrases such as "
        '"approach the red block", "grasp the red block", "place the red block in the bowl".',
        f"- segments: for every segment 0..{len(req.segments) - 1} the id of its subtask; ids never "
        "decrease along the segments and every id is used.",
        f"- reasoning: for each anchor step {list(req.anchors)} one to three sentences: what has been "
        "done, what is visible, what the robot must do next and why.",
        "Answer with one JSON object: "
        '{"goal": str, "plan": [{"id": int, "subtask": str}], "segments": [{"segment": int, '
        '"subtask_id": int}], "reasoning": [{"frame": int, "text": str}]}.',
    ]
    return "\n".join(lines)


def build_messages(req: PlanRequest, cfg: PlanConfig) -> tuple[list[dict[str, Any]], list[bytes]]:
    """OpenAI chat messages (images as base64 data URLs) and the PNG bytes they carry."""
    pngs = [png_bytes(img, cfg.keyframe_max_side) for _, _, img in req.keyframes]
    content: list[dict[str, Any]] = [{"type": "text", "text": prompt_text(req)}]
    for (view, frame, _), png in zip(req.keyframes, pngs, strict=True):
        content.append({"type": "text", "text": f"step {frame} ({view}):"})
        url = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
        content.append({"type": "image_url", "image_url": {"url": url}})
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}], pngs


def cache_key(backend: str, model: str, messages: list[dict[str, Any]], pngs: list[bytes]) -> str:
    """sha256 of everything that determines the answer (image URLs replaced by their pixel hashes)."""
    h = hashlib.sha256()
    h.update(json.dumps([PROMPT_VERSION, backend, model], sort_keys=True).encode())
    for m in messages:
        parts = m["content"] if isinstance(m["content"], list) else [{"type": "text", "text": m["content"]}]
        for p in parts:
            h.update(p.get("text", "").encode() if p["type"] == "text" else b"<image>")
    for png in pngs:
        h.update(hashlib.sha256(png).digest())
    return h.hexdigest()


def extract_json(text: str) -> Any:
    """Model text -> JSON value; tolerates code fences and prose around one object."""
    t = text.strip()
    if t.startswith("```"):
        t = t.strip("`")
        t = t[t.find("\n") + 1 :] if "\n" in t else t
    a, b = t.find("{"), t.rfind("}")
    if a < 0 or b < a:
        raise PlanError("the answer contains no JSON object")
    try:
        return json.loads(t[a : b + 1])
    except json.JSONDecodeError as e:
        raise PlanError(f"the answer is not valid JSON ({e})") from e


# ============================================================================================= cache ======
class PlanCache:
    """Validated answers as JSON files named by their content key (safe to share between processes)."""

    def __init__(self, root: str | os.PathLike | None):
        self.root = None if root is None else Path(root)

    def _path(self, key: str) -> Path:
        assert self.root is not None
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        if self.root is None:
            return None
        p = self._path(key)
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            logger.warning("ignoring unreadable planner cache entry %s", p)
            return None

    def put(self, key: str, answer: dict[str, Any]) -> None:
        if self.root is not None:
            atomic_write_json(self._path(key), answer, indent=None)


# ====================================================================================== shared loop =======
class PlannerError(RuntimeError):
    """The planner endpoint failed (not an invalid answer). `transient`: worth retrying later (5xx, 429,
    timeouts, refused connections); permanent failures (other 4xx) will fail again with the same request.
    `requests` is set to the HTTP requests this episode made before giving up."""

    def __init__(self, message: str, transient: bool, requests: int = 0):
        super().__init__(message)
        self.transient, self.requests = transient, requests


def ask_until_valid(
    req: PlanRequest,
    cfg: PlanConfig,
    ask: Callable[[list[dict[str, Any]]], str],
    cache: PlanCache,
    backend: str,
    model: str,
    requests: Callable[[], int] | None = None,
) -> EpisodePlan:
    """One request (plus at most max_retries corrections); cache hit = zero requests.

    requests: a counter of the requests the backend has sent (re-sends included); default: one per ask.
    Returns a plan whose `source` is "vlm", or "fallback" (rule plan after failures; `reason` says why).
    """
    messages, pngs = build_messages(req, cfg)
    key = cache_key(backend, model, messages, pngs)
    hit = cache.get(key) if cfg.cache else None
    if hit is not None:
        try:
            return parse_answer(hit, req, backend, calls=0, cached=True)
        except PlanError:
            logger.warning("planner cache entry %s no longer validates; asking again", key[:12])
    calls, last_error = 0, ""
    start = requests() if requests is not None else 0

    def made() -> int:
        return requests() - start if requests is not None else calls

    for attempt in range(cfg.max_retries + 1):
        calls += 1
        try:
            text = ask(messages)
        except PlanError as e:  # the endpoint answered, but not with a usable message
            last_error = str(e)
            logger.info("planner answer %d for episode %s unusable: %s", attempt + 1, req.episode_key[:8], e)
            continue
        except PlannerError as e:
            e.requests = made()
            if e.transient and cfg.fallback == "rule":
                logger.warning("planner %s failed (%s); using the rule plan for this episode", backend, e)
                return replace(rule_plan(req, cfg), calls=made(), fallback=True, reason=str(e)[:500])
            raise
        try:
            obj = extract_json(text)
            plan = parse_answer(obj, req, backend, calls=calls)
        except PlanError as e:
            last_error = str(e)
            logger.info("planner answer %d for episode %s rejected: %s", attempt + 1, req.episode_key[:8], e)
            messages = [
                *messages,
                {"role": "assistant", "content": text},
                {
                    "role": "user",
                    "content": f"That answer is invalid: {e}. Reply with the corrected JSON object only.",
                },
            ]
            continue
        if cfg.cache:
            cache.put(key, obj)
        return replace(plan, calls=made())
    reason = f"planner {backend} gave no valid answer in {calls} tries; last error: {last_error}"
    if cfg.fallback == "rule":
        logger.warning("%s; using the rule plan", reason)
        return replace(rule_plan(req, cfg), calls=made(), fallback=True, reason=reason[:500])
    err = PlannerError(
        f"{reason}. Raise plan.max_retries, use a stronger model, or set plan.fallback='rule'",
        transient=False,
    )
    err.requests = made()
    raise err


# ============================================================================================ openai ======
class OpenAIPlanner:
    """POST {base_url}/chat/completions with plain HTTP (urllib); no client library needed."""

    def __init__(self, cfg: PlanConfig, cache: PlanCache):
        self.cfg, self.o, self.cache = cfg, cfg.openai, cache
        self.requests = 0  # HTTP requests sent by this process (re-sends included)

    def _post(self, payload: dict[str, Any]) -> dict[str, Any]:
        url = self.o.base_url.rstrip("/") + "/chat/completions"
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.o.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        body = json.dumps(payload).encode()
        wait = self.o.backoff_s
        for attempt in range(self.o.http_retries + 1):
            req = urllib.request.Request(url, data=body, headers=headers, method="POST")
            self.requests += 1
            try:
                # the with-block closes the connection on every exit: a timed-out request is abandoned,
                # never left open for the server to finish while we send the next one
                with urllib.request.urlopen(req, timeout=self.o.timeout_s) as r:
                    raw = r.read()
            except urllib.error.HTTPError as e:
                detail = e.read()[:300].decode(errors="replace")
                e.close()
                if not (e.code == 429 or e.code >= 500):
                    hint = (
                        " (if the server rejects response_format, set plan.openai.json_schema=False)"
                        if e.code == 400
                        else " (check plan.openai.model, the API key and the request limits)"
                    )
                    raise PlannerError(
                        f"planner endpoint {url} answered HTTP {e.code}: {detail}{hint}", transient=False
                    ) from e
                problem = f"answered HTTP {e.code}: {detail}"
            except TimeoutError as e:
                problem = (
                    f"did not answer within plan.openai.timeout_s={self.o.timeout_s:g} s ({e}); the server "
                    "hangs or is overloaded: raise the timeout or lower its load"
                )
            except urllib.error.URLError as e:
                if isinstance(e.reason, TimeoutError):
                    problem = (
                        f"did not answer within plan.openai.timeout_s={self.o.timeout_s:g} s; the server "
                        "hangs or is overloaded: raise the timeout or lower its load"
                    )
                else:
                    problem = f"is unreachable ({e.reason}); start the server or fix plan.openai.base_url"
            except (ConnectionError, http.client.HTTPException) as e:
                problem = f"dropped the connection ({type(e).__name__}: {e})"
            else:
                try:
                    return json.loads(raw)
                except (json.JSONDecodeError, UnicodeDecodeError) as e:
                    raise PlanError(f"the endpoint's response body is not JSON ({e}): {raw[:200]!r}") from e
            if attempt == self.o.http_retries:
                raise PlannerError(
                    f"planner endpoint {url} {problem} (after {attempt + 1} request(s))", transient=True
                )
            logger.info("planner endpoint %s; retrying in %.1f s", problem, wait)
            time.sleep(wait)
            wait *= 2
        raise AssertionError("unreachable")

    def ask(self, messages: list[dict[str, Any]]) -> str:
        payload: dict[str, Any] = {
            "model": self.o.model,
            "messages": messages,
            "temperature": self.o.temperature,
            "max_tokens": self.o.max_tokens,
        }
        if self.o.json_schema:
            payload["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "episode_plan", "schema": ANSWER_SCHEMA, "strict": True},
            }
        out = self._post(payload)
        try:
            return out["choices"][0]["message"]["content"] or ""
        except (KeyError, IndexError, TypeError) as e:
            raise PlanError(
                f"planner endpoint answered without choices[0].message.content: {str(out)[:300]}"
            ) from e

    def plan(self, req: PlanRequest) -> EpisodePlan:
        return ask_until_valid(
            req, self.cfg, self.ask, self.cache, "openai", self.o.model, requests=lambda: self.requests
        )


# ====================================================================================== transformers =====
class TransformersPlanner:
    """A local VLM: AutoProcessor + AutoModelForImageTextToText, greedy decoding, loaded once per process."""

    def __init__(self, cfg: PlanConfig, cache: PlanCache):
        self.cfg, self.t, self.cache = cfg, cfg.transformers, cache
        self._model = self._processor = None

    def _load(self) -> None:
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        dtype = self.t.dtype if self.t.dtype == "auto" else getattr(torch, self.t.dtype)
        logger.info("loading planner VLM %s on %s", self.t.model, self.t.device)
        self._processor = AutoProcessor.from_pretrained(self.t.model)
        self._model = AutoModelForImageTextToText.from_pretrained(self.t.model, dtype=dtype).to(self.t.device)
        self._model.eval()

    def ask(self, messages: list[dict[str, Any]]) -> str:
        import torch

        if self._model is None:
            self._load()
        chat = []
        for m in messages:  # OpenAI parts -> HF chat parts (PIL images instead of data URLs)
            parts = (
                m["content"] if isinstance(m["content"], list) else [{"type": "text", "text": m["content"]}]
            )
            hf = []
            for p in parts:
                if p["type"] == "text":
                    hf.append({"type": "text", "text": p["text"]})
                else:
                    raw = base64.b64decode(p["image_url"]["url"].split(",", 1)[1])
                    hf.append({"type": "image", "image": Image.open(io.BytesIO(raw)).convert("RGB")})
            chat.append({"role": m["role"], "content": hf})
        inputs = self._processor.apply_chat_template(
            chat, add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt"
        ).to(self.t.device)
        with torch.no_grad():
            out = self._model.generate(**inputs, max_new_tokens=self.t.max_new_tokens, do_sample=False)
        return self._processor.decode(out[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)

    def plan(self, req: PlanRequest) -> EpisodePlan:
        return ask_until_valid(req, self.cfg, self.ask, self.cache, "transformers", self.t.model)


class RulePlanner:
    """The deterministic offline planner behind the common `plan(req)` interface."""

    def __init__(self, cfg: PlanConfig, cache: PlanCache | None = None):
        self.cfg = cfg

    def plan(self, req: PlanRequest) -> EpisodePlan:
        return rule_plan(req, self.cfg)


_PLANNERS: dict[tuple[str, str], Any] = {}


def get_planner(cfg: PlanConfig, cache_dir: str | os.PathLike | None):
    """The planner of `cfg.backend`, built once per process (a local VLM loads its weights once)."""
    key = (json.dumps(str(cfg)), str(cache_dir))
    if key not in _PLANNERS:
        cls = {"rule": RulePlanner, "openai": OpenAIPlanner, "transformers": TransformersPlanner}.get(
            cfg.backend
        )
        if cls is None:
            raise ValueError(f"plan.backend is {cfg.backend!r}; use 'rule', 'openai' or 'transformers'")
        _PLANNERS[key] = cls(cfg, PlanCache(cache_dir if cfg.cache else None))
    return _PLANNERS[key]
