"""What client and server agree on besides msgpack-numpy frames (openpi's protocol: the server sends its
metadata on connect, then one reply per request; errors travel as a text frame)."""

from __future__ import annotations

CONTROL_KEY = "__control__"  # key of a control request ({"__control__": "reset"})
MODE_KEY = "mode"  # observation field: this request's reasoning mode ("/no_cot", "/cot", "refresh=k")
# observation field: true = send the CoT in a frame of its own ({"cot": text}) as soon as it is generated,
# before the actions reply (an openpi client, which expects one reply per request, never sets it)
STREAM_COT_KEY = "stream_cot"
MAX_MODE_CHARS = 32  # a longer "mode" is refused before it is parsed
# observation field: real-time chunking, {"prefix": (P, D) the previous chunk's actions from this request's
# step on, "delay": d of them execute before the new chunk takes over}; the reply's first d actions are then
# those the robot executes meanwhile (`ChunkExecutor(mode="rtc")` fills it)
RTC_KEY = "rtc"
# observation field: a CoT text for the policy to act on instead of writing its own (an operator's correction
# of the plan); the request acts in /cot ("mode" absent) and the text becomes the episode's cached CoT
COT_KEY = "cot"
