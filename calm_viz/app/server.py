"""The CALM dashboard: a viser server to explore the estimation/communication trade-off live.

Browse to the printed URL, move lambda, flip the mixture weights, and watch the scheduling
landscape, the trajectories and the Pareto fronts follow, while a pair trains in the background.

* Controls (shared by every browser tab): scenario and system, lambda (slider with a number box),
  one weight per mixture mode (kept normalised) and a Flip for two modes, the seed; Load
  pretrained, Train (warm-started from the current pair), Stop; a progress bar with ETA and a status
  line (J_500, transmissions, where the pair came from).
* Views, in a docked panel with tabs: Trajectories, Landscape, Pareto, Training (plotly), and the
  system itself in the 3-D scene, replaying the current episode.
* Every control only posts a request to the one background worker (:mod:`calm_viz.app.worker`);
  the latest request wins. The worker reports back through this class's ``show_*`` methods, which
  draw with :mod:`calm_viz.figures` and :mod:`calm_viz.app.scene`. No science happens here.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import viser

from .. import figures
from ..scenarios import PRESET_NAMES, get_scenario
from ..systems import SYSTEMS
from .scene import SystemScene
from .worker import (SOURCE_PRETRAINED, Evaluation, Request, Session, Settings, Worker,
                     set_torch_threads)

DEFAULT_SCENARIO = "pendulum-2mode"
MAX_MODES = 4
"""Weight sliders created (the presets have at most four modes); unused ones are hidden."""
LAMBDA_RANGE = 10.0
"""The lambda slider spans 0 .. LAMBDA_RANGE x the preset's lambda (the number box goes beyond)."""
BUDGETS = ("tiny", "fast", "paper")
PLOT_ASPECT = 1.0
"""Height/width of the plots in the docked panel."""
TRAINING_PLOT_HZ = 1.0
"""The Training plot redraws at most this often (the progress bar and ETA at the worker's rate):
six SVG subplots cost a browser tens of milliseconds each time, in every open tab."""
PANEL_WIDTH = 640
CONTROL_WIDTH = 330


def lambda_range(preset_lam: float) -> tuple[float, float]:
    """(max, step) of the lambda slider for a preset: a nice max, 1000 steps."""
    top = LAMBDA_RANGE * max(preset_lam, 1.0)
    mag = 10 ** math.floor(math.log10(top))
    top = math.ceil(top / mag) * mag
    return float(top), float(top / 1000)


def rebalance(weights: list[float], k: int, value: float) -> list[float] | None:
    """Weights with mode ``k`` set to ``value`` and the others rescaled to sum to 1 - value.

    Others at zero share 1 - value equally. None if that would leave every weight at zero.
    """
    value = min(max(float(value), 0.0), 1.0)
    others = [w for i, w in enumerate(weights) if i != k]
    rest = sum(others)
    if value == 0.0 and rest == 0.0:
        return None
    if rest > 0:
        scaled = [w * (1.0 - value) / rest for w in others]
    else:
        scaled = [(1.0 - value) / len(others)] * len(others) if others else []
    out = scaled[:k] + [value] + scaled[k:]
    return out


def compatible_systems(scenario_name: str) -> list[str]:
    """The preset's system and its variants (``vdp`` and the paper's literal ``vdp-literal``)."""
    own = get_scenario(scenario_name).system_name
    return [own] + [name for name in SYSTEMS if name != own and name.startswith(own + "-")]


