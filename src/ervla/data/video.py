"""Video and image frame I/O with PyAV: many episodes back to back in one mp4, decoded lazily.

LeRobot v3 stores every camera as a few large mp4 files; an episode is the segment
[from_timestamp, to_timestamp) of one file. `VideoWriter` appends episodes to such a file with presentation
timestamps that continue across episodes, so frame i of an episode sits exactly at from_timestamp + i/fps.
`VideoFrames` is the matching lazy reader: a (T, H, W, 3) uint8 sequence (the `Frames` protocol of
`ervla.data.episode`) that opens the file on first access, seeks to the keyframe before the requested
frame, and keeps the last decoded run of frames in a bounded cache. `ImageFrames` does the same for
PNG/JPEG bytes stored in parquet ("image" features).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np

from ervla.io_utils import honour_umask

logger = logging.getLogger(__name__)

Flip = Literal["none", "vertical", "horizontal", "both"]
_CODEC_NAMES = {"libsvtav1": "av1", "libx264": "h264", "h264": "h264", "libx265": "hevc", "hevc": "hevc"}


class VideoError(ValueError):
    """A video does not match its dataset (too few frames, misplaced timestamps, unreadable)."""


@dataclass(frozen=True)
class VideoEncoding:
    """How frames are compressed; the defaults are LeRobot's (lerobot.datasets.video_utils)."""

    codec: str = "libsvtav1"  # "libsvtav1" (AV1, LeRobot's default), "libx264"/"h264" or "libx265"/"hevc"
    pix_fmt: str = "yuv420p"  # chroma-subsampled 4:2:0 (what every player decodes); needs even W and H
    crf: int | None = 30  # constant rate factor: lower = better quality and bigger files (LeRobot: 30)
    gop: int | None = 2  # keyframe interval in frames: small = cheap random access (LeRobot: 2)
    preset: int | None = None  # encoder speed preset; None = LeRobot's (SVT-AV1 12) or the codec's default
    threads: int | None = None  # encoder threads; None = codec default (all cores)

    def __post_init__(self) -> None:
        if self.codec not in _CODEC_NAMES:
            raise ValueError(
                f"video codec {self.codec!r} is not supported; use one of {sorted(_CODEC_NAMES)}"
            )

    @property
    def canonical_name(self) -> str:
        """FFmpeg's codec name as LeRobot records it in info.json ("av1", "h264", "hevc")."""
        return _CODEC_NAMES[self.codec]

    def options(self) -> dict[str, str]:
        """FFmpeg encoder options, built the way LeRobot builds them (`_get_codec_options`)."""
        opts: dict[str, str] = {}
        if self.gop is not None:
            opts["g"] = str(self.gop)
        if self.crf is not None:
            opts["crf"] = str(self.crf)
        if self.codec == "libsvtav1":
            opts["preset"] = str(self.preset if self.preset is not None else 12)
            if self.threads is not None:
                opts["svtav1-params"] = f"lp={self.threads}"
        else:
            if self.preset is not None:
                opts["preset"] = str(self.preset)
            if self.threads is not None:
                opts["threads"] = str(self.threads)
        return opts


