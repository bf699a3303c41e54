"""`ervla serve`: load a policy checkpoint and serve it over websockets (openpi-client compatible).

    ervla serve --checkpoint runs/x/checkpoints/step-00001000                 # ws://127.0.0.1:8000
    ERVLA_SERVE_TOKEN=s3cret ervla serve --checkpoint DIR --host 0.0.0.0      # reachable, with a token

From the robot, with the unmodified openpi-client:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    policy = WebsocketClientPolicy("robot-pc", 8000, api_key="s3cret")      # api_key only with a token
    policy.get_server_metadata()["observation"]                              # views, image size, state dim
    chunk = policy.infer({"images": {...}, "instruction": "...", "state": state})["actions"]
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServeArgs:
    """Serve a policy folder (written by ErvlaPolicy.save or a training checkpoint) to robots."""

    # a policy folder (holds policy.json), or a training run folder / its checkpoints/latest pointer (the
    # checkpoint it names); its files are checked against its ervla_manifest.json first (one saved before
    # manifests existed serves with an "unverified" warning)
    checkpoint: Path
    host: str = "127.0.0.1"  # interface to bind; "0.0.0.0" exposes it to the network (use a token)
    port: int = 8000  # TCP port (openpi's default); 0 picks a free one
    # shared secret clients send as "Authorization: Api-Key ..."; prefer $ERVLA_SERVE_TOKEN: a --token value
    # is visible to every user of this machine in `ps`, the environment is not
    token: str | None = None
    mode: str | None = None  # policy mode override: "no_cot", "cot", "refresh=k" (None = the saved one)
    num_steps: int | None = None  # Euler steps override (None = the checkpoint's)
    noise_scale: float | None = None  # flow noise temperature (PolicyConfig.noise_scale; None = saved, 1)
    # when the flow noise is drawn (PolicyConfig.noise_draw): "chunk" per call, "episode" once per client
    # episode (a client's reset starts a new one); None = the saved one
    noise_draw: Literal["chunk", "episode"] | None = None
    # torch.compile the DiT's Euler steps (PolicyConfig.compile; eager, with one warning, if it fails)
    compile: bool = False
    device: str = "cpu"  # torch device of the policy, e.g. "cuda"
    action_limits: Path | None = None  # JSON {"low": [...], "high": [...]} replacing the stored bounds
    # clip chunks to the action limits (on for a robot whatever the checkpoint saved; --no-clip-actions off)
    clip_actions: bool = True
    # snap two-valued action dims (a gripper's open / close) to the nearer value; None = as the checkpoint
    # saved (paper presets: off; the CPU recipes: on)
    snap_binary: bool | None = None
    views: tuple[str, ...] | None = None  # camera views to require when the checkpoint records none
    image_size: tuple[int, int] | None = None  # training (H, W) when the checkpoint records none
    control_hz: float | None = None  # control rate to advertise when the checkpoint records none
    # which of the checkpoint's embodiments to serve (its stats, action layout, limits; None = the default);
    # a checkpoint of one unnamed embodiment advertises this name
    embodiment: str | None = None
    max_connections: int = 8  # concurrent connections (more get HTTP 503)
    # connections one client address may hold (more get HTTP 429 saying so), so a few forgotten notebook
    # kernels on one machine cannot take every slot; raise it when clients share an address (proxy, NAT)
    max_connections_per_address: int = 2
    # close a connection that sends no request for this long, freeing its slot: a robot asks every chunk
    # (well under a second apart), a forgotten kernel never again and would hold it; 0 = never
    idle_timeout_s: float = 60.0
    max_message_mb: float | None = None  # frame cap in MiB; None = sized from the views and image size
    request_timeout_s: float = 60.0  # per-request deadline (an error reply after it)
    # torch intra-op threads of the policy: "auto" = the cores this process may use minus those other
    # processes keep busy (1-min load average), at least 1 (ervla.threads); or a count
    threads: str = "auto"
    # requests of concurrent connections answered by one forward pass at most (1 = one at a time): the
    # pass costs less than that many passes; each connection keeps its own episode and mode
    max_batch: int = 8
    # after a batch's first request, wait at most this long (ms) for other connections' requests; it
    # starts sooner once every open connection has one in it, so a lone client never waits (0..10000)
    batch_wait_ms: float = 5.0


def run_serve(args: ServeArgs) -> int:
    """Load the checkpoint and serve until interrupted; returns the exit code (0 after Ctrl-C)."""
    from ervla.policy import ErvlaPolicy
    from ervla.serve.batcher import BatchConfig
    from ervla.serve.server import TOKEN_ENV, PolicyServer, ServerLimits

    if not 0 <= args.port <= 65535:
        raise ValueError(f"port={args.port}; use 0..65535 (0 = a free port)")
    if args.max_connections < 1:
        raise ValueError(f"max_connections={args.max_connections}; use >= 1")
    if args.max_connections_per_address < 1:
        raise ValueError(f"max_connections_per_address={args.max_connections_per_address}; use >= 1")
    if args.idle_timeout_s < 0:
        raise ValueError(f"idle_timeout_s={args.idle_timeout_s}; use seconds >= 0 (0 = never)")
    batch = BatchConfig(max_batch=args.max_batch, wait_ms=args.batch_wait_ms)  # checked before loading
    from ervla.policy import read_saved_config, with_flags
    from ervla.threads import set_inference_threads
    from ervla.train.checkpoint import resolve_policy_folder
    from ervla.train.trained_for import read_trained_for

    folder = resolve_policy_folder(args.checkpoint)  # a run folder or latest pointer: the checkpoint named
    # the saved PolicyConfig with the flags given (--clip-actions always: on for a robot unless turned off)
    cfg = with_flags(read_saved_config(folder), args)
    set_inference_threads(args.threads, "ervla serve")
    policy = ErvlaPolicy.load(
        folder, cfg=cfg, device=args.device, action_limits=args.action_limits, embodiment=args.embodiment
    )
    spec = policy.observation
    fill = {
        k: v
        for k, v in (
            ("views", args.views),
            ("image_size", args.image_size),
            ("control_hz", args.control_hz),
        )
        if v is not None
    }
    if fill:
        spec = dataclasses.replace(spec, **fill)
        policy.observation = spec
    if spec.views is None:
        log.warning(
            "the checkpoint records no camera views: each session's first request fixes them (--views)"
        )
    token = args.token or os.environ.get(TOKEN_ENV) or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and token is None:
        log.warning(
            "serving on %s without a token: anyone who reaches the port can drive the robot", args.host
        )
    if not args.clip_actions:
        log.warning("action clipping is OFF (--no-clip-actions): chunks go out as the model predicts them")
    metadata = {
        "policy": "ervla",
        "checkpoint": {
            "name": folder.resolve().name,
            "sha256": policy.fingerprint,  # over every file it loaded, checked against its manifest
        },
        "mode": policy.cfg.mode,
        "action_horizon": int(policy.model.cfg.backbone.action_horizon),
        "state": state_layout(policy, read_trained_for(folder)),  # what `state` holds, dim by dim
    }
    limits = ServerLimits(
        max_message_bytes=None if args.max_message_mb is None else int(args.max_message_mb * 2**20),
        max_connections=args.max_connections,
        max_connections_per_address=args.max_connections_per_address,
        request_timeout_s=args.request_timeout_s,
        idle_timeout_s=args.idle_timeout_s or None,
    )
    server = PolicyServer(
        policy, host=args.host, port=args.port, metadata=metadata, limits=limits, token=token, batch=batch
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        log.info("policy server stopped")
    return 0


# the state layout of our own corpora (`ervla.data.episode.Episode.state_vector`), per rotation format
ROTATION_CONVENTIONS = {
    "rot6d": "the first two columns of the end-effector rotation matrix in the robot base frame, column 0 "
    "(x axis) then column 1 (y axis), as ervla.geometry.matrix_to_rotation(R, 'rot6d')",
    "axis_angle": "rotation vector (axis x angle, angle <= pi) in the base frame, as scipy's as_rotvec",
    "euler_xyz": "extrinsic x-y-z Euler angles (rad) in the base frame, as scipy's as_euler('xyz')",
    "quat_xyzw": "unit quaternion (x, y, z, w) in the base frame",
}


def state_layout(policy, setting: dict | None) -> dict:
    """The metadata's "state": {dim, names (per dim, in order), rotation, rotation_convention, units}; the
    names come from the training stats, the rotation format from the corpus (trained_for.json)."""
    stats, key = getattr(policy, "stats", None), getattr(policy, "state_key", None)
    names = stats[key].names if stats is not None and key in stats else None
    facts = ((setting or {}).get("observation") or {}).get(getattr(policy, "embodiment", None)) or {}
    rotation = facts.get("state_rotation")
    spec = getattr(policy, "observation", None)
    return {
        "dim": None if spec is None else int(spec.state_dim),
        "names": None if names is None else list(names),
        "rotation": rotation,
        "rotation_convention": ROTATION_CONVENTIONS.get(rotation) if rotation else None,
        "units": "end-effector position in m (base frame), rotation as above, gripper as a closure "
        "fraction (0 = open, 1 = closed)"
        if rotation
        else None,
    }