class Dashboard:
    """The GUI of one viser server; ``session_kw`` go to :class:`~calm_viz.app.worker.Session`."""

    def __init__(self, server: viser.ViserServer, scenario_name: str = DEFAULT_SCENARIO, *,
                 autoplay: bool = True, session_kw: dict | None = None):
        if scenario_name not in PRESET_NAMES:
            raise ValueError(f"unknown scenario {scenario_name!r}; valid: {', '.join(PRESET_NAMES)}")
        self.server = server
        self._lock = threading.RLock()
        self._syncing = False
        self._last_training_plot = 0.0
        self.messages: list[tuple[str, str]] = []
        """(level, text) of every message shown, newest last."""
        self.last_evaluation: Evaluation | None = None
        self._sent: dict[int, str] = {}
        self._scene_key = None
        self.session = Session(self, **(session_kw or {}))
        self.worker = Worker(self.session.handle, on_error=self.session.on_error)
        self._build_gui(scenario_name, autoplay)
        self.scene = SystemScene(server, autoplay=autoplay, on_frame=self._on_scene_frame)
        self.scene.set_system(get_scenario(scenario_name).system_name)
        self.post("evaluate")
        _harden(server, self)  # calm_viz.app.guard: Origin/Host check, every client value validated

    # ------------------------------------------------------------------------------------ layout
    def _build_gui(self, scenario_name: str, autoplay: bool) -> None:
        gui = self.server.gui
        gui.configure_theme(show_share_button=False, brand_color=(214, 96, 77))
        preset = get_scenario(scenario_name)
        lam_max, lam_step = lambda_range(preset.lam)
        weights = preset.noise.weights.tolist()
        with gui.add_folder("Scenario"):
            self.gui_scenario = gui.add_dropdown("Scenario", PRESET_NAMES, initial_value=scenario_name)
            systems = compatible_systems(scenario_name)
            self.gui_system = gui.add_dropdown("System", systems, initial_value=systems[0])
            self.gui_lambda = gui.add_slider("lambda", 0.0, lam_max, lam_step, preset.lam,
                                             hint="price of one transmission; the box accepts any value >= 0")
            self.gui_weights = [gui.add_slider(f"weight {k + 1}", 0.0, 1.0, 0.01,
                                               weights[k] if k < len(weights) else 0.0,
                                               visible=k < len(weights)) for k in range(MAX_MODES)]
            self.gui_flip = gui.add_button("Flip weights", visible=len(weights) == 2,
                                           hint="swap the two mixture weights")
            self.gui_seed = gui.add_number("Seed", 0, min=0, step=1)
        with gui.add_folder("Pair"):
            self.gui_status = gui.add_markdown("starting ...")
            self.gui_load = gui.add_button("Load pretrained")
            self.gui_budget = gui.add_dropdown("Budget", BUDGETS, initial_value="fast")
            self.gui_train = gui.add_button("Train", hint="train on these settings, warm-started from the current pair")
            self.gui_stop = gui.add_button("Stop", disabled=True, color="red")
            self.gui_progress = gui.add_progress_bar(0.0)
            self.gui_eta = gui.add_markdown("no training yet")
            self.gui_message = gui.add_markdown("")
        with gui.add_folder("Views"):
            self.gui_episode = gui.add_button("New episode", hint="show the next seeded episode")
            labels = list(preset.system.state_labels)
            self.gui_dim_x = gui.add_dropdown("Landscape x", labels, initial_value=labels[0], visible=len(labels) > 2)
            self.gui_dim_y = gui.add_dropdown("Landscape y", labels, initial_value=labels[1], visible=len(labels) > 2)
            self.gui_play = gui.add_checkbox("Replay", autoplay)
            self.gui_frame = gui.add_slider("Frame", 0, 499, 1, 0)

        gui.main_panel.dock_left()
        gui.main_panel.set_width(CONTROL_WIDTH)
        self.panel = gui.add_panel()
        blank = figures.message_figure("computing ...")
        with self.panel.add_tab("Trajectories"):
            self.plot_trajectories = gui.add_plotly(blank, aspect=PLOT_ASPECT * 1.15)
        with self.panel.add_tab("Landscape"):
            self.plot_landscape = gui.add_plotly(blank, aspect=PLOT_ASPECT)
        with self.panel.add_tab("Pareto"):
            self.plot_pareto = gui.add_plotly(blank, aspect=PLOT_ASPECT)
        with self.panel.add_tab("Training"):
            self.plot_training = gui.add_plotly(figures.training_figure([]), aspect=PLOT_ASPECT)
        self.panel.dock_right()
        self.panel.set_width(PANEL_WIDTH)

        self.gui_scenario.on_update(lambda _: self._on_scenario())
        self.gui_system.on_update(lambda _: self.post("evaluate"))
        self.gui_lambda.on_update(lambda _: self.post("evaluate"))
        for k, handle in enumerate(self.gui_weights):
            handle.on_update(lambda _, k=k: self._on_weight(k))
        self.gui_flip.on_click(lambda _: self._on_flip())
        self.gui_seed.on_update(lambda _: self.post("evaluate"))
        self.gui_load.on_click(lambda _: self.post("load"))
        self.gui_train.on_click(lambda _: self.post("train"))
        self.gui_stop.on_click(lambda _: self.worker.stop())
        self.gui_episode.on_click(lambda _: self.post("episode"))
        self.gui_dim_x.on_update(lambda _: self.post("landscape"))
        self.gui_dim_y.on_update(lambda _: self.post("landscape"))
        self.gui_play.on_update(lambda _: self.scene.play(self.gui_play.value))
        self.gui_frame.on_update(lambda _: self._on_frame())

    # -------------------------------------------------------------------------------- controls
    def settings(self) -> Settings:
        """What the controls say now."""
        name = self.gui_scenario.value
        k = get_scenario(name).noise.n_modes
        labels = list(self.gui_dim_x.options)
        dims = (labels.index(self.gui_dim_x.value), labels.index(self.gui_dim_y.value))
        seed = self.gui_seed.value
        seed = int(seed) if isinstance(seed, (int, float)) and math.isfinite(seed) and seed == int(seed) else seed
        return Settings(name, self.gui_system.value, float(self.gui_lambda.value),
                        tuple(float(h.value) for h in self.gui_weights[:k]), seed,
                        self.gui_budget.value, dims)

    def post(self, kind: str) -> None:
        """Post a request built from the controls (a no-op while the controls are being synced)."""
        if self._syncing:
            return
        with self._lock:
            try:
                settings = self.settings()
            except (ValueError, TypeError) as exc:
                self.show_message(f"invalid control value: {exc}", "warning")
                return
        self.worker.post(Request(kind, settings))

    def _sync(self, fn) -> None:
        """Run ``fn`` (which assigns control values) without posting requests."""
        with self._lock:
            was, self._syncing = self._syncing, True
            try:
                fn()
            finally:
                self._syncing = was

    def _on_scenario(self) -> None:
        if self._syncing:
            return
        name = self.gui_scenario.value
        preset = get_scenario(name)

        def apply():
            systems = compatible_systems(name)
            self.gui_system.options = systems
            self.gui_system.value = systems[0]
            lam_max, lam_step = lambda_range(preset.lam)
            self.gui_lambda.max, self.gui_lambda.step = lam_max, lam_step
            self.gui_lambda.value = preset.lam
            self._write_weights(preset.noise.weights.tolist())
            labels = list(preset.system.state_labels)
            self.gui_dim_x.options, self.gui_dim_y.options = labels, labels
            self.gui_dim_x.value, self.gui_dim_y.value = labels[0], labels[1]
            self.gui_dim_x.visible = self.gui_dim_y.visible = len(labels) > 2
        self._sync(apply)
        self.post("evaluate")

    def _write_weights(self, weights: list[float]) -> None:
        for k, handle in enumerate(self.gui_weights):
            handle.visible = k < len(weights)
            if k < len(weights):
                handle.value = float(weights[k])
        self.gui_flip.visible = len(weights) == 2

    def _on_weight(self, k: int) -> None:
        if self._syncing:
            return
        with self._lock:
            n = get_scenario(self.gui_scenario.value).noise.n_modes
            if k >= n:
                return
            value = self.gui_weights[k].value
            current = [float(h.value) for h in self.gui_weights[:n]]
            previous = list(self.session.settings.weights) if self.session.settings is not None else None
            new = rebalance(current, k, value) if isinstance(value, (int, float)) and math.isfinite(value) else None
            if new is None:
                self.show_message("the weights cannot all be zero: at least one mode needs weight > 0; "
                                  "kept the last good weights", "warning")
                if previous is not None and len(previous) == n:
                    self._sync(lambda: self._write_weights(previous))
                return
            self._sync(lambda: self._write_weights(new))
        self.post("evaluate")

    def _on_flip(self) -> None:
        with self._lock:
            n = get_scenario(self.gui_scenario.value).noise.n_modes
            if n != 2:
                self.show_message("Flip swaps the weights of a two-mode mixture", "warning")
                return
            w = [float(h.value) for h in self.gui_weights[:2]]
            self._sync(lambda: self._write_weights(w[::-1]))
        self.post("evaluate")

    def _on_frame(self) -> None:
        if self._syncing:
            return
        self.gui_play.value = False
        self.scene.play(False)
        self.scene.show_frame(int(self.gui_frame.value))

    def _on_scene_frame(self, t: int) -> None:
        self._sync(lambda: setattr(self.gui_frame, "value", int(t)))

    # ------------------------------------------------------------------------ the worker reports
    def show_evaluation(self, ev: Evaluation) -> None:
        """Quick stage: every view; full stage: the Pareto plot and the status (the rest is unchanged)."""
        scenario = ev.scenario
        fig_pareto = figures.pareto_figure(
            ev.curves, ev.points,
            title=f"Pareto at lambda = {scenario.lam:g}, weights {weights_label(scenario)} ({ev.stage}: pair on "
                  f"{ev.status['episodes']} episodes, fronts on {ev.status.get('front_episodes', '?')})")
        if ev.stage == "full":
            with self.server.atomic():
                self._draw(self.plot_pareto, fig_pareto)
                self._write_status(ev.status)
            self.last_evaluation = ev
            return
        labels = scenario.system.state_labels
        source = ev.status["name"] if ev.status["source"] == SOURCE_PRETRAINED else ev.status["source"]
        pair_label = f"CALM ({source})" if ev.status["source"] != "none" else "best threshold + linear"
        land_title = landscape_title(pair_label, scenario, ev.visited)
        fig_land = figures.landscape_figure(ev.landscape, ev.visited, labels=labels,
                                            mode_weights=scenario.noise.weights.tolist(), title=land_title)
        fig_traj = self._trajectory_figure(ev.episode)
        with self.server.atomic():
            self._draw(self.plot_landscape, fig_land)
            self._draw(self.plot_pareto, fig_pareto)
            self._draw(self.plot_trajectories, fig_traj)
            self._write_status(ev.status)
        self._show_scene(ev.episode)
        self.last_evaluation = ev

    def _draw(self, handle, fig) -> None:
        """Send ``fig`` unless the browser already has exactly this figure (a hidden tab would
        redraw it for nothing)."""
        if self._sent.get(id(handle)) != (json := fig.to_json()):
            handle.figure = fig
            self._sent[id(handle)] = json

    def _show_scene(self, episode: dict) -> None:
        if episode.get("key") is not None and episode.get("key") == self._scene_key:
            return
        self._scene_key = episode.get("key")
        self.scene.set_episode(episode)
        self._sync(lambda: setattr(self.gui_frame, "max", max(1, len(episode["delta"]) - 1)))

    def _trajectory_figure(self, ep: dict):
        # nothing here depends on lambda, so a lambda move does not resend (and redraw) this figure
        title = (f"Trajectory: episode {ep['index']} of seed {ep['seed']}, {int(np.sum(ep['delta']))} transmissions "
                 f"in {len(ep['delta'])} steps")
        return figures.trajectory_figure(ep["x"], ep["xhat"], ep["delta"], labels=ep["labels"], title=title)

    def show_episode(self, episode: dict) -> None:
        self._draw(self.plot_trajectories, self._trajectory_figure(episode))
        self._show_scene(episode)

    def show_landscape(self, ev: Evaluation) -> None:
        scenario = ev.scenario
        dims = ", ".join(scenario.system.state_labels[d] for d in ev.landscape["dims"])
        fig = figures.landscape_figure(
            ev.landscape, ev.visited, labels=scenario.system.state_labels,
            mode_weights=scenario.noise.weights.tolist(),
            title=landscape_title(f"slice ({dims})", scenario, ev.visited))
        self._draw(self.plot_landscape, fig)

    def show_progress(self, progress: dict, history: list[dict]) -> None:
        frac = float(progress.get("fraction") or 0.0)
        eta = progress.get("eta_s")
        J = progress.get("J")
        phase = progress.get("phase", "")
        text = (f"**{phase}** (outer {progress.get('outer', 0)}), {progress.get('done_iterations', 0)}/"
                f"{progress.get('total_iterations', 0)} iterations, "
                f"ETA {'-' if eta is None else f'{eta:.0f} s'}, "
                f"validation J {'-' if J is None else f'{J:.0f}'}, "
                f"{progress.get('steps_per_s', 0.0):.0f} steps/s")
        now = time.monotonic()
        redraw = phase in ("start", "done") or now - self._last_training_plot >= 1.0 / TRAINING_PLOT_HZ
        with self.server.atomic():
            self.gui_progress.value = max(0.0, min(100.0, 100.0 * frac))
            self.gui_progress.animated = phase != "done"
            self.gui_eta.content = text
            if redraw:
                self._last_training_plot = now
                self.plot_training.figure = figures.training_figure(history)

    def show_status(self, status: dict) -> None:
        self._write_status(status)

    def _write_status(self, status: dict) -> None:
        training = status["state"] == "training"
        self.gui_train.disabled = training
        self.gui_load.disabled = training
        self.gui_episode.disabled = training
        self.gui_stop.disabled = not training
        self.gui_status.content = format_status(status)

    def show_message(self, text: str, level: str = "info") -> None:
        self.messages.append((level, text))
        mark = {"warning": "⚠️ ", "error": "⛔ "}.get(level, "")
        self.gui_message.content = f"{mark}{text}  \n<small>{time.strftime('%H:%M:%S')}</small>"

    def revert_settings(self, settings: Settings) -> None:
        def apply():
            if self.gui_scenario.value != settings.scenario_name:
                return  # a new scenario was chosen meanwhile; its own request follows
            self.gui_system.value = settings.system or self.gui_system.value
            self.gui_lambda.value = settings.lam
            self._write_weights(list(settings.weights))
            self.gui_seed.value = settings.seed
        self._sync(apply)

    def close(self) -> None:
        self.worker.close()
        self.scene.close()


