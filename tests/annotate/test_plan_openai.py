"""The `openai` planner backend over real HTTP against a small local OpenAI-compatible server."""

from __future__ import annotations

import json
import re
import threading
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from ervla.annotate.config import AnnotateConfig, OpenAIConfig, PlanConfig
from ervla.annotate.pipeline import annotate_episode
from ervla.annotate.plan_vlm import _PLANNERS, PlanCache, PlannerError
from ervla.annotate.runner import annotate_dataset
from ervla.data.synthetic import make_episode


def _valid_answer(prompt: str) -> str:
    """What a good model says: parse segment count and anchors from the prompt, answer two subtasks."""
    n = len(re.findall(r"^  segment \d+:", prompt, flags=re.M))
    anchors = json.loads(re.search(r"for each anchor step (\[[\d, ]*\])", prompt).group(1))
    half = max(1, n // 2)
    return json.dumps(
        {
            "goal": "put the red block next to the green bowl",
            "plan": [
                {"id": 1, "subtask": "pick up the red block"},
                {"id": 2, "subtask": "place it by the bowl"},
            ]
            if n > 1
            else [{"id": 1, "subtask": "do it"}],
            "segments": [{"segment": i, "subtask_id": 1 if i < half or n == 1 else 2} for i in range(n)],
            "reasoning": [
                {"frame": a, "text": f"At step {a} the robot works on the block."} for a in anchors
            ],
        }
    )


class FakeServer:
    """Scripted replies: 'invalid' (not JSON), 'valid', 'error500'; 'valid' once the script is used up."""

    def __init__(self):
        self.script: list[str] = []
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep pytest output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), **body})
                kind = server.script.pop(0) if server.script else "valid"
                if kind == "error500":
                    self.send_response(500)
                    self.end_headers()
                    self.wfile.write(b"overloaded")
                    return
                prompt = body["messages"][1]["content"][0]["text"]
                content = (
                    "Sure! here is {not json"
                    if kind == "invalid"
                    else "```json\n" + _valid_answer(prompt) + "\n```"
                )
                out = json.dumps(
                    {"choices": [{"message": {"role": "assistant", "content": content}}]}
                ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(monkeypatch):
    monkeypatch.setenv("ERVLA_TEST_KEY", "sk-test")
    _PLANNERS.clear()  # planners are cached per process; each test gets fresh ones
    s = FakeServer()
    yield s
    s.close()
    _PLANNERS.clear()


def _cfg(url, **plan):
    o = OpenAIConfig(base_url=url, model="fake-vlm", api_key_env="ERVLA_TEST_KEY", backoff_s=0.01)
    return AnnotateConfig(plan=PlanConfig(backend="openai", openai=o, **plan))


def test_invalid_json_is_retried_and_a_rerun_hits_the_cache(server, tmp_path):
    ep = make_episode(seed=1, length=40)
    cfg = _cfg(server.url)
    server.script = ["invalid"]
    res = annotate_episode(ep, 0, cfg, cache_dir=tmp_path / "cache")
    assert res.status == "done" and res.planner_calls == 2 and not res.planner_fallback
    first, second = server.requests
    assert first["path"] == "/v1/chat/completions" and first["auth"] == "Bearer sk-test"
    assert first["model"] == "fake-vlm" and first["response_format"]["type"] == "json_schema"
    images = [p for p in first["messages"][1]["content"] if p["type"] == "image_url"]
    assert images and all(p["image_url"]["url"].startswith("data:image/png;base64,") for p in images)
    assert "That answer is invalid" in second["messages"][-1]["content"]  # the error goes back to the model
    frames = json.loads(res.document)["frames"]
    assert frames[0]["ecot"]["Planning"]["plan"][0]["subtask"] == "pick up the red block"

    _PLANNERS.clear()  # a new process: only the on-disk cache is shared
    again = annotate_episode(ep, 0, cfg, cache_dir=tmp_path / "cache")
    assert again.planner_calls == 0 and again.planner_cached
    assert len(server.requests) == 2  # zero new HTTP requests
    assert again.document == res.document


def test_http_errors_are_retried(server, tmp_path):
    server.script = ["error500", "error500"]
    res = annotate_episode(make_episode(seed=2, length=30), 0, _cfg(server.url), cache_dir=tmp_path)
    assert res.planner_calls == 3 and len(server.requests) == 3  # every HTTP request counts, re-sends too
    assert res.plan_source == "vlm"


def test_bounded_retries_then_rule_fallback_or_error(server, tmp_path):
    ep = make_episode(seed=3, length=30)
    server.script = ["invalid"] * 10
    res = annotate_episode(ep, 0, _cfg(server.url, max_retries=2), cache_dir=tmp_path)
    assert res.planner_fallback and res.planner_calls == 3 and len(server.requests) == 3
    assert json.loads(res.document)["frames"][0]["ecot"]["Planning"]["plan"][0]["subtask"].startswith(
        "approach"
    )
    assert (
        res.plan_source == "fallback"
        and "no valid answer in 3 tries" in json.loads(res.document)["plan"]["reason"]
    )
    server.script = ["invalid"] * 10
    with pytest.raises(PlannerError, match="no valid answer in 2 tries"):
        annotate_episode(
            ep, 0, _cfg(server.url, max_retries=1, fallback="error", cache=False), cache_dir=None
        )
    assert PlanCache(tmp_path).get("0" * 64) is None


def test_dataset_run_makes_one_call_per_episode_and_none_on_rerun(server, synthetic_dataset, tmp_path):
    cfg = _cfg(server.url)
    cache = tmp_path / "cache"
    s = annotate_dataset(
        synthetic_dataset, cfg, out=tmp_path / "a", workers=1, cache_dir=cache, progress=False
    )
    assert s.planner_calls == s.annotated == 4 and s.calls_per_episode == 1.0
    _PLANNERS.clear()
    s2 = annotate_dataset(
        synthetic_dataset, cfg, out=tmp_path / "a", workers=1, cache_dir=cache, overwrite=True, progress=False
    )
    assert s2.annotated == 4 and s2.planner_calls == 0 and s2.planner_cache_hits == 4
    assert len(server.requests) == 4
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["planner_calls_total"] == 0 and report["planner_cache_hits_total"] == 4


def test_unreachable_endpoint_names_the_fix(tmp_path):
    _PLANNERS.clear()
    cfg = _cfg("http://127.0.0.1:9/v1")  # discard port: nothing listens
    cfg = replace(cfg, plan=replace(cfg.plan, openai=replace(cfg.plan.openai, http_retries=0)))
    res = annotate_episode(make_episode(seed=0, length=20), 0, cfg, cache_dir=tmp_path)
    assert res.plan_source == "fallback" and "base_url" in json.loads(res.document)["plan"]["reason"]
    _PLANNERS.clear()
    cfg = replace(cfg, plan=replace(cfg.plan, fallback="error"))
    with pytest.raises(PlannerError, match="base_url") as e:
        annotate_episode(make_episode(seed=0, length=20), 0, cfg, cache_dir=tmp_path)
    assert e.value.transient and e.value.requests == 1
    _PLANNERS.clear()