def fps_fraction(fps: float) -> Fraction:
    """fps as an exact fraction (29.97 -> 30000/1001), so that frame times are exact in the stream."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps is {fps!r}; give a positive frame rate")
    return Fraction(fps).limit_denominator(1001)


def _check_frames(arr: np.ndarray, width: int, height: int, where: Any) -> None:
    if arr.ndim != 4 or arr.shape[1:] != (height, width, 3) or arr.dtype != np.uint8:
        raise ValueError(
            f"{where}: frames have shape {arr.shape} dtype {arr.dtype}, expected (T, {height}, {width}, 3) "
            "uint8 RGB"
        )


def _check_size(width: int, height: int, encoding: VideoEncoding, where: Any) -> None:
    if encoding.pix_fmt.startswith("yuv420") and (width % 2 or height % 2):
        raise ValueError(
            f"{where}: {encoding.pix_fmt} needs an even width and height, got {width}x{height}; crop or pad "
            "the frames by one pixel, or use pix_fmt='yuv444p' with codec 'libx264'"
        )


def _temp_sibling(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp.mp4", dir=path.parent)
    os.close(fd)
    honour_umask(tmp)  # mkstemp files are 0600; the renamed mp4 must be readable like any other output
    return Path(tmp)


def _encode(arr: np.ndarray, path: Path, fps: Fraction, encoding: VideoEncoding) -> None:
    """Encode (T, H, W, 3) uint8 into a new mp4 at `path` (not atomic: callers write to a temporary)."""
    if encoding.codec == "libsvtav1":
        # SVT-AV1 prints a banner to stderr on every encoder start unless told otherwise; keep a user's
        # explicit setting.
        os.environ.setdefault("SVT_LOG", "1")
    with av.open(str(path), "w", format="mp4") as c:
        stream = c.add_stream(encoding.codec, rate=fps, options=encoding.options())
        stream.width, stream.height, stream.pix_fmt = arr.shape[2], arr.shape[1], encoding.pix_fmt
        for n, img in enumerate(arr):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = n  # in the codec time base 1/fps: frame n presents at exactly n/fps seconds
            c.mux(stream.encode(frame))
        c.mux(stream.encode(None))


def encode_video(
    frames: Any, path: str | os.PathLike, fps: float, encoding: VideoEncoding = VideoEncoding()
) -> tuple[float, float]:
    """Write one (T, H, W, 3) uint8 clip as its own mp4 (LeRobot v2.1 layout), atomically; -> (0, T/fps)."""
    path, arr, rate = Path(path), np.asarray(frames), fps_fraction(fps)
    _check_frames(arr, arr.shape[2] if arr.ndim == 4 else -1, arr.shape[1] if arr.ndim == 4 else -1, path)
    _check_size(arr.shape[2], arr.shape[1], encoding, path)
    tmp = _temp_sibling(path)
    try:
        _encode(arr, tmp, rate, encoding)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return 0.0, float(len(arr) / rate)


@dataclass(frozen=True)
class EncodedSegment:
    """One episode encoded on its own, waiting to be appended to a many-episode file."""

    path: Path  # its temporary mp4
    num_frames: int  # frames in it
    size_bytes: int  # its compressed size on disk (LeRobot's rollover rule compares it to the limit)


def encode_segment(
    frames: Any, directory: str | os.PathLike, fps: float, encoding: VideoEncoding = VideoEncoding()
) -> EncodedSegment:
    """frames (T, H, W, 3) uint8 RGB -> one episode encoded into a temporary mp4 in `directory`."""
    arr = np.asarray(frames)
    if arr.ndim != 4:
        raise ValueError(f"frames have shape {arr.shape}; expected (T, H, W, 3) uint8 RGB")
    _check_frames(arr, arr.shape[2], arr.shape[1], directory)
    _check_size(arr.shape[2], arr.shape[1], encoding, directory)
    tmp = _temp_sibling(Path(directory) / "segment.mp4")
    try:
        _encode(arr, tmp, fps_fraction(float(fps)), encoding)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return EncodedSegment(tmp, len(arr), tmp.stat().st_size)


class VideoWriter:
    """Append episodes' frames to one mp4; use as a context manager (an exception discards the file).

    Like LeRobot, each episode is encoded on its own (`encode_segment`), so that its compressed size is known
    before it is placed, then remuxed without re-encoding after the previous ones, its timestamps shifted so
    that frame i of the episode presents at exactly from_timestamp + i/fps. The file is built under a
    temporary name next to `path` and renamed onto it by `close()`: a crash never leaves a truncated mp4.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fps: float,
        width: int,
        height: int,
        encoding: VideoEncoding = VideoEncoding(),
    ):
        self.path = Path(path)
        self.fps = fps_fraction(fps)
        self.width, self.height = int(width), int(height)
        self.encoding = encoding
        _check_size(self.width, self.height, encoding, self.path)
        self._tmp = _temp_sibling(self.path)
        self._container: Any = None  # opened by the first segment, whose stream is the template
        self._stream: Any = None
        self.num_frames = 0  # frames appended so far (= the next frame's index in the file)
        self.size_bytes = 0  # compressed bytes appended so far
        self.num_segments = 0  # episodes appended so far

    def append(self, frames: Any) -> tuple[float, float]:
        """frames (T, H, W, 3) uint8 RGB -> (from_timestamp, to_timestamp) of the new segment in seconds."""
        arr = np.asarray(frames)
        _check_frames(arr, self.width, self.height, self.path)
        return self.append_segment(encode_segment(arr, self.path.parent, self.fps, self.encoding))

    def append_segment(self, seg: EncodedSegment) -> tuple[float, float]:
        """Remux an encoded episode after the previous ones (and delete its temporary file)."""
        start = Fraction(self.num_frames) / self.fps
        try:
            with av.open(str(seg.path)) as src:
                s_in = src.streams.video[0]
                if self._container is None:
                    self._container = av.open(
                        str(self._tmp), "w", format="mp4", options={"movflags": "faststart"}
                    )
                    self._stream = self._container.add_stream_from_template(
                        s_in, opaque=True
                    )  # copy, no codec
                    self._stream.time_base = s_in.time_base
                shift = start / s_in.time_base
                if shift.denominator != 1:
                    raise VideoError(
                        f"{self.path}: time base {s_in.time_base} cannot place frames exactly at {self.fps} "
                        "fps; use an integer fps"
                    )
                for pkt in src.demux(s_in):
                    if pkt.dts is None:  # the demuxer's end-of-stream marker
                        continue
                    pkt.pts, pkt.dts = pkt.pts + int(shift), pkt.dts + int(shift)
                    pkt.stream = self._stream
                    self._container.mux(pkt)
        finally:
            seg.path.unlink(missing_ok=True)
        self.num_frames += seg.num_frames
        self.size_bytes += seg.size_bytes
        self.num_segments += 1
        return float(start), float(Fraction(self.num_frames) / self.fps)

    def close(self) -> Path:
        """Finish the file and rename it onto `path`."""
        if self._container is None:
            self._tmp.unlink(missing_ok=True)
            raise ValueError(f"{self.path}: no frames were appended; an mp4 needs at least one episode")
        self._container.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the partial file."""
        if self._container is not None:
            try:
                self._container.close()
            except Exception:  # the container may be unusable after the error that led here
                logger.debug("closing %s after an error failed", self._tmp, exc_info=True)
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass(frozen=True)
class VideoInfo:
    """What the container header says about a file's first video stream."""

    width: int  # frame width in pixels
    height: int  # frame height in pixels
    fps: float  # nominal frame rate
    num_frames: int  # frames in the stream (from the mp4 sample table; estimated from duration otherwise)
    codec: str  # FFmpeg canonical codec name, e.g. "av1"
    pix_fmt: str  # stored pixel format, e.g. "yuv420p"

    def lerobot_info(self) -> dict[str, Any]:
        """The "info" block LeRobot puts on a video feature in info.json (`get_video_info`)."""
        fps: float | int = int(self.fps) if float(self.fps).is_integer() else self.fps
        return {
            "video.height": self.height,
            "video.width": self.width,
            "video.codec": self.codec,
            "video.pix_fmt": self.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        }


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Read a video's header (no decoding)."""
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise VideoError(f"{path} has no video stream; re-encode it with a video track")
            s = c.streams.video[0]
            rate = s.average_rate or s.base_rate or s.guessed_rate
            fps = float(rate) if rate else 0.0
            n = int(s.frames or 0)
            if n == 0 and fps > 0:
                dur = float(s.duration * s.time_base) if s.duration else (c.duration or 0) / av.time_base
                n = round(dur * fps)
            return VideoInfo(s.width, s.height, fps, n, s.codec.canonical_name, s.pix_fmt)
    except av.error.FFmpegError as e:
        raise VideoError(f"cannot read video {path}: {e}; check that the file is a complete mp4") from e


