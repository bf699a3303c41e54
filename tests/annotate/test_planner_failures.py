"""One episode's planner failure never takes the run down: a fake OpenAI-compatible server that answers
500, 400, hangs, sends a body that is not JSON, or answers without choices, one behaviour per episode."""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from ervla.annotate.config import AnnotateConfig, OpenAIConfig, PlanConfig
from ervla.annotate.plan_vlm import _PLANNERS
from ervla.annotate.runner import annotate_dataset
from ervla.annotate.schema import load_episode
from ervla.data.lerobot import write_lerobot_dataset
from ervla.data.synthetic import make_episode

# episode length -> what the server does for that episode (the prompt states the length)
BEHAVIOUR = {20: "valid", 24: "error400", 28: "error500", 32: "hang", 36: "not_json", 40: "no_choices"}
TIMEOUT_S = 0.3


def answer(prompt: str) -> str:
    n = len(re.findall(r"^  segment \d+:", prompt, flags=re.M))
    anchors = json.loads(re.search(r"for each anchor step (\[[\d, ]*\])", prompt).group(1))
    return json.dumps(
        {
            "goal": "put the red block next to the green bowl",
            "plan": [{"id": 1, "subtask": "push the blue block aside and move the red block"}],
            "segments": [{"segment": i, "subtask_id": 1} for i in range(n)],
            "reasoning": [{"frame": a, "text": "The robot moves the block."} for a in anchors],
        }
    )


class Server:
    def __init__(self):
        self.requests: list[int] = []  # episode length of every request received
        self.fixed = False  # True: every episode gets a valid answer
        srv = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def reply(self, code: int, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                prompt = body["messages"][1]["content"][0]["text"]
                T = int(re.search(r"The episode has (\d+) steps", prompt).group(1))
                srv.requests.append(T)
                kind = "valid" if srv.fixed else BEHAVIOUR[T]
                if kind == "error400":
                    return self.reply(400, b'{"error": "image too large for this model"}')
                if kind == "error500":
                    return self.reply(500, b"overloaded")
                if kind == "hang":
                    time.sleep(4 * TIMEOUT_S)
                    return self.reply(500, b"late")
                if kind == "not_json":
                    return self.reply(200, b"<html>gateway error</html>")
                if kind == "no_choices":
                    return self.reply(200, b'{"choices": []}')
                msg = {"choices": [{"message": {"role": "assistant", "content": answer(prompt)}}]}
                return self.reply(200, json.dumps(msg).encode())

        class Quiet(ThreadingHTTPServer):
            def handle_error(self, request, client_address):
                # the "hang" answer is written after its client timed out and left: a broken pipe printed
                # from this daemon thread would land in a later test's captured stderr
                pass

        self.httpd = Quiet(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True).start()


@pytest.fixture
def server():
    _PLANNERS.clear()
    s = Server()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()
    _PLANNERS.clear()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    eps = [
        make_episode(seed=i, length=T, image_size=(32, 48), episode_id=str(i))
        for i, T in enumerate(BEHAVIOUR)
    ]
    return write_lerobot_dataset(eps, tmp_path_factory.mktemp("pf") / "ds", progress=False)


def cfg(url: str, fallback: str = "rule") -> AnnotateConfig:
    o = OpenAIConfig(base_url=url, model="fake", timeout_s=TIMEOUT_S, http_retries=1, backoff_s=0.01)
    return AnnotateConfig(plan=PlanConfig(backend="openai", openai=o, max_retries=1, fallback=fallback))


def test_failures_stay_with_their_episode_and_a_rerun_completes_them(server, dataset, tmp_path):
    out = tmp_path / "ecot"
    s = annotate_dataset(
        dataset, cfg(server.url), out=out, workers=1, cache_dir=tmp_path / "c", progress=False
    )
    # 400 is permanent: that episode fails, the run goes on; 5xx / hang / bad bodies fall back to rules
    assert list(s.failed) == [1] and "HTTP 400" in s.failed[1] and "image too large" in s.failed[1]
    assert not s.ok and not s.complete and s.annotated == 5
    assert s.planner_calls == len(server.requests)  # every HTTP request is counted, re-sends included
    assert sorted(server.requests) == [20, 24, 28, 28, 32, 32, 36, 36, 40, 40]
    report = json.loads((out / "report.json").read_text())
    assert report["episodes_failed"].keys() == {"1"} and report["last_run"]["planner_calls"] == len(
        server.requests
    )
    assert report["plan_sources"] == {"vlm": 1, "fallback": 4}
    docs = {i: load_episode(out, i) for i in (0, 2, 3, 4, 5)}
    assert {r["plan_source"] for r in docs[0]["frames"]} == {"vlm"}
    assert {r["plan_source"] for r in docs[3]["frames"]} == {"fallback"}
    assert "HTTP 500" in docs[2]["plan"]["reason"]
    assert "timeout_s=0.3" in docs[3]["plan"]["reason"] and "unreachable" not in docs[3]["plan"]["reason"]
    assert "not JSON" in docs[4]["plan"]["reason"] and "choices" in docs[5]["plan"]["reason"]
    assert "blue block" in docs[0]["vocabulary"]  # named only by the plan, so grounded because of it

    server.fixed, before = True, len(server.requests)
    _PLANNERS.clear()
    s2 = annotate_dataset(
        dataset, cfg(server.url), out=out, workers=1, cache_dir=tmp_path / "c", progress=False
    )
    assert s2.ok and s2.complete and not s2.failed and s2.annotated == 1 and s2.resumed == 5
    assert server.requests[before:] == [24] and s2.planner_calls == 1  # only the failed episode is redone
    assert (out / "frames.parquet").exists()


def test_fallback_error_fails_each_episode_but_finishes_the_run(server, dataset, tmp_path):
    s = annotate_dataset(
        dataset,
        cfg(server.url, fallback="error"),
        out=tmp_path / "e",
        workers=2,
        cache_dir=None,
        progress=False,
    )
    assert sorted(s.failed) == [1, 2, 3, 4, 5] and s.annotated == 1 and not s.ok
    assert s.planner_calls == len(server.requests) == 10


def test_cli_exit_code_is_non_zero_when_episodes_fail(server, dataset, tmp_path):
    from ervla.annotate.cli import AnnotateArgs, run_annotate

    args = AnnotateArgs(dataset=dataset, out=tmp_path / "x", workers=1, progress=False, episodes=(0, 1))
    c = cfg(server.url)
    args = replace(args, config=c)
    assert run_annotate(args) == 1
    server.fixed = True
    _PLANNERS.clear()
    assert run_annotate(args) == 0
