"""Camera streams as MP4 through PyAV (H.264 by default; AV1 and MPEG-4 also read).

What PyAV 18's bundled FFmpeg offers on this machine: ``libx264`` encodes and
``h264`` decodes; ``libsvtav1`` encodes AV1 and ``libdav1d``/``av1`` decode
it (LeRobot's default codec); ``mpeg4`` does both. Frames are ``uint8 RGB
[H, W, 3]``, stored as ``yuv420p``.

Every stream is written with time base ``1/fps`` and ``pts = frame number``,
so frame ``i`` of an episode that starts at ``from_timestamp`` is the frame
whose presentation time is ``from_timestamp + i / fps``. Episodes are joined
into one file by remuxing packets with shifted timestamps (no re-encoding).
"""

from __future__ import annotations

import fractions
import os
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np

from cortex_sdk.errors import CorruptDatasetError, DatasetError

DEFAULT_CODEC = "libx264"
REMUXABLE_CODECS = ("libx264", "mpeg4")
"""Codecs whose files this module can join by remuxing (their decoders share the encoder's name space)."""


def _check_codec(codec: str) -> None:
    try:
        av.codec.Codec(codec, "w")
    except av.codec.codec.UnknownCodecError:
        raise DatasetError(
            f"video codec {codec!r} cannot be written by this PyAV build; use 'libx264' (H.264), "
            "'libsvtav1' (AV1) or 'mpeg4'"
        ) from None


class VideoEncoder:
    """Encode frames one at a time into an MP4 file (the file is complete after :meth:`close`).

    ``crf`` trades size for quality (lower is better); ``gop`` is the key-frame
    interval: small values make random access during training cheap (LeRobot
    uses 2).
    """

    def __init__(self, path: str | Path, fps: int, height: int, width: int,
                 codec: str = DEFAULT_CODEC, crf: int = 23, gop: int = 2) -> None:
        _check_codec(codec)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.height, self.width = int(height), int(width)
        self.frames = 0
        self._container = av.open(str(self.path), "w", format="mp4")
        stream = self._container.add_stream(codec, rate=int(fps))
        stream.width, stream.height = self.width, self.height
        stream.pix_fmt = "yuv420p"
        stream.time_base = fractions.Fraction(1, int(fps))
        if codec == "libx264":
            stream.options = {"crf": str(crf), "g": str(gop), "preset": "veryfast", "tune": "zerolatency"}
        elif codec == "libsvtav1":
            stream.options = {"crf": str(crf), "g": str(gop), "preset": "10"}
        else:
            stream.options = {"g": str(gop)}
            stream.bit_rate = 400_000
        self._stream = stream

    def add(self, frame: np.ndarray) -> None:
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise DatasetError(
                f"camera frame for {self.path.name} has shape {frame.shape} dtype {frame.dtype}; "
                f"expected ({self.height}, {self.width}, 3) uint8 RGB"
            )
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self.frames
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._container = None
        with open(self.path, "rb") as f:
            os.fsync(f.fileno())


def encode_video(path: str | Path, frames: np.ndarray, fps: int, codec: str = DEFAULT_CODEC,
                 crf: int = 23, gop: int = 2) -> None:
    """Encode a ``[T, H, W, 3]`` uint8 array into ``path``."""
    frames = np.asarray(frames)
    enc = VideoEncoder(path, fps, frames.shape[1], frames.shape[2], codec=codec, crf=crf, gop=gop)
    try:
        for f in frames:
            enc.add(f)
    finally:
        enc.close()