def _unflip(frames: np.ndarray, flip: Flip) -> np.ndarray:
    """Undo a stored flip on (N, H, W, 3) frames (renderers such as LIBERO's store images upside down)."""
    if flip == "vertical":
        frames = frames[:, ::-1]
    elif flip == "horizontal":
        frames = frames[:, :, ::-1]
    elif flip == "both":
        frames = frames[:, ::-1, ::-1]
    return np.ascontiguousarray(frames)


class _LazyFrames:
    """Indexing shared by the lazy frame sequences: int, slice, int/bool arrays, and (index, ...) tuples."""

    shape: tuple[int, ...]
    dtype = np.dtype(np.uint8)

    def __len__(self) -> int:
        return int(self.shape[0])

    def _bound(self) -> int:  # int indices below this are "meant to exist" (VideoFrames: the row count)
        return len(self)

    def _get(self, idx: np.ndarray) -> np.ndarray:  # sorted unique in-range ints -> (N, H, W, 3)
        raise NotImplementedError

    def __getitem__(self, index: Any) -> np.ndarray:
        if isinstance(index, tuple):
            if not index:
                return self[:]
            head, rest = index[0], index[1:]
            out = self[head]
            return out[rest] if isinstance(head, int | np.integer) else out[(slice(None), *rest)]
        n = len(self)
        if isinstance(index, int | np.integer):
            i = int(index) + n if index < 0 else int(index)
            if not 0 <= i < max(n, self._bound()):
                raise IndexError(f"frame index {index} is out of range for {n} frames")
            return self._fetch(np.array([i]))[0]
        if isinstance(index, slice):
            idx = np.arange(n)[index]
        else:
            idx = np.asarray(index)
            if idx.dtype == bool:
                if idx.shape != (n,):
                    raise IndexError(f"boolean frame mask has shape {idx.shape}, expected ({n},)")
                idx = np.flatnonzero(idx)
            elif not np.issubdtype(idx.dtype, np.integer) and idx.size:
                raise IndexError(f"frame indices must be integers or booleans, got dtype {idx.dtype}")
            idx = idx.astype(np.int64)
            idx = np.where(idx < 0, idx + n, idx)
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise IndexError(f"frame indices {index!r} are out of range for {n} frames")
        return self._fetch(idx)

    def _fetch(self, idx: np.ndarray) -> np.ndarray:
        flat = idx.reshape(-1)
        if flat.size == 0:
            return np.zeros((*idx.shape, *self.shape[1:]), np.uint8)
        uniq, inv = np.unique(flat, return_inverse=True)
        return self._get(uniq)[inv].reshape(*idx.shape, *self.shape[1:])

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)