def weights_label(scenario) -> str:
    return "(" + ", ".join(f"{w:.2f}" for w in scenario.noise.weights.tolist()) + ")"


def landscape_title(what: str, scenario, visited: dict) -> str:
    """``Landscape: CALM (x) · transmits on 33% of mode-1 errors (w 0.30), 6% of mode-2 (w 0.70)``."""
    share = figures.transmit_share_by_mode(visited)
    w = scenario.noise.weights.tolist()
    parts = [f"{100 * share[k]:.0f}% of mode {k + 1} (w {w[k]:.2f})" for k in sorted(share) if k < len(w)]
    return f"Landscape: {what} · transmits on " + ", ".join(parts)


def format_status(status: dict) -> str:
    """The status line (markdown) from a session status dict."""
    lines = []
    if status["J"] is not None and not math.isfinite(status["J"]):
        lines.append("⚠️ **J_500** is not finite: the estimate ran away in some episodes")
    elif status["J"] is not None:
        ci = f" ± {status['J_ci95']:.0f}" if status.get("J_ci95") is not None and math.isfinite(status["J_ci95"]) else ""
        lines.append(f"**J_500** {status['J']:.1f}{ci} · **transmissions** {status['transmissions']:.1f}/500 "
                     f"(rate {status['transmission_rate']:.3f}) · {status['episodes']} episodes")
    src = status["source"]
    if src == "none":
        lines.append("**pair**: none — showing the best threshold + linear baseline; "
                     "**not trained for these settings** (press Train)")
    else:
        who = f"pretrained `{status['name']}`" if src == SOURCE_PRETRAINED else "trained now"
        if status["trained_for_settings"]:
            lines.append(f"**pair**: {who}, trained for these settings")
        else:
            lines.append(f"**pair**: {who}, **not trained for these settings** "
                         f"(trained for {status['trained_for']}; press Train)")
    lines.append(f"settings: {status['scenario']}")
    if status.get("diverged"):
        lines.append(f"⚠️ {status['diverged']} episodes diverged (states clamped)")
    if status["state"] == "training":
        lines.append("_training ..._")
    elif status["state"] == "evaluating":
        lines.append("_refining ..._")
    return "  \n".join(lines)


