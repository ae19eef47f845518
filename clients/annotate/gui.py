"""The browser GUI of ``homer annotate`` (viser): widgets wired to an :class:`AnnotationSession`.

Every widget calls one session action and then redraws everything from the session's state, so
what the page shows is always the session's. Viser runs callbacks on its own threads; a lock
keeps actions one at a time. All browser tabs show the same session. The 3D scene shows the selected keypose's cloud at its first step
(world frame) and its salient point as a sphere; a click in the scene picks the salient point.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import viser
from homer.clients.annotate.render import MARKER_RGB
from homer.clients.annotate.session import AnnotationSession

from homer_policy.data.store import KEYPOSE_KINDS

SALIENT_RADIUS_M = 0.012
POINT_SIZE_M = 0.01
VIEW_OFFSET_M = np.array([-0.7, 0.0, 0.6])
"""Where the 3D view's camera starts, from the cloud's centre (world, m): behind and above it."""


def _keypose_option(k: int, start: int, end: int, kind: int, done: bool) -> str:
    return f"{k + 1}: steps {start}-{end - 1} ({KEYPOSE_KINDS[kind]}){' done' if done else ''}"


class AnnotatorGui:
    """The widgets of one viser server, each bound to a session action."""

    def __init__(self, server: viser.ViserServer, session: AnnotationSession) -> None:
        self.server = server
        self.session = session
        self._lock = threading.Lock()
        self._cloud_shown: tuple[str, int] | None = None  # (episode, first step) of the cloud on screen
        gui = server.gui
        self.status = gui.add_markdown("")
        self.episode = gui.add_dropdown("Episode", options=list(session.dataset.episodes))
        self.frame = gui.add_slider("Frame", min=0, max=max(1, session.labels.num_steps - 1), step=1, initial_value=0)
        self.timeline = gui.add_image(session.timeline(), label="Timeline")
        with gui.add_folder("Cameras"):
            self.views = {
                camera: gui.add_image(image, label=camera) for camera, image in session.camera_views().items()
            }
        with gui.add_folder("Mark the range"):
            self.range_text = gui.add_markdown("")
            self._button("Range starts here", session.range_from_frame)
            self._button("Range ends here", session.range_to_frame)
            self._button("Keypose (arm)", lambda: session.mark_range("keypose", "arm"))
            self._button("Keypose (base)", lambda: session.mark_range("keypose", "base"))
            self._button("Dense", lambda: session.mark_range("dense"))
            self._button("Terminate", lambda: session.mark_range("terminate"))
            self._button("Split at frame", session.split)
            self._button("Merge with next", session.merge)
        with gui.add_folder("Salient point"):
            self.keypose = gui.add_dropdown("Keypose", options=["none"])
            gui.add_markdown("Click the point cloud to set the selected keypose's salient point.")
            self._button("Accept the points shown", session.accept)
        self._button("Save episode", session.save, color="green")
        self._button("Next episode", session.next_episode)
        # Viser calls these for the GUI's own assignments too (no client then): only a person's count.
        self.episode.on_update(lambda event: event.client and self._act(self._select_episode))
        self.frame.on_update(
            lambda event: event.client and self._act(lambda: session.set_frame(int(self.frame.value)), scene=False)
        )
        self.keypose.on_update(lambda event: event.client and self._act(self._select_keypose))
        server.scene.on_click()(self._on_click)
        server.scene.set_up_direction("+z")
        self._redraw(scene=True)

    def _button(self, label: str, action: Callable[[], object], color: str | None = None) -> None:
        self.server.gui.add_button(label, color=color).on_click(lambda _: self._act(action))

    def _select_episode(self) -> None:
        index = self.session.dataset.episodes.index(self.episode.value)
        if index != self.session.episode_index:
            self.session.select_episode(index)

    def _select_keypose(self) -> None:
        options = list(self.keypose.options)
        if self.keypose.value in options and self.session.keyposes:
            k = options.index(self.keypose.value)
            if k != self.session.keypose:
                self.session.select_keypose(k)

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        self._act(lambda: self.session.click_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction)))

    def _act(self, action: Callable[[], object], scene: bool = True) -> None:
        """Run ``action``; a refused one (bad range, no keypose) shows its reason in the status line."""
        with self._lock:
            error = None
            try:
                action()
            except ValueError as exc:
                error = str(exc)
            self._redraw(scene, error)

    def _redraw(self, scene: bool, error: str | None = None) -> None:
        session = self.session
        labels = session.labels
        name = session.episode.name
        unsaved = " · **unsaved changes**" if name in session.unsaved else ""
        self.status.content = (
            f"**Episode {session.episode_index + 1}/{len(session.dataset)}** `{name}` · "
            f"{session.progress().text()}{unsaved}" + (f"\n\n⚠ {error}" if error else "")
        )
        self.range_text.content = f"Range: steps {session.range[0]}-{session.range[1] - 1}"
        with self.server.atomic():
            if self.episode.value != name:
                self.episode.value = name
            self.frame.max = max(1, labels.num_steps - 1)
            if int(self.frame.value) != session.frame:
                self.frame.value = session.frame
            options = [
                _keypose_option(k, s.start, s.end, s.kind, s.done and s.has_point)
                for k, s in enumerate(labels.keyposes)
            ] or ["none"]
            if tuple(self.keypose.options) != tuple(options):
                self.keypose.options = options
            wanted = options[session.keypose] if session.keypose is not None else options[0]
            if self.keypose.value != wanted:
                self.keypose.value = wanted
            self.timeline.image = session.timeline()
            for camera, image in session.camera_views().items():
                self.views[camera].image = image
        if scene:
            self._redraw_scene()
        self.server.flush()  # now, not at the end of viser's batching window

    def _redraw_scene(self) -> None:
        session = self.session
        if session.keypose is None:
            self._cloud_shown = None
            self.server.scene.add_point_cloud("/cloud", np.zeros((0, 3)), np.zeros((0, 3)), visible=False)
            self.server.scene.add_icosphere("/salient", radius=SALIENT_RADIUS_M, visible=False)
            return
        shown = (session.episode.name, session.keyposes[session.keypose].start)
        if shown != self._cloud_shown:  # the cloud is sent again only when it changes
            self._cloud_shown = shown
            cloud = session.keypose_cloud()
            centre = cloud[:, :3].mean(axis=0)
            self.server.initial_camera.look_at = tuple(centre)
            self.server.initial_camera.position = tuple(centre + VIEW_OFFSET_M)
            colours = (np.clip(cloud[:, 3:6], 0.0, 1.0) * 255).astype(np.uint8)
            self.server.scene.add_point_cloud(
                "/cloud", cloud[:, :3].astype(np.float32), colours, point_size=POINT_SIZE_M, precision="float32"
            )
        point = np.asarray(session.keyposes[session.keypose].salient_point_world)
        self.server.scene.add_icosphere(
            "/salient",
            radius=SALIENT_RADIUS_M,
            color=MARKER_RGB,
            position=tuple(np.nan_to_num(point)),
            visible=bool(np.isfinite(point).all()),
        )


def serve(session: AnnotationSession, host: str = "127.0.0.1", port: int = 8080) -> viser.ViserServer:
    """A viser server at ``host:port`` showing ``session``; every browser tab shows the same session."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.gui.configure_theme(control_width="large")
    AnnotatorGui(server, session)
    return server
