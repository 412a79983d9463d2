"""The system itself in viser's 3-D scene, replaying the current episode.

The true state is drawn solid, the estimate as a translucent ghost of the same body, and a flash
(a yellow sphere and a line from the ghost to the truth) marks each transmission.

The replay throttles itself: ``FPS`` frames a second, none while no browser is connected, none while a
user interacts (:meth:`SystemScene.hold`: the dashboard holds it for a few seconds after any input), none
while a tab's pointer is on the controls or plots (:meth:`SystemScene.pointer_hold`, told by the tab:
:mod:`calm_viz.app.pointer`), and none after ``REPLAY_PASSES`` passes through an episode (a new episode or the Replay box starts it again).
A new episode offered during a hold (:meth:`SystemScene.offer`) waits for the hold to end, so the plots
paint first. The cost being capped: without a GPU, any scene update keeps the browser's software WebGL
rendering for about a third of a second, so a replay at 3 frames a second or more costs a whole core in
the browser, whatever the canvas size (measured: 6 frames/s, 88-116% of a core in Chromium's GPU process;
1 update a second, 35%; held, 11%). Browsers stop painting hidden tabs on their own; the server cannot
see tab visibility.

* ``pendulum``: an inverted pendulum on a cart; the rod's angle is theta.
* ``tracking``: a robot beside its straight path; lateral offset = distance error, heading = angle error.
* ``boeing747``: an aircraft pitched by theta and lifted by the vertical speed w.
* ``vdp`` (and ``vdp-literal``): the phase point (x1, x2) in the plane, over the true orbit.

Display mapping (illustrative, not physical units): each coordinate is divided by the largest
|x_i| of the true episode and mapped to a readable range (``MAX_SWING``, ``MAX_HEADING`` ...), so a
replay always fills the view; the plots carry the real numbers.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import viser

TRUE_RGB = (200, 60, 50)
GHOST_RGB = (60, 120, 230)
GHOST_OPACITY = 0.35
FLASH_RGB = (255, 215, 0)
MAX_SWING = math.radians(60)
"""Pendulum: the largest |theta| of an episode is drawn as this angle from upright."""
MAX_HEADING = math.radians(45)
MAX_OFFSET = 1.5
"""Tracking: the largest |distance error| of an episode is drawn as this lateral offset."""
MAX_PITCH = math.radians(25)
MAX_LIFT = 1.0
PHASE_RADIUS = 2.0
"""Van der Pol: the largest |x_i| of an episode is drawn at this distance from the origin."""
FPS = 6.0
"""Replay rate: every frame is a scene update that each open tab must render (in software without a GPU)."""
REPLAY_PASSES = 2
"""The replay stops after this many passes through an episode (about three minutes at FPS)."""
FRAME_SLIDER_HZ = 2.0
"""The GUI's frame slider follows the replay at most this often (each update re-renders the panel)."""
POINTER_HOLD_S = 3.0
"""A tab's word that its pointer is on the controls or plots (:mod:`calm_viz.app.pointer`) holds the
replay this long; the tab renews it while the pointer stays there and ends it when it leaves."""


GROUND_SIZE, GROUND_CELL = 8.0, 0.5
GROUND_RGB = (190, 190, 190)


def ground_lines(size: float = GROUND_SIZE, cell: float = GROUND_CELL) -> np.ndarray:
    """(L, 2, 3) segments of a square grid on the ground (z slightly below 0), ``size`` wide, a line
    every ``cell``. Drawn as line segments, not viser's ``add_grid``: its grid is a shader on a plane
    with a shadow plane under it, and in software WebGL each frame of the scene blocked the page's main
    thread longer with it: 35.4 against 32.2 ms at the median on an idle machine, 70.2 against 53.1 ms
    with one core busy, as while the dashboard refines (``python benchmarks/scene_frame.py --runs 2``)."""
    half = size / 2
    ticks = np.arange(-half, half + cell / 2, cell)
    along_x = [[[-half, v, -0.01], [half, v, -0.01]] for v in ticks]
    along_y = [[[v, -half, -0.01], [v, half, -0.01]] for v in ticks]
    return np.asarray(along_x + along_y, dtype=np.float32)


