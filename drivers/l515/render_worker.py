"""Rendering for the simulated L515, in the feeder thread or in a worker process of its own.

Ray casting a frame takes ~25 ms of CPU and holds the GIL for much of it; in
the process that also runs the X4M05 emulator, the robot-base simulator, the
drivers and the recorder it cannot keep 30 Hz on two cores. :class:`RenderWorker`
moves the rendering into a separate process (``spawn``: the parent has threads
and Open3D / librealsense state that must not be forked) which builds its own
copy of the scene from the same :class:`~drivers.sim.scene.SceneConfig` (the
scene is deterministic in its config and seed). The device pose is *not* part of
that copy: the parent's motion may be driven live by the robot-base simulator,
so every request carries the pose to render from. Images come back through
shared memory (one slot per request in flight), so no frame is pickled.

:class:`InProcessRenderer` renders in the caller's thread from the very scene
object it was given, for scenes a test mutates in place and for renderers that
are not a :class:`~drivers.sim.scene.Scene`. Both go through :func:`render_capture`,
so both give the same images bit for bit.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from drivers.sim.sensors import SensorModel

MAX_DEPTH_BYTES = 1024 * 768 * 2
"""The largest z16 image (1024×768)."""
MAX_COLOR_BYTES = 1280 * 720 * 3
"""The largest rgb8 image (1280×720)."""
SLOTS = 2
"""Requests in flight: the worker renders frame n + 1 while the parent injects frame n."""
READY_TIMEOUT_S = 120.0
"""Upper bound for the worker to import Open3D and build its scene (seconds on an idle machine)."""


@dataclass(frozen=True)
class RenderJob:
    """One capture to render: at scene time ``t`` from ``world_from_device``."""

    t: float
    world_from_device: np.ndarray
    depth: SensorModel
    ideal: bool
    color: SensorModel | None = None
    """Also render the colour image (always ideal, from the same pose), if the host streams colour."""


@dataclass
class Capture:
    """What one render gives the simulator. ``raw`` and ``rgb`` may live in a shared-memory
    slot: use them, then call :meth:`release` before the next job is submitted."""

    raw: np.ndarray
    """uint16 (H, W) depth in device units."""
    rgb: np.ndarray | None
    truth: list[dict[str, Any]]
    render_s: float
    release: Callable[[], None] = lambda: None


def render_capture(scene: Any, job: RenderJob) -> Capture:
    """Render ``job`` with ``scene`` (anything with ``Scene.render``'s signature)."""
    from drivers.l515.simulator import color_image

    t0 = time.perf_counter()
    rendered = scene.render(job.depth, job.t, ideal=job.ideal, pose=job.world_from_device)
    raw = job.depth.to_raw(np.asarray(rendered.depth_m, np.float32))
    rgb = None
    if job.color is not None:
        coarse, k = coarse_color_model(job.color)
        seen = scene.render(coarse, job.t, ideal=True, pose=job.world_from_device)
        rgb = color_image(np.asarray(seen.depth_m), np.asarray(seen.instances))
        rgb = np.ascontiguousarray(np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)[:job.color.height, :job.color.width])
    return Capture(raw, rgb, rendered.truth, time.perf_counter() - t0)


COLOR_RENDER_WIDTH = 320
"""Widest colour image ray-cast; larger modes are cast on a coarser grid of the same field of view and
enlarged. A 1280×720 cast per frame is 12 depth frames' work, which held the simulated L515 at 16 Hz with
colour on; the colour stream only encodes depth and people (:func:`~drivers.l515.simulator.color_image`)."""