def _harden(server, dashboard):
    """Guard ``server`` for ``dashboard`` (see :mod:`calm_viz.app.guard`)."""
    from .guard import harden
    return harden(server, dashboard)


def serve(host: str = "127.0.0.1", port: int = 8080, scenario: str = DEFAULT_SCENARIO, *,
          block: bool = True, allow_remote: bool = False, allow_origins=(), **kw) -> tuple[viser.ViserServer, Dashboard]:
    """Start the server and the dashboard; with ``block``, run until Ctrl-C.

    ``host`` is resolved first (:func:`calm_viz.app.guard.check_bind_host`): a name that does not
    resolve, an address of another machine, or one other machines can reach without
    ``allow_remote`` raises ValueError before anything binds. ``allow_origins`` (``http://host:port``)
    are web origins allowed besides the dashboard's own.
    """
    from .guard import check_bind_host, display_url, normalize_origin, protect

    check_bind_host(host, allow_remote=allow_remote)
    allow_origins = [normalize_origin(o) for o in allow_origins]
    set_torch_threads(1)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    protect(server, allow_origins=allow_origins)  # before the dashboard: guarded from the start
    try:
        dash = Dashboard(server, scenario, **kw)
    except BaseException:
        server.stop()
        raise
    url = display_url(host, server.get_port())
    print(f"calm-viz dashboard: {url}", flush=True)
    if block:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            dash.close()
            server.stop()
    return server, dash