class VideoFrames(_LazyFrames):
    """One episode's segment of a video file as a lazy (T, H, W, 3) uint8 array.

    Frame i is the frame whose presentation time is start_s + i/fps (within `tolerance_s`); the file is
    opened on first access and frames are decoded from the keyframe before the first one requested. The
    last decoded run is cached (at most `cache_bytes`), so reading an episode frame by frame decodes it once.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float,
        length: int,
        start_s: float = 0.0,
        end_s: float | None = None,
        width: int | None = None,
        height: int | None = None,
        file_frames: int | None = None,
        flip: Flip = "none",
        threads: int = 1,
        tolerance_s: float = 1e-4,
        cache_bytes: int = 256 << 20,
        camera: str = "?",
        episode: str = "?",
    ):
        self.path = Path(path)
        self.fps = float(fps)
        self.length = int(length)  # rows of the episode, i.e. frames the data expects
        self.start_s = float(start_s)
        self.flip: Flip = flip
        self.threads = int(threads)  # decoder threads (1 = one core; 0 = FFmpeg's automatic choice)
        self.tolerance_s = float(tolerance_s)
        self.cache_bytes = int(cache_bytes)
        self.camera, self.episode = camera, episode
        self._first = round(self.start_s * self.fps)  # index of frame 0 in the file
        # frames the episode's segment [start_s, end_s) spans; beyond it lies the next episode
        self._segment = None if end_s is None else round((float(end_s) - self.start_s) * self.fps)
        self._size = (height, width) if width and height else None
        self._file_frames = file_frames
        self._container: Any = None
        self._cache: tuple[int, np.ndarray] | None = None  # (first index, frames) of the last decoded run

    def content_digest(self) -> str:
        """What `ervla.data.fingerprint` records of these frames, without decoding: the compressed packets of
        the episode's segment (from the keyframe at or before its start, the frames it decodes from, up to
        its end; times relative to its start) and the stream's codec parameters. An edit of one episode of
        a many-episode v3 file changes that episode's digest only; a file without a segment end (v2.1: one
        file per episode), or one the demuxer cannot seek, is digested whole."""
        from ervla.data.fingerprint import file_digest

        shape = [self._segment, self.length, self.fps, self.flip, self._size]
        if self._segment is None:
            return f"video:{file_digest(self.path)}:{shape}"
        try:
            return f"video-packets:{self._packet_digest()}:{shape}"
        except (av.error.FFmpegError, OSError, ValueError, IndexError):
            return f"video:{file_digest(self.path)}:{self.start_s}:{shape}"

    def _packet_digest(self) -> str:
        with av.open(str(self.path)) as c:
            st = c.streams.video[0]
            cc = st.codec_context
            tb = float(st.time_base)
            # not the decoder's name: which decoder PyAV picks depends on the machine, the content does not
            h = hashlib.sha256(repr([cc.width, cc.height, str(st.time_base)]).encode())
            h.update(bytes(cc.extradata or b""))
            start = round(self.start_s / tb)
            end = round((self.start_s + self._segment / self.fps) / tb) - round(0.5 / self.fps / tb)
            c.seek(start, stream=st, backward=True, any_frame=False)
            for pkt in c.demux(st):
                t = pkt.dts if pkt.dts is not None else pkt.pts
                if t is None:  # the demuxer's end-of-stream marker
                    break
                if t >= end:  # decode order: every later packet belongs to a later episode
                    break
                rel = [None if pkt.pts is None else pkt.pts - start, t - start, bool(pkt.is_keyframe)]
                h.update(repr(rel).encode())
                h.update(bytes(pkt))
        return h.hexdigest()

    # ---- header ---------------------------------------------------------------------------------------
    def _probe(self) -> None:
        info = probe_video(self.path)
        if self._size is None:
            self._size = (info.height, info.width)
        if self._file_frames is None:
            self._file_frames = info.num_frames

    @property
    def available(self) -> int:
        """Frames the file actually holds for this episode (< length when the video is short)."""
        if self._file_frames is None:
            self._probe()
        n = min(self.length, int(self._file_frames) - self._first)
        return max(0, n if self._segment is None else min(n, self._segment))

    @property
    def shape(self) -> tuple[int, int, int, int]:  # type: ignore[override]
        if self._size is None:
            self._probe()
        return (self.available, *self._size, 3)

    def _bound(self) -> int:
        return (
            self.length
        )  # a missing frame the rows expect is a VideoError naming the file, not an IndexError

    def where(self) -> str:
        """Names the file, camera, episode and segment start, for error messages."""
        return (
            f"video {self.path} (camera {self.camera!r}, episode {self.episode!r}, from {self.start_s:.6g} s)"
        )

    # ---- decoding ------------------------------------------------------------------------------------
    def _open(self) -> Any:
        if self._container is None:
            try:
                self._container = av.open(str(self.path))
            except av.error.FFmpegError as e:
                raise VideoError(f"cannot open {self.where()}: {e}") from e
            ctx = self._container.streams.video[0].codec_context
            ctx.thread_count = self.threads
            if self.threads != 1:
                ctx.thread_type = "AUTO"
        return self._container

    def close(self) -> None:
        """Release the open file and the cache (they come back on the next access)."""
        if self._container is not None:
            self._container.close()
        self._container, self._cache = None, None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: the av module may already be gone
            self.close()

    def __getstate__(self) -> dict[str, Any]:  # picklable for DataLoader workers: no handle, no cache
        state = self.__dict__.copy()
        state["_container"], state["_cache"] = None, None
        return state

    def _get(self, idx: np.ndarray) -> np.ndarray:
        if idx[-1] >= self.available:
            raise VideoError(
                f"{self.where()} holds {self.available} frames for this episode but its data has "
                f"{self.length} rows (frame {int(idx[-1])} requested); re-encode the video or trim the "
                "episode"
            )
        H, W = self._size
        out = np.empty((len(idx), H, W, 3), np.uint8)
        todo = np.ones(len(idx), bool)
        if self._cache is not None:
            c0, cached = self._cache
            hit = (idx >= c0) & (idx < c0 + len(cached))
            out[hit] = cached[idx[hit] - c0]
            todo &= ~hit
        if todo.any():
            need = idx[todo]
            # Runs of nearby frames are decoded in one pass; a gap longer than 16 frames costs a new seek.
            breaks = np.flatnonzero(np.diff(need) > 16) + 1
            for run in np.split(need, breaks):
                a, b = int(run[0]), int(run[-1]) + 1
                if b - a == 1 and self._cache is not None and a == self._cache[0] + len(self._cache[1]):
                    b = min(self.available, a + 16)  # reading frame by frame: decode a little ahead
                frames = self._decode(a, b)
                sel = (idx >= a) & (idx < b) & todo
                out[sel] = frames[idx[sel] - a]
                if frames.nbytes <= self.cache_bytes:
                    self._cache = (a, frames)
        return out

    def _decode(self, a: int, b: int) -> np.ndarray:
        """Decode episode frames [a, b) -> (b - a, H, W, 3) uint8, flips undone."""
        c = self._open()
        stream = c.streams.video[0]
        H, W = self._size
        out = np.empty((b - a, H, W, 3), np.uint8)
        got = np.zeros(b - a, bool)
        target = self.start_s + a / self.fps
        try:
            c.seek(
                max(0, math.floor(target / stream.time_base)), stream=stream, backward=True, any_frame=False
            )
            for frame in c.decode(stream):
                if frame.pts is None:
                    raise VideoError(f"{self.where()} has a frame without a timestamp; re-encode the video")
                t = float(frame.pts * stream.time_base)
                k = round((t - self.start_s) * self.fps)
                if abs(t - (self.start_s + k / self.fps)) > self.tolerance_s:
                    raise VideoError(
                        f"{self.where()}: a frame sits at {t:.6f} s, off the {self.fps:g} fps grid by more "
                        f"than {self.tolerance_s} s; re-encode the video at the dataset's fps"
                    )
                if k < a:
                    continue
                if k >= b:
                    break
                img = frame.to_ndarray(format="rgb24")
                if img.shape != (H, W, 3):
                    raise VideoError(
                        f"{self.where()} has {img.shape[1]}x{img.shape[0]} frames, expected {W}x{H}"
                    )
                out[k - a], got[k - a] = img, True
        except av.error.FFmpegError as e:
            raise VideoError(f"decoding {self.where()} failed: {e}") from e
        if not got.all():
            miss = a + int(np.argmin(got))
            raise VideoError(
                f"{self.where()} has no frame at {self.start_s + miss / self.fps:.6f} s (episode frame "
                f"{miss}); the episode has {self.length} rows; re-encode the video or trim the episode"
            )
        return _unflip(out, self.flip) if self.flip != "none" else out


class ImageFrames(_LazyFrames):
    """Encoded images (PNG/JPEG bytes, e.g. LeRobot "image" features in parquet) decoded on access."""

    def __init__(
        self,
        items: Sequence[bytes | None],
        *,
        width: int,
        height: int,
        loader: Callable[[int], bytes] | None = None,
        flip: Flip = "none",
        camera: str = "?",
        episode: str = "?",
    ):
        self._items = list(items)  # encoded bytes per frame; None = ask `loader` (e.g. a file path)
        self._loader = loader
        self.flip: Flip = flip
        self.camera, self.episode = camera, episode
        self.shape = (len(self._items), int(height), int(width), 3)

    def content_digest(self) -> str:
        """What `ervla.data.fingerprint` records of these frames: every encoded image's bytes."""
        h = hashlib.sha256(f"images:{self.shape}:{self.flip}".encode())
        for i, data in enumerate(self._items):
            data = data if data is not None else self._loader(i) if self._loader is not None else b""
            h.update(len(data).to_bytes(8, "little"))
            h.update(data)
        return f"images:{h.hexdigest()}"

    def _get(self, idx: np.ndarray) -> np.ndarray:
        from PIL import Image

        out = np.empty((len(idx), *self.shape[1:]), np.uint8)
        for j, i in enumerate(idx):
            data = self._items[i]
            if data is None:
                if self._loader is None:
                    raise ValueError(
                        f"image {i} of camera {self.camera!r}, episode {self.episode!r} has no bytes and no "
                        "path; re-export the dataset with embedded images"
                    )
                data = self._loader(int(i))
            with Image.open(io.BytesIO(data)) as im:
                img = np.asarray(im.convert("RGB"))
            if img.shape != self.shape[1:]:
                raise ValueError(
                    f"image {i} of camera {self.camera!r}, episode {self.episode!r} is "
                    f"{img.shape[1]}x{img.shape[0]}, expected {self.shape[2]}x{self.shape[1]} "
                    "(info.json shape); fix the feature's shape"
                )
            out[j] = img
        return _unflip(out, self.flip) if self.flip != "none" else out