def coarse_color_model(model: SensorModel) -> tuple[SensorModel, int]:
    """The colour camera with pixels ``k`` times larger (``k`` = 1 up to 320 px wide), and ``k``."""
    from drivers.l515.simulator import color_model

    k = max(1, -(-model.width // COLOR_RENDER_WIDTH))
    return (model, 1) if k == 1 else (color_model(-(-model.width // k), -(-model.height // k)), k)


class InProcessRenderer:
    """Renders in the caller's thread from the scene object itself (one job at a time)."""

    capacity = 1
    pid: int | None = None

    def __init__(self, scene: Any) -> None:
        self.scene = scene
        self._done: deque[Capture] = deque()

    def submit(self, job: RenderJob) -> None:
        self._done.append(render_capture(self.scene, job))

    def result(self, timeout_s: float) -> Capture | None:
        return self._done.popleft() if self._done else None

    def close(self) -> None:
        self._done.clear()


@dataclass(frozen=True)
class _Request:
    slot: int
    job: RenderJob


@dataclass(frozen=True)
class _Reply:
    slot: int
    depth_shape: tuple[int, int]
    color_shape: tuple[int, int, int] | None
    truth: list[dict[str, Any]]
    render_s: float
    error: str | None = None


class WorkerDied(RuntimeError):
    """The render worker is gone (it crashed or was killed)."""


class RenderWorker:
    """A render process with its own copy of the scene; ``submit`` / ``result`` in order, ``SLOTS`` deep."""

    capacity = SLOTS

    def __init__(self, scene_config: Any, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        ctx = mp.get_context("spawn")
        self._slots = [SharedMemory(create=True, size=MAX_DEPTH_BYTES + MAX_COLOR_BYTES) for _ in range(SLOTS)]
        self._free = list(range(SLOTS))
        self._in_flight: deque[int] = deque()
        self._conn, child = ctx.Pipe()
        # The worker's scene gets no motion: its pose comes with each request.
        self._process = ctx.Process(target=_worker_main, name="l515-render",
                                    args=(replace(scene_config, motion=None), child, [s.name for s in self._slots]),
                                    daemon=True)
        try:
            self._process.start()
            child.close()  # only the worker holds it now: its end closing is how we see the worker die
            if not self._conn.poll(ready_timeout_s):
                raise WorkerDied(f"render worker not ready after {ready_timeout_s:.0f} s")
            self._recv()
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int | None:
        return self._process.pid

    @property
    def segment_names(self) -> list[str]:
        return [s.name for s in self._slots]

    def submit(self, job: RenderJob) -> None:
        slot = self._free.pop(0)
        self._in_flight.append(slot)
        self._conn.send(_Request(slot, job))

    def result(self, timeout_s: float) -> Capture | None:
        """The oldest job's capture, or None if it is not ready within ``timeout_s``."""
        if not self._in_flight or not self._conn.poll(timeout_s):
            return None
        reply: _Reply = self._recv()
        slot = self._in_flight.popleft()
        assert reply.slot == slot, (reply.slot, slot)
        buf = self._slots[slot].buf
        h, w = reply.depth_shape
        raw = np.ndarray((h, w), np.uint16, buffer=buf)
        rgb = None if reply.color_shape is None else np.ndarray(reply.color_shape, np.uint8, buffer=buf,
                                                                  offset=MAX_DEPTH_BYTES)
        return Capture(raw, rgb, reply.truth, reply.render_s, release=lambda: self._free.append(slot))

    def _recv(self) -> Any:
        try:
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise WorkerDied(f"render worker exited (code {self._process.exitcode})") from exc
        if getattr(reply, "error", None):
            raise WorkerDied(f"render worker failed: {reply.error}")
        return reply

    def close(self) -> None:
        """Stop the worker (asking first, then terminating) and unlink the shared memory."""
        if self._process.pid is not None and self._process.is_alive():
            try:
                self._conn.send(None)
            except (OSError, ValueError):
                pass
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=5.0)
        self._conn.close()
        for segment in self._slots:
            segment.unlink()
            try:
                segment.close()
            except BufferError:  # a capture still views it; the mapping goes with the last view
                pass
        self._slots = []


def _worker_main(scene_config: Any, conn: Connection, slot_names: list[str]) -> None:
    """The worker: build the scene, then render requests until told to stop or the parent is gone."""
    from drivers.sim.scene import Scene

    parent = os.getppid()
    slots = [SharedMemory(name=n) for n in slot_names]
    try:
        scene = Scene(scene_config)
        conn.send(_Reply(-1, (0, 0), None, [], 0.0))  # ready
        while True:
            if not conn.poll(0.5):
                if os.getppid() != parent:  # orphaned: the parent died without closing the pipe
                    return
                continue
            request = conn.recv()
            if request is None:
                return
            conn.send(_render_into(scene, request, slots[request.slot].buf))
    except (EOFError, OSError, KeyboardInterrupt):
        return  # the parent is gone or closing
    finally:
        for s in slots:
            s.close()


def _render_into(scene: Any, request: _Request, buf: memoryview) -> _Reply:
    try:
        capture = render_capture(scene, request.job)
    except Exception as exc:  # reported to the parent, which raises it in the feeder
        return _Reply(request.slot, (0, 0), None, [], 0.0, error=f"{type(exc).__name__}: {exc}")
    np.ndarray(capture.raw.shape, np.uint16, buffer=buf)[...] = capture.raw
    color_shape = None
    if capture.rgb is not None:
        color_shape = capture.rgb.shape
        np.ndarray(color_shape, np.uint8, buffer=buf, offset=MAX_DEPTH_BYTES)[...] = capture.rgb
    return _Reply(request.slot, capture.raw.shape, color_shape, capture.truth, capture.render_s)


__all__ = ["RenderJob", "Capture", "render_capture", "InProcessRenderer", "RenderWorker", "WorkerDied"]
