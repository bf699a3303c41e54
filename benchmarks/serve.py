"""Policy-server latency over loopback against in-process `infer`, in one run, on the tiny ERVLA.

Builds the tiny random Qwen3-VL (`ervla.model.tiny`) in a temporary folder, an ERVLA of the `tiny` preset
and an `ErvlaPolicy` (clipping on, the server's default), serves it with `PolicyServer` on 127.0.0.1 and
times, for one fixed observation (two views, instruction, 8-d state):
  in-process        `policy.infer(obs)` in this process (the baseline)
  loopback, 1       `WebsocketClientPolicy.infer(obs)` round trip: msgpack-numpy encode, websocket, server
                    decode + validation against the observation spec, inference, reply
  loopback, 4       4 clients in threads, each its own session, requests back to back; the server runs one
                    inference at a time, so each request also waits for the others (latency ~ 4x, the
                    aggregate throughput is what matters)
  transport only    the same round trip to a server whose policy returns a constant chunk: the pure
                    overhead of the wire format, websocket and validation
In-process and single-client rounds are interleaved so drift on a shared machine hits both; medians and
p95 are reported with the ratios computed from this run. Everything runs on one core (client threads,
server thread and torch share it), as on a robot PC that also runs its control loop.

    .venv/bin/python benchmarks/serve.py [--rounds 40] [--image 128] [--steps 10]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import pin_one_core, synthetic_stats  # noqa: E402
from ervla.model.backbone import VLMBackbone  # noqa: E402
from ervla.model.config import tiny  # noqa: E402
from ervla.model.ervla import ERVLA  # noqa: E402
from ervla.model.processor import ErvlaProcessor  # noqa: E402
from ervla.model.tiny import build_tiny_checkpoint, tiny_backbone_cfg  # noqa: E402
from ervla.policy import ErvlaPolicy, ObservationSpec, PolicyConfig  # noqa: E402
from ervla.serve import PolicyServer, WebsocketClientPolicy  # noqa: E402
from ervla.serve.server import ServerLimits  # noqa: E402

ACTION_DIM, STATE_DIM, VIEWS = 7, 8, ("cam0", "cam1")


class ConstantPolicy:
    """Returns a fixed chunk: measures the transport alone."""

    def __init__(self, observation: ObservationSpec, horizon: int) -> None:
        self.observation = observation
        self._chunk = np.zeros((horizon, ACTION_DIM), np.float32)

    def new_session(self) -> ConstantPolicy:
        return self

    def infer(self, obs):
        return {"actions": self._chunk, "cot": None, "timing": {}}

    def reset(self) -> None:
        pass


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def line(name: str, xs: list[float], base: float | None = None) -> str:
    med = statistics.median(xs)
    ratio = f"  x{med / base:5.2f} vs in-process" if base else ""
    return f"  {name:<26} median {med:8.2f} ms   p95 {pct(xs, 95):8.2f} ms   n={len(xs)}{ratio}"


def concurrent(port: int, obs: dict, clients: int, rounds: int) -> tuple[list[float], float]:
    lat: list[float] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            with WebsocketClientPolicy("127.0.0.1", port, connect_timeout_s=10) as c:
                c.infer(obs)  # warm-up
                barrier.wait()
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    c.infer(obs)
                    with lock:
                        lat.append((time.perf_counter() - t0) * 1e3)
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=run) for _ in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return lat, len(lat) / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=40, help="timed requests per mode (per client)")
    ap.add_argument("--image", type=int, default=128, help="image side (two views)")
    ap.add_argument("--steps", type=int, default=10, help="Euler steps")
    ap.add_argument("--horizon", type=int, default=8, help="action horizon T")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    pinned = pin_one_core()
    torch.set_num_threads(1)
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = build_tiny_checkpoint(Path(tmp) / "vlm")
        bcfg = tiny_backbone_cfg(ckpt, action_horizon=args.horizon)
        torch.manual_seed(0)
        cfg = tiny(backbone=bcfg)
        model = ERVLA(cfg, VLMBackbone.from_pretrained(bcfg).eval())
        processor = ErvlaProcessor.from_pretrained(ckpt, action_horizon=bcfg.action_horizon)
    size = (args.image, args.image)
    spec = ObservationSpec(state_dim=STATE_DIM, action_dim=ACTION_DIM, views=VIEWS, image_size=size)
    policy = ErvlaPolicy(
        model,
        processor,
        synthetic_stats(ACTION_DIM, STATE_DIM),
        cfg=PolicyConfig(num_steps=args.steps),
        observation=spec,
    )
    rng = np.random.default_rng(0)
    obs = {
        "images": {v: rng.integers(0, 256, (*size, 3), dtype=np.uint8) for v in VIEWS},
        "instruction": "put the red block next to the green bowl",
        "state": rng.normal(size=STATE_DIM).astype(np.float32),
    }
    frame_kb = sum(v.nbytes for v in obs["images"].values()) / 1024
    print(
        f"serve benchmark: tiny ERVLA, T={args.horizon}, {args.steps} Euler steps, 2 views {size}, {pinned}"
    )
    print(f"  request payload ~{frame_kb:.0f} KiB of images; rounds per mode: {args.rounds}")

    inproc: list[float] = []
    loop1: list[float] = []
    with (
        # the 4-client round shares 127.0.0.1: no per-address cap
        PolicyServer(policy, port=0, limits=ServerLimits(max_connections_per_address=None)) as server,
        WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=10) as client,
    ):
        for _ in range(3):  # warm-up both paths
            policy.infer(obs)
            client.infer(obs)
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            policy.infer(obs)
            inproc.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            client.infer(obs)
            loop1.append((time.perf_counter() - t0) * 1e3)
        loop4, thr4 = concurrent(server.port, obs, 4, args.rounds)
    thr1 = 1e3 / statistics.median(loop1)
    with (
        PolicyServer(ConstantPolicy(spec, args.horizon), port=0) as stub,
        WebsocketClientPolicy("127.0.0.1", stub.port, connect_timeout_s=10) as c,
    ):
        for _ in range(3):
            c.infer(obs)
        transport = []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            c.infer(obs)
            transport.append((time.perf_counter() - t0) * 1e3)

    base = statistics.median(inproc)
    print(line("in-process infer", inproc))
    print(line("loopback, 1 client", loop1, base))
    print(line("loopback, 4 clients", loop4, base))
    print(line("transport only (no model)", transport))
    over = statistics.median(loop1) - base
    print(f"  server overhead per request (loopback 1 - in-process, medians): {over:.2f} ms")
    print(
        f"  throughput: 1 client {thr1:.1f} req/s, 4 clients {thr4:.1f} req/s in total "
        f"(x{thr4 / thr1:.2f}; inference is serialized on the shared model)"
    )


if __name__ == "__main__":
    main()