def concat_videos(parts: Sequence[Path], frame_counts: Sequence[int], out_path: Path, fps: int) -> None:
    """Join MP4 files back to back by remuxing; part ``j`` starts at ``sum(frame_counts[:j]) / fps`` s."""
    out = av.open(str(out_path), "w", format="mp4")
    try:
        with av.open(str(parts[0])) as first:
            out_stream = out.add_stream_from_template(first.streams.video[0])
        offset_frames = 0
        for part, count in zip(parts, frame_counts, strict=True):
            with av.open(str(part)) as inp:
                stream = inp.streams.video[0]
                shift = int(round(offset_frames / fps / stream.time_base))
                for packet in inp.demux(stream):
                    if packet.dts is None:  # the flush packet
                        continue
                    packet.pts += shift
                    packet.dts += shift
                    packet.stream = out_stream
                    out.mux(packet)
            offset_frames += int(count)
    finally:
        out.close()
    with open(out_path, "rb") as f:
        os.fsync(f.fileno())


def probe_video(path: Path) -> dict:
    """The ``info`` block LeRobot stores per video feature, read from the file."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            cc = s.codec_context
            return {
                "video.height": int(cc.height),
                "video.width": int(cc.width),
                "video.codec": cc.name,
                "video.pix_fmt": cc.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": float(s.average_rate) if s.average_rate else None,
                "video.channels": 3,
                "has_audio": bool(c.streams.audio),
            }
    except (av.error.FFmpegError, IndexError) as exc:
        raise CorruptDatasetError(f"video {path} cannot be read ({exc}); restore or re-encode it") from None


def decode_frames(path: Path, timestamps: Sequence[float], fps: float) -> np.ndarray:
    """Frames of ``path`` at ``timestamps`` (seconds into the file) as ``[N, H, W, 3]`` uint8.

    Timestamps lie on the frame grid ``n / fps``; each decoded frame is
    matched to ``n = round(t * fps)``. Seeks to the key frame before the first
    request and decodes forward until the last one. A request with no frame
    means the file disagrees with its metadata: :class:`CorruptDatasetError`
    names the file.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.size == 0:
        raise DatasetError("decode_frames needs at least one timestamp")
    wanted = np.rint(ts * fps).astype(np.int64)
    need = set(wanted.tolist())
    last = int(wanted.max())
    got: dict[int, np.ndarray] = {}
    try:
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            tb = float(stream.time_base)
            first = int(wanted.min())
            c.seek(max(0, int((first - 0.5) / fps / tb)), stream=stream, backward=True, any_frame=False)
            for frame in c.decode(stream):
                t = frame.pts * tb if frame.pts is not None else float(frame.time)
                n = int(round(t * fps))
                if n in need:
                    got[n] = frame.to_ndarray(format="rgb24")
                if n >= last:
                    break
    except (av.error.FFmpegError, IndexError) as exc:  # IndexError: the file has no video stream
        raise CorruptDatasetError(f"video {path} cannot be decoded ({exc or 'no video stream'}); restore or "
                                  "re-encode it") from None
    missing = sorted(need - set(got))
    if missing:
        raise CorruptDatasetError(
            f"video {path} has no frame at timestamp(s) {[m / fps for m in missing[:5]]} s; the file is shorter "
            "than meta/episodes says or its timestamps disagree; re-encode the video or repair the metadata"
        )
    return np.stack([got[n] for n in wanted.tolist()])


def frame_numbers(path: Path, fps: float) -> tuple[list[int], tuple[int, int]]:
    """Decode every frame of ``path``: the frame numbers ``round(t * fps)`` in file order and the ``(H, W)`` size.

    What :func:`cortex_sdk.data.verify.verify_dataset` checks a video with:
    the file opens, every packet decodes and the frames sit where
    ``meta/episodes`` says. Pixels are not converted (that is what costs).
    """
    numbers: list[int] = []
    size = (0, 0)
    try:
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            tb = float(stream.time_base)
            for frame in c.decode(stream):
                t = frame.pts * tb if frame.pts is not None else float(frame.time)
                numbers.append(int(round(t * fps)))
                size = (int(frame.height), int(frame.width))
    except (av.error.FFmpegError, IndexError, ValueError) as exc:
        raise CorruptDatasetError(f"video {path} cannot be decoded ({exc or 'no video stream'}); restore or "
                                  "re-encode it") from None
    return numbers, size
