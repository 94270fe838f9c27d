"""Reading back the videos the product writes."""

from __future__ import annotations

import re
import subprocess

import imageio_ffmpeg


def mp4_stream(path) -> tuple[str, int, tuple[int, int]]:
    """(codec, frame count, (width, height)) of an MP4's video stream, read by the ffmpeg
    imageio-ffmpeg ships (it has no ffprobe: `ffmpeg -i` prints the stream line,
    `count_frames_and_secs` decodes)."""
    info = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                          capture_output=True, text=True).stderr
    stream = re.search(r"Video: (\w+).*?, (\d+)x(\d+)", info)
    if stream is None:
        return info, 0, (0, 0)
    frames = imageio_ffmpeg.count_frames_and_secs(path)[0]
    return stream.group(1), frames, (int(stream.group(2)), int(stream.group(3)))
