"""The Kinova wrist camera: its RTSP colour stream ``rtsp://<arm ip>/color`` read with OpenCV.

A reader thread decodes frames as they come and keeps only the newest (``LatestFrame``), so a
slow consumer never reads a queue of old frames. ``gstreamer=True`` opens HoMeR's low-latency
GStreamer pipeline (``rtspsrc latency=0 ... appsink sync=false max-buffers=1 drop=true``; needs an
OpenCV built with GStreamer); otherwise OpenCV's FFmpeg backend reads the URL (higher latency, works
with pip's opencv-python-headless). Any source VideoCapture accepts works, a video file included.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from homer_robot.cameras.base import CameraError, CameraFrame, LatestFrame, as_transform, load_intrinsics

KINOVA_DEFAULT_IP = "192.168.1.10"
DEFAULT_FPS = 30.0


def kinova_color_url(arm_ip: str = KINOVA_DEFAULT_IP) -> str:
    """The Kinova Gen3 vision module's colour stream."""
    return f"rtsp://{arm_ip}/color"


def gstreamer_pipeline(url: str, latency_ms: int = 0) -> str:
    """HoMeR's GStreamer pipeline for an RTSP URL: no jitter buffer, one buffer, late frames dropped."""
    return (
        f"rtspsrc location={url} latency={int(latency_ms)} ! decodebin ! videoconvert ! "
        "appsink sync=false max-buffers=1 drop=true"
    )


class RtspCamera:
    """A colour-only camera read from an RTSP stream (or any OpenCV video source) by a reader thread.

    ``intrinsics`` is a 3x3 K or a JSON file (``load_intrinsics``), None where unknown (the dense
    policy needs only the image). ``max_fps`` paces the reads, as HoMeR does (reading faster than the
    stream adds latency spikes); None reads as fast as frames decode. When the source ends or fails
    the last frame stays, growing older: check ``frame.age_s()``. With ``gstreamer=True`` a source
    holding ``!`` is taken as a whole GStreamer pipeline, a URL gets ``gstreamer_pipeline(url)``.
    """

    def __init__(
        self,
        source: str | Path,
        name: str = "wrist",
        intrinsics: ArrayLike | str | Path | None = None,
        base_from_camera: ArrayLike | None = None,
        gstreamer: bool = False,
        max_fps: float | None = DEFAULT_FPS,
        open_timeout_s: float = 10.0,
    ) -> None:
        self.name = name
        self.source = str(source)
        self.intrinsics = None if intrinsics is None else load_intrinsics(intrinsics)
        self.base_from_camera = None if base_from_camera is None else as_transform(base_from_camera, "base_from_camera")
        self._min_period_s = 0.0 if not max_fps else 1.0 / max_fps
        try:
            import cv2  # the robot extra: every `homer` command imports this module (through camera_specs)
        except ImportError as exc:
            raise CameraError(f"camera {name!r}: reading an RTSP stream needs OpenCV, the robot extra ({exc})") from exc
        if gstreamer:
            pipeline = self.source if "!" in self.source else gstreamer_pipeline(self.source)
            self._capture = cv2.VideoCapture(pipeline, cv2.CAP_GSTREAMER)
        else:
            self._capture = cv2.VideoCapture(self.source)
        if not self._capture.isOpened():
            hint = (
                " (the GStreamer pipeline needs OpenCV built with GStreamer; try gstreamer=False)"
                if gstreamer
                else " (is the arm on and the address right?)"
                if self.source.startswith("rtsp://")
                else ""
            )
            raise CameraError(f"camera {name!r}: cannot open video source {self.source}{hint}")
        self._capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._latest = LatestFrame(name)
        self._stop = threading.Event()
        self.finished = threading.Event()
        self._open_timeout_s = open_timeout_s
        self._thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self._thread.start()

    @classmethod
    def kinova(cls, arm_ip: str = KINOVA_DEFAULT_IP, **kwargs) -> RtspCamera:
        """The Kinova wrist camera at ``rtsp://<arm_ip>/color`` (keyword arguments as ``RtspCamera``)."""
        return cls(kinova_color_url(arm_ip), **kwargs)

    @property
    def frames_decoded(self) -> int:
        """Frames the reader has decoded (each replaced the one before)."""
        return self._latest.count

    def _run(self) -> None:
        last_read = 0.0
        try:
            while not self._stop.is_set():
                wait_s = last_read + self._min_period_s - time.monotonic()
                if wait_s > 0:
                    self._stop.wait(wait_s)
                ok, bgr = self._capture.read()
                last_read = time.monotonic()
                if not ok or bgr is None:
                    self._latest.fail(f"the video source {self.source} ended or stopped sending frames")
                    return
                rgb = np.ascontiguousarray(bgr[:, :, ::-1])
                self._latest.publish(
                    lambda index, stamp, rgb=rgb: CameraFrame(
                        self.name, rgb, None, self.intrinsics, stamp, index, self.base_from_camera
                    ),
                    last_read,
                )
        except Exception as error:  # the thread must report, not die silently
            self._latest.fail(f"reader failed: {error!r}")
        finally:
            self.finished.set()

    def read(self, timeout_s: float | None = None) -> CameraFrame:
        """The newest frame; waits at most ``timeout_s`` (default: ``open_timeout_s``) for the first one."""
        return self._latest.get(self._open_timeout_s if timeout_s is None else timeout_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._capture.release()

    def __enter__(self) -> RtspCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