def quat_axis_angle(axis, angle: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * a))


def _scale(values: np.ndarray) -> np.ndarray:
    m = np.max(np.abs(values), axis=0) if len(values) else np.ones(values.shape[-1])
    return np.where(np.isfinite(m) & (m > 1e-9), m, 1.0)


def poses(system: str, x: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body positions (T, 3) and orientations (T, 4) for states ``x`` (T, n) under a display scale."""
    u = np.clip(x / scale, -3.0, 3.0)
    T = len(x)
    pos = np.zeros((T, 3))
    wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    if system == "pendulum":
        wxyz = np.stack([quat_axis_angle((0, 1, 0), a) for a in u[:, 0] * MAX_SWING]) if T else wxyz
    elif system == "tracking":
        pos[:, 1] = u[:, 0] * MAX_OFFSET
        wxyz = np.stack([quat_axis_angle((0, 0, 1), a) for a in u[:, 1] * MAX_HEADING]) if T else wxyz
    elif system == "boeing747":
        pos[:, 2] = 1.5 - u[:, 1] * MAX_LIFT * 0.5
        wxyz = np.stack([quat_axis_angle((0, 1, 0), -a) for a in u[:, 3] * MAX_PITCH]) if T else wxyz
    else:  # vdp and user systems: a point in the plane of the first two coordinates (a line for 1-D)
        pos[:, 0] = u[:, 0] * PHASE_RADIUS
        if u.shape[1] > 1:
            pos[:, 1] = u[:, 1] * PHASE_RADIUS
        pos[:, 2] = 0.15
    return pos, wxyz


FILL_LIGHT = 2.5
"""Intensity of the hemisphere light that stands in for the environment map."""


class SystemScene:
    """Draw a system, load an episode, replay it at ``FPS`` frames per second."""

    def __init__(self, server: viser.ViserServer, *, autoplay: bool = True, on_frame=None):
        self.server = server
        self.system: str | None = None
        self.on_frame = on_frame
        """Called with the frame index after each frame (the GUI's frame slider)."""
        self._lock = threading.RLock()
        self._episode: dict | None = None
        self._poses = None
        self._frame = 0
        self._playing = autoplay
        self._held_until = 0.0
        self._pointer_until = 0.0
        """The hold of a pointer on the controls (:meth:`pointer_hold`), apart from the inputs' hold."""
        self._offered = None
        """(episode, callback) waiting for the hold to end."""
        self._left = 0
        """Frames the replay may still advance (REPLAY_PASSES passes of the episode)."""
        self.frames_played = 0
        """Frames the replay advanced (for tests: does it pause?)."""
        self._closed = threading.Event()
        self._roots: dict[str, object] = {}
        self._flash = None
        self._link = None
        self._orbit = None
        server.scene.set_up_direction("+z")
        server.scene.configure_default_lights(True, cast_shadow=False)  # shadow passes are costly without a GPU
        # no environment map: prefiltering viser's default HDRI takes seconds of software WebGL at every
        # page load on a machine without a GPU; a hemisphere light gives the fill it would have given
        server.scene.configure_environment_map(hdri=None)
        server.scene.add_light_hemisphere("/fill", sky_color=(255, 255, 255), ground_color=(110, 110, 120),
                                          intensity=FILL_LIGHT)
        server.scene.add_line_segments("/ground", ground_lines(), colors=GROUND_RGB, thickness=1.0,
                                       thickness_units="screen")
        self._thread = threading.Thread(target=self._play_loop, name="calm-viz-replay", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------ bodies
    def _body(self, role: str, system: str):
        color = TRUE_RGB if role == "true" else GHOST_RGB
        opacity = None if role == "true" else GHOST_OPACITY
        s = self.server.scene
        root = s.add_frame(f"/system/{role}", show_axes=False)
        kw = dict(color=color, opacity=opacity, cast_shadow=False)
        if system == "pendulum":
            s.add_cylinder(f"/system/{role}/rod", radius=0.04, height=2.0, position=(0, 0, 1.0), **kw)
            s.add_icosphere(f"/system/{role}/bob", radius=0.18, position=(0, 0, 2.0), **kw)
        elif system == "tracking":
            s.add_box(f"/system/{role}/body", dimensions=(0.8, 0.5, 0.3), position=(0, 0, 0.2), **kw)
            s.add_box(f"/system/{role}/nose", dimensions=(0.25, 0.2, 0.15), position=(0.5, 0, 0.25), **kw)
        elif system == "boeing747":
            s.add_box(f"/system/{role}/fuselage", dimensions=(3.0, 0.4, 0.4), **kw)
            s.add_box(f"/system/{role}/wing", dimensions=(0.8, 3.2, 0.06), position=(0.1, 0, 0), **kw)
            s.add_box(f"/system/{role}/stabiliser", dimensions=(0.4, 1.2, 0.05), position=(-1.3, 0, 0.1), **kw)
            s.add_box(f"/system/{role}/fin", dimensions=(0.45, 0.06, 0.6), position=(-1.3, 0, 0.4), **kw)
        else:
            s.add_icosphere(f"/system/{role}/point", radius=0.15, **kw)
        return root

    def _anchor(self) -> np.ndarray:
        """Where the flash sits in the body frame (the bob, the nose, the point)."""
        return {"pendulum": np.array([0, 0, 2.0]), "tracking": np.array([0.5, 0, 0.25]),
                "boeing747": np.array([1.5, 0, 0])}.get(self.system, np.zeros(3))

    def set_system(self, system: str) -> None:
        """Rebuild the geometry for ``system`` (a no-op if it is already shown)."""
        with self._lock:
            if system == self.system:
                return
            s = self.server.scene
            for name in ("/system", "/path", "/orbit", "/flash", "/link"):
                try:
                    s.remove_by_name(name)
                except Exception:  # noqa: BLE001 - nothing to remove yet
                    pass
            self.system = system
            self._episode, self._poses, self._orbit = None, None, None
            if system == "pendulum":
                s.add_box("/path", dimensions=(6.0, 0.05, 0.05), color=(120, 120, 120), position=(0, 0, -0.15))
                s.add_box("/path/cart", dimensions=(0.6, 0.4, 0.2), color=(90, 90, 90), position=(0, 0, 0.05))
            elif system == "tracking":
                s.add_box("/path", dimensions=(8.0, 0.06, 0.01), color=(60, 60, 60), position=(0, 0, 0.0))
            elif system.startswith("vdp"):
                s.add_box("/path", dimensions=(2 * PHASE_RADIUS + 0.5, 0.02, 0.02), color=(120, 120, 120))
                s.add_box("/path/x2", dimensions=(0.02, 2 * PHASE_RADIUS + 0.5, 0.02), color=(120, 120, 120))
            self._roots = {role: self._body(role, system) for role in ("true", "ghost")}
            self._flash = s.add_icosphere("/flash", radius=0.32, color=FLASH_RGB, opacity=0.6, visible=False)
            self._link = s.add_line_segments("/link", np.zeros((1, 2, 3), np.float32), colors=FLASH_RGB,
                                             thickness=0.03, visible=False)
            cam = {"pendulum": ((5.0, -5.0, 2.5), (0, 0, 1.0)), "tracking": ((3.0, -6.0, 4.0), (0, 0, 0)),
                   "boeing747": ((4.0, -6.0, 3.0), (0, 0, 1.5))}.get(system, ((0.0, -5.0, 6.0), (0, 0, 0)))
            self.server.initial_camera.position, self.server.initial_camera.look_at = cam

    # ----------------------------------------------------------------------------------- episode
    def set_episode(self, episode: dict) -> None:
        """``episode``: ``x`` (T, n), ``xhat`` (T, n), ``delta`` (T,), ``system``."""
        with self._lock:
            self.set_system(episode["system"])
            x = np.asarray(episode["x"], dtype=np.float64)
            xhat = np.asarray(episode["xhat"], dtype=np.float64)
            scale = _scale(x)
            if self.system.startswith("vdp"):
                scale = np.full_like(scale, scale.max())
            self._episode = episode
            self._poses = {"true": poses(self.system, x, scale), "ghost": poses(self.system, xhat, scale),
                           "delta": np.asarray(episode["delta"]) > 0.5}
            if self.system.startswith("vdp"):
                pts = self._poses["true"][0]
                segs = np.stack((pts[:-1], pts[1:]), axis=1).astype(np.float32)
                self._orbit = self.server.scene.add_line_segments("/orbit", segs, colors=(180, 180, 180),
                                                                  thickness=0.01)
            self._frame = min(self._frame, len(x) - 1)
            self._left = REPLAY_PASSES * len(x)
            self.show_frame(self._frame)

    def offer(self, episode: dict, on_shown=None) -> None:
        """Show ``episode`` now, or, while held, once the hold ends (a newer offer replaces it); then
        call ``on_shown()``."""
        with self._lock:
            self._offered = (episode, on_shown)
            if self.frames == 0 or not self.held:
                self._apply_offer()

    def _apply_offer(self) -> None:
        episode, on_shown = self._offered
        self._offered = None
        self.set_episode(episode)
        if on_shown is not None:
            on_shown()

    @property
    def held(self) -> bool:
        return time.monotonic() < max(self._held_until, self._pointer_until)

    def pointer_hold(self, on: bool) -> None:
        """A tab's pointer is on the controls or plots (``on``: hold for POINTER_HOLD_S from now) or has
        left them (the pointer's hold ends; an input's hold stays)."""
        self._pointer_until = time.monotonic() + POINTER_HOLD_S if on else 0.0

    @property
    def frames(self) -> int:
        return 0 if self._poses is None else len(self._poses["delta"])

    def show_frame(self, t: int) -> None:
        with self._lock:
            if self._poses is None:
                return
            t = int(np.clip(t, 0, self.frames - 1))
            self._frame = t
            bodies = {}
            for role in ("true", "ghost"):
                pos, wxyz = self._poses[role]
                root = self._roots[role]
                root.position, root.wxyz = pos[t], wxyz[t]
                bodies[role] = pos[t] + _rotate(wxyz[t], self._anchor())
            sent = bool(self._poses["delta"][t])
            if sent:
                self._flash.position = bodies["true"]
                self._link.points = np.stack((bodies["ghost"], bodies["true"]))[None].astype(np.float32)
            self._flash.visible = sent
            self._link.visible = sent

    # ------------------------------------------------------------------------------------ replay
    @property
    def frame(self) -> int:
        return self._frame

    def play(self, on: bool = True) -> None:
        self._playing = bool(on)
        if on:
            self._left = REPLAY_PASSES * self.frames

    def hold(self, seconds: float) -> None:
        """Pause the replay for ``seconds`` from now (a user is interacting)."""
        self._held_until = max(self._held_until, time.monotonic() + seconds)

    def _should_advance(self) -> bool:
        if not self._playing or self._poses is None or self.held or self._left <= 0:
            return False
        return bool(self.server.get_clients())

    def _play_loop(self) -> None:
        period = 1.0 / FPS
        every = max(1, round(FPS / FRAME_SLIDER_HZ))
        while not self._closed.wait(period):
            with self._lock:
                if self._offered is not None and not self.held:
                    self._apply_offer()
            if not self._should_advance():
                continue
            with self._lock:
                t = (self._frame + 1) % max(1, self.frames)
                self.show_frame(t)
                self.frames_played += 1
                self._left -= 1
            if self.on_frame is not None and self.frames_played % every == 0:
                try:
                    self.on_frame(t)
                except Exception:  # noqa: BLE001 - a GUI hiccup must not stop the replay
                    pass

    def close(self) -> None:
        self._closed.set()
        self._thread.join(2.0)


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R @ v
