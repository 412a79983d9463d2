"""The CALM dashboard: a viser server to explore the estimation/communication trade-off live.

Browse to the printed URL, move lambda, flip the mixture weights, and watch the scheduling
landscape, the trajectories, the Pareto fronts and the results table follow, while a pair trains in
the background.

* Controls (shared by every browser tab): scenario and system, lambda (slider, and a text box that
  takes any value such as ``1e-3``), one weight per mixture mode (kept normalised) and a Flip (reverses them) for two or more
  modes, the seed (text, 0 .. 2**32 - 1), auto-train; Load pretrained, Train (warm-started from the
  current pair), Stop; a progress line, a status line; this session's runs (select, save, download).
* Views, in a docked panel with tabs: Trajectories, Landscape, Pareto (discounted error against
  transmissions with the iso-cost line, or J_500 at lambda), Results (the table), Training; and the
  system itself in the 3-D scene, replaying the current episode. Figures and table export as HTML/CSV.
* Every control takes the dashboard's one lock, updates the controls, re-sends their values to every
  tab (so each tab ends showing the server's state) and posts a request to the job thread
  (:mod:`calm_viz.app.worker`); the latest request wins. The session (:mod:`calm_viz.app.session`)
  reports back through the ``show_*`` methods, which draw with :mod:`calm_viz.figures`. No science here.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import viser
from viser._messages import GuiUpdateMessage

from .. import figures
from ..caches import trim_heap
from ..presets import DEFAULT_SCENARIO
from ..scenarios import scenario_names
from .assets import serve_plotly
from .keys import keep_keys_in_controls
from .pointer import hold_replay_on_panels
from .evaluation import Evaluation, Progress, Status
from .runs import safe_file_name
from .scene import SystemScene
from .session import Session, set_torch_threads
from .training import CONDITIONED_BUDGET
from .settings import (LAMBDA_RANGE, SLICE_LIKELY, Settings, base_scenario, compatible_systems, lambda_range,
                       rebalance, slice_options, slice_through, weight_sliders)
from .views import (VIEW_COST, VIEW_ERROR, format_progress, format_runs, format_status, landscape_figure, listed_runs,
                    pareto_figure, parse_lambda, parse_seed, save_command, trajectory_figure, training_baselines,
                    weights_label)
from .worker import Episode, Evaluate, Jump, Landscape, Load, Request, Select, Train, Worker

BUDGETS = ("tiny", "fast", "paper", CONDITIONED_BUDGET)
"""The Train budgets: a dedicated pair (calm_viz.config.BUDGETS), or a conditioned pair for the box around
the settings (calm_viz.app.training)."""
WEIGHT_STEP = 0.01
"""Step of the weight sliders (the session prefetches one step either side)."""
PLOT_ASPECT = 1.0
"""Height/width of the plots in the docked panel."""
TRAINING_PLOT_HZ = 1.0
"""The Training plot redraws at most this often (the progress line at the worker's rate)."""
PANEL_WIDTH = 640
CONTROL_WIDTH = 330
MESSAGES_KEPT = 1000
"""Messages kept in :attr:`Dashboard.messages` (the newest)."""
MESSAGE_TTL_S = 10.0
"""A message fades this long after it was shown (unless a newer one replaced it). It fades rather than
clears: an emptied line would move every control below it, the Runs folder's buttons among them, under
a pointer about to click (75 px in a real browser)."""
FADED = '<div style="opacity: 0.45">\n\n{}\n\n</div>'
"""How a message looks once it is old: the same text, so the same height, dimmed."""
INTERACTION_PAUSE_S = 6.0
"""The replay pauses this long after any control input, and a new episode reaches the 3-D scene only
then: while a user explores, the browser's (software) WebGL does not compete with the redraws."""
SCENE_LEGEND = ("**3-D scene**: solid = true state · translucent ghost = estimate · "
                "yellow flash = a transmission")
HIDE_NUMBER_BOXES = "div:has(> [id='{uuid}']) input:not([type=hidden]) {{ display: none !important; }}"
"""CSS that hides a slider's number box: lambda's (the client mangles typed scientific notation in it; the
``lambda =`` text box below the slider shows and takes the number instead)."""


class Dashboard:
    """The GUI of one viser server; ``session_kw`` go to :class:`~calm_viz.app.session.Session`."""

    def __init__(self, server: viser.ViserServer, scenario_name: str = DEFAULT_SCENARIO, *,
                 autoplay: bool = True, auto_train: bool = True, session_kw: dict | None = None):
        if scenario_name not in scenario_names():
            raise ValueError(f"unknown scenario {scenario_name!r}; valid: {', '.join(scenario_names())}")
        self.server = server
        self._lock = threading.RLock()
        """The session's one lock: every control update runs under it."""
        self._syncing = False
        self._last_training_plot = 0.0
        self._message_serial = 0
        self._closed = False
        self._seed = 0
        """The last valid seed typed (the box may hold text on its way to one)."""
        self.last_save_command: str | None = None
        """The command the last Save message printed (it evaluates the saved run as trained)."""
        self.messages: deque[tuple[str, str]] = deque(maxlen=MESSAGES_KEPT)
        """(level, text) of the latest messages shown, newest last."""
        self.last_evaluation: Evaluation | None = None
        self._sent: dict[int, str] = {}
        self._drawn: dict[int, object] = {}
        self._scene_key = None
        self.session = Session(self, **{"prefetch_step": WEIGHT_STEP, "refine": True, **(session_kw or {})})
        self.worker = Worker(self.session.handle, on_error=self.session.on_error, on_idle=trim_heap)
        self.plotly_over_http = serve_plotly(server)  # before the first plot: plotly.js once, cacheable
        keep_keys_in_controls(server)  # arrow keys on a slider step it, and do not turn the 3-D camera
        self._build_gui(scenario_name, autoplay, auto_train)
        self.scene = SystemScene(server, autoplay=autoplay, on_frame=self._on_scene_frame)
        self.scene.set_system(base_scenario(scenario_name, None).system_name)
        # the replay holds while a tab's pointer is on the controls or plots (software WebGL's frames
        # would slow every control used then)
        hold_replay_on_panels(server, lambda on: self.scene.pointer_hold(on))
        self.post(Evaluate)
        _harden(server, self)  # calm_viz.app.guard: Origin/Host check, every client value validated

    # ------------------------------------------------------------------------------------ layout
    def _build_gui(self, scenario_name: str, autoplay: bool, auto_train: bool) -> None:
        gui = self.server.gui
        gui.configure_theme(show_share_button=False, brand_color=(214, 96, 77))
        preset = base_scenario(scenario_name, None)
        with gui.add_folder("Scenario"):
            self._build_scenario(preset, scenario_name, auto_train)
        with gui.add_folder("Pair"):
            self._build_pair()
        with gui.add_folder("Views"):
            self._build_views(preset, autoplay)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(CONTROL_WIDTH)
        self._build_panel()
        self._connect()

    def _build_scenario(self, preset, scenario_name: str, auto_train: bool) -> None:
        gui = self.server.gui
        lam_max, lam_step = lambda_range(preset.lam)
        weights = preset.noise.weights.tolist()
        self.gui_scenario = gui.add_dropdown("Scenario", scenario_names(), initial_value=scenario_name)
        systems = compatible_systems(scenario_name)
        self.gui_system = gui.add_dropdown("System", systems, initial_value=systems[0])
        self.gui_lambda = gui.add_slider("lambda", 0.0, lam_max, lam_step, preset.lam,
                                         hint="price of one transmission (or type a value in its range in the box below)")
        self.gui_lambda_text = gui.add_text("lambda =", f"{preset.lam:g}",
                                            hint="a number in the slider's range, e.g. 0.001 or 1e-3; Enter to apply")
        self.gui_weights = [gui.add_slider(f"weight {k + 1}", 0.0, 1.0, WEIGHT_STEP,
                                           weights[k] if k < len(weights) else 0.0,
                                           visible=k < len(weights)) for k in range(weight_sliders())]
        self.gui_flip = gui.add_button("Flip weights", visible=len(weights) >= 2,
                                       hint="reverse the mixture weights: (w1, ..., wn) becomes (wn, ..., w1)")
        self.gui_seed = gui.add_text("Seed", "0", hint="an integer 0 .. 4294967295 (2**32 - 1)")
        self.gui_auto = gui.add_checkbox("Auto-train nearest", auto_train,
                                         hint="off the pretrained grid: warm-start a short run from the nearest "
                                              "pair and use it if it does better on validation")
        # lambda's number is the "lambda =" box below it; each weight slider keeps its own number box
        self.gui_css = gui.add_html(f"<style>{HIDE_NUMBER_BOXES.format(uuid=self.gui_lambda._impl.uuid)}</style>")

    def _build_pair(self) -> None:
        gui = self.server.gui
        self.gui_status = gui.add_markdown("starting ...")
        self.gui_load = gui.add_button("Load pretrained")
        self.gui_budget = gui.add_dropdown("Budget", BUDGETS, initial_value="fast")
        self.gui_train = gui.add_button("Train", hint="train on these settings, warm-started from the current pair")
        self.gui_stop = gui.add_button("Stop", disabled=True, color="red")
        self.gui_progress = gui.add_progress_bar(0.0)
        self.gui_eta = gui.add_markdown("no training yet")
        self.gui_message = gui.add_markdown("")
        with gui.add_folder("Runs of this session", expand_by_default=False):
            self.gui_runs = gui.add_markdown(format_runs([]))
            self.gui_run = gui.add_dropdown("Run", ("-",), initial_value="-")
            self.gui_use_run = gui.add_button("Use run", disabled=True)
            self.gui_save_run = gui.add_button("Save run", disabled=True,
                                               hint="write a checkpoint to the runs directory and download it")

    def _build_views(self, preset, autoplay: bool) -> None:
        gui = self.server.gui
        self.gui_episode = gui.add_button("New episode", hint="show the next seeded episode")
        labels = list(preset.system.state_labels)
        many = len(labels) > 2
        self.gui_dim_x = gui.add_dropdown("Landscape x", labels, initial_value=labels[0], visible=many)
        self.gui_dim_y = gui.add_dropdown("Landscape y", labels, initial_value=labels[min(1, len(labels) - 1)],
                                          visible=many)
        options = slice_options(preset.noise.n_modes)
        self.gui_slice = gui.add_dropdown("Slice", options, initial_value=SLICE_LIKELY, visible=many,
                                          hint="the other coordinates of the 4-D landscape slice (by default "
                                               "through the likely mode's mean visited error: it follows a Flip)")
        self.gui_pareto = gui.add_dropdown("Pareto view", (VIEW_ERROR, VIEW_COST), initial_value=VIEW_ERROR)
        self.gui_play = gui.add_checkbox("Replay", autoplay)
        self.gui_frame = gui.add_slider("Frame", 0, 499, 1, 0)
        gui.add_markdown(SCENE_LEGEND)
        self.gui_offset = gui.add_checkbox("Offset + threshold baseline", False,
                                           hint="add the fitted offset + threshold baseline to the full stage "
                                                "(its fit takes about 10 s per new setting)")
        self.gui_export_html = gui.add_button("Download figures (HTML)")
        self.gui_export_csv = gui.add_button("Download table (CSV)")

    def _build_panel(self) -> None:
        gui = self.server.gui
        self.panel = gui.add_panel()
        blank = figures.message_figure("computing ...")
        with self.panel.add_tab("Trajectories"):
            self.plot_trajectories = gui.add_plotly(blank, aspect=PLOT_ASPECT * 1.15)
        with self.panel.add_tab("Landscape"):
            self.plot_landscape = gui.add_plotly(blank, aspect=PLOT_ASPECT)
        with self.panel.add_tab("Pareto"):
            self.plot_pareto = gui.add_plotly(blank, aspect=PLOT_ASPECT)
        with self.panel.add_tab("Results"):
            self.gui_table = gui.add_markdown("computing ...")
        with self.panel.add_tab("Training"):
            self.plot_training = gui.add_plotly(figures.training_figure([]), aspect=PLOT_ASPECT)
        self.panel.dock_right()
        self.panel.set_width(PANEL_WIDTH)

    def _connect(self) -> None:
        self.gui_scenario.on_update(lambda _: self._control(self._on_scenario))
        for handle in (self.gui_system, self.gui_auto, self.gui_offset):
            handle.on_update(lambda _: self._control(lambda: Evaluate))
        self.gui_lambda.on_update(lambda _: self._control(self._on_lambda_slider))
        self.gui_lambda_text.on_update(lambda _: self._control(self._on_lambda_text))
        for k, handle in enumerate(self.gui_weights):
            handle.on_update(lambda _, k=k: self._control(lambda: self._on_weight(k)))
        self.gui_flip.on_click(lambda _: self._control(self._on_flip))
        self.gui_seed.on_update(lambda _: self._control(self._on_seed))
        self.gui_load.on_click(lambda _: self._control(lambda: Load))
        self.gui_train.on_click(lambda _: self._control(lambda: Train))
        self.gui_stop.on_click(lambda _: self.worker.stop())
        self.gui_use_run.on_click(lambda _: self._control(self._on_use_run))
        self.gui_save_run.on_click(lambda event: self.save_run(getattr(event, "client", None)))
        self.gui_episode.on_click(lambda _: self._control(lambda: Episode))
        for handle in (self.gui_dim_x, self.gui_dim_y, self.gui_slice):
            handle.on_update(lambda _: self._control(lambda: Landscape))
        self.gui_pareto.on_update(lambda _: self._redraw_pareto())
        self.gui_play.on_update(lambda _: self.scene.play(self.gui_play.value))
        self.gui_frame.on_update(lambda _: self._on_frame())
        self.gui_export_html.on_click(lambda event: self.export("html", getattr(event, "client", None)))
        self.gui_export_csv.on_click(lambda event: self.export("csv", getattr(event, "client", None)))

    # -------------------------------------------------------------------------------- controls
    def settings(self) -> Settings:
        """What the controls say now (the seed: the last valid one typed)."""
        name = self.gui_scenario.value
        k = base_scenario(name, None).noise.n_modes
        labels = list(self.gui_dim_x.options)
        dims = (labels.index(self.gui_dim_x.value), labels.index(self.gui_dim_y.value))
        through = slice_through(self.gui_slice.value, list(self.gui_slice.options))
        return Settings(name, self.gui_system.value, float(self.gui_lambda.value),
                        tuple(float(h.value) for h in self.gui_weights[:k]), self._seed,
                        self.gui_budget.value, dims, through, bool(self.gui_auto.value), bool(self.gui_offset.value),
                        float(self.gui_lambda.step))

    def _control(self, fn) -> None:
        """Run a control's update ``fn`` under the one lock; it returns the request type to post (or
        None); then every tab is sent the controls' values, so each ends showing the server's state."""
        if self._syncing:
            return
        self.scene.hold(INTERACTION_PAUSE_S)
        with self._lock:
            request = fn()
            if request is not None:
                self.post(request)
            self._resend()

    def _resend(self) -> None:
        """Queue the current value of every scenario slider for every tab (merged with pending updates).
        The text boxes are not resent: viser sends typed text to the other tabs itself, and an echo to
        the tab being typed in would overwrite what was typed since (every keystroke arrives: the echo
        of "5" would turn "500" into "0")."""
        handles = [self.gui_lambda, *self.gui_weights]
        for h in handles:
            h._impl.gui_api._websock_interface.queue_message(GuiUpdateMessage(h._impl.uuid, {"value": h.value}))

    def post(self, request: type[Request], **fields) -> None:
        """Post a request built from the controls (a no-op while the controls are being synced)."""
        if self._syncing:
            return
        with self._lock:
            try:
                settings = self.settings()
            except (ValueError, TypeError) as exc:
                self.show_message(f"{exc}; not applied", "warning")
                return
            self.worker.post(request(settings, **fields))

    def _sync(self, fn) -> None:
        """Run ``fn`` (which assigns control values) without posting requests."""
        with self._lock:
            was, self._syncing = self._syncing, True
            try:
                fn()
            finally:
                self._syncing = was

    def _on_scenario(self) -> type[Request]:
        name = self.gui_scenario.value
        preset = base_scenario(name, None)

        def apply():
            systems = compatible_systems(name)
            self.gui_system.options = systems
            self.gui_system.value = systems[0]
            lam_max, lam_step = lambda_range(preset.lam)
            self.gui_lambda.max, self.gui_lambda.step = lam_max, lam_step
            self._write_lambda(preset.lam)
            self._write_weights(preset.noise.weights.tolist())
            labels = list(preset.system.state_labels)
            self.gui_dim_x.options, self.gui_dim_y.options = labels, labels
            self.gui_dim_x.value, self.gui_dim_y.value = labels[0], labels[min(1, len(labels) - 1)]
            options = slice_options(preset.noise.n_modes)
            self.gui_slice.options = options
            self.gui_slice.value = SLICE_LIKELY
            self.gui_dim_x.visible = self.gui_dim_y.visible = self.gui_slice.visible = len(labels) > 2
        self._sync(apply)
        return Jump

    def _write_lambda(self, lam: float, text: bool = True) -> None:
        """Show ``lam`` (within the slider's range: the scenario's, which input never changes)."""
        self.gui_lambda.value = float(lam)
        if text:
            self.gui_lambda_text.value = f"{lam:g}" if float(f"{lam:g}") == lam else repr(float(lam))

    def _on_lambda_slider(self) -> type[Request]:
        lam = float(self.gui_lambda.value)
        self._sync(lambda: setattr(self.gui_lambda_text, "value", f"{lam:g}"))
        return Evaluate

    def _on_lambda_text(self) -> type[Request] | None:
        """Apply a typed lambda within the slider's range; text that is not (yet) such a number is left as
        typed, with a message saying which lambda is kept (each keystroke arrives: ``1e`` on the way to
        ``1e-3``). The slider's range is the scenario's and stays."""
        try:
            lam = parse_lambda(self.gui_lambda_text.value, self.gui_lambda.max)
        except ValueError as exc:
            self.show_message(f"{exc}; kept lambda {self.gui_lambda.value:g}", "warning")
            return None
        if lam == self.gui_lambda.value:
            return None
        self._sync(lambda: self._write_lambda(lam, text=False))
        return Jump

    def _on_seed(self) -> type[Request] | None:
        """Apply a typed seed (kept as typed when invalid, with a message naming the seed kept)."""
        try:
            seed = parse_seed(self.gui_seed.value)
        except ValueError as exc:
            self.show_message(f"{exc}; kept seed {self._seed}", "warning")
            return None
        if seed == self._seed:
            return None
        self._seed = seed
        return Evaluate

    def _write_weights(self, weights: list[float]) -> None:
        for k, handle in enumerate(self.gui_weights):
            handle.visible = k < len(weights)
            if k < len(weights):
                handle.value = float(weights[k])
        self.gui_flip.visible = len(weights) >= 2

    def _on_weight(self, k: int) -> type[Request] | None:
        n = base_scenario(self.gui_scenario.value, None).noise.n_modes
        if k >= n:
            return None
        value = self.gui_weights[k].value
        current = [float(h.value) for h in self.gui_weights[:n]]
        previous = list(self.session.settings.weights) if self.session.settings is not None else None
        new = rebalance(current, k, value) if isinstance(value, (int, float)) and math.isfinite(value) else None
        if new is None:
            self.show_message("the weights cannot all be zero: at least one mode needs weight > 0; "
                              "kept the last good weights", "warning")
            if previous is not None and len(previous) == n:
                self._sync(lambda: self._write_weights(previous))
            return None
        self._sync(lambda: self._write_weights(new))
        return Evaluate

    def _on_flip(self) -> type[Request] | None:
        n = base_scenario(self.gui_scenario.value, None).noise.n_modes
        if n < 2:
            self.show_message("Flip reverses the weights of a mixture of two or more modes", "warning")
            return None
        w = [float(h.value) for h in self.gui_weights[:n]]
        self._sync(lambda: self._write_weights(w[::-1]))
        return Jump

    def _on_use_run(self) -> type[Request] | None:
        value = str(self.gui_run.value)
        if not value.startswith("#"):
            return None
        self.post(Select, run_id=int(value[1:].split()[0]))
        return None

    def save_run(self, client=None):
        """Save the run chosen in the Runs dropdown (a checkpoint in the runs directory) and, for a
        browser's click, send it to that browser as a download. Returns the path (None on failure)."""
        value = str(self.gui_run.value)
        if not value.startswith("#"):
            self.show_message("no run to save yet", "warning")
            return None
        try:
            path = self.session.runs.save(int(value[1:].split()[0]))
        except (KeyError, ValueError, OSError) as exc:
            self.show_message(f"the run could not be saved: {exc}", "error")
            return None
        if client is not None and hasattr(client, "send_file_download"):
            client.send_file_download(path.name, path.read_bytes(), save_immediately=True)
        run = self.session.runs.get(int(value[1:].split()[0]))
        self.last_save_command = save_command(path, run.scenario.system.spec)
        self.show_message(f"saved {value.split(' · ')[0]} to {path}; evaluate it with: `{self.last_save_command}`",
                          "info")
        self.show_runs(self.session.runs.all())
        return path

    def _on_frame(self) -> None:
        if self._syncing:
            return
        self.gui_play.value = False
        self.scene.play(False)
        self.scene.show_frame(int(self.gui_frame.value))

    def _on_scene_frame(self, t: int) -> None:
        self._sync(lambda: setattr(self.gui_frame, "value", int(t)))

    # ------------------------------------------------------------------------ the worker reports
    def _redraw_pareto(self) -> None:
        if self.last_evaluation is not None:
            self._draw(self.plot_pareto, pareto_figure(self.last_evaluation, self.gui_pareto.value))

    def show_evaluation(self, ev: Evaluation) -> None:
        """Quick stage: every view; full stage: the Pareto plot, the table and the status."""
        table = figures.results_markdown(ev.table, title=f"Results at lambda {ev.scenario.lam:g}, {ev.stage} stage: "
                                         f"{ev.status.episodes} common episodes, seed {ev.settings.seed} "
                                         "(paired 95% t intervals against the first row)")
        with self.server.atomic():
            if ev.stage == "quick":
                what = self.session.pair_label()
                self._draw_once(self.plot_landscape, (ev.landscape.get("serial"), what, weights_label(ev.scenario)),
                                lambda: landscape_figure(ev, what))
                self._draw_once(self.plot_trajectories, (ev.episode["key"], ev.episode["seed"]),
                                lambda: trajectory_figure(ev.episode))
                if ev.status.state != "training":
                    title, history = self.session.shown_training()
                    self._draw_once(self.plot_training, (id(self.session.current.pair), len(history), title),
                                    lambda: figures.training_figure(history, title=title, baselines=training_baselines(ev))
                                    if history else figures.message_figure("no training curve to show", title=title))
            self._draw(self.plot_pareto, pareto_figure(ev, self.gui_pareto.value))
            self.gui_table.content = table
            self._write_status(ev.status)
        if ev.stage == "quick":
            self._show_scene(ev.episode)
        self.last_evaluation = ev

    def _draw(self, handle, fig) -> None:
        """Send ``fig`` unless the browser already has exactly this figure (serialised once: viser's
        ``figure`` setter would serialise it again)."""
        if self._sent.get(id(handle)) != (json := fig.to_json()):
            handle._figure, handle._plotly_json_str = fig, json
            self._sent[id(handle)] = json

    def _draw_once(self, handle, key, build) -> None:
        """Build and draw a figure only when ``key`` (what it is drawn from) changed."""
        if self._drawn.get(id(handle)) != key:
            self._drawn[id(handle)] = key
            self._draw(handle, build())

    def _show_scene(self, episode: dict) -> None:
        """Offer ``episode`` to the 3-D scene: shown once the replay's hold after the last input ends
        (the plots paint first; a newer episode meanwhile replaces it)."""
        key = episode.get("key")
        if key is not None and key == self._scene_key:
            return
        self._scene_key = key

        def shown():
            if not self._closed:
                self._sync(lambda: setattr(self.gui_frame, "max", max(1, len(episode["delta"]) - 1)))
        self.scene.offer(episode, shown)

    def show_episode(self, episode: dict) -> None:
        self._drawn.pop(id(self.plot_trajectories), None)
        self._draw(self.plot_trajectories, trajectory_figure(episode))
        self._show_scene(episode)

    def show_landscape(self, ev: Evaluation) -> None:
        dims = ", ".join(ev.scenario.system.state_labels[d] for d in ev.landscape["dims"])
        self._drawn.pop(id(self.plot_landscape), None)
        self._draw(self.plot_landscape, landscape_figure(ev, f"{self.session.pair_label()} slice ({dims})"))

    def show_progress(self, progress: Progress, history: list[dict]) -> None:
        now = time.monotonic()
        ended = progress.state != "running"
        redraw = ended or (not progress.auto and (progress.phase == "start"
                                                  or now - self._last_training_plot >= 1.0 / TRAINING_PLOT_HZ))
        with self.server.atomic():
            self.gui_progress.value = max(0.0, min(100.0, 100.0 * progress.fraction))
            self.gui_progress.animated = not ended
            self.gui_eta.content = format_progress(progress)
            if redraw:
                self._last_training_plot = now
                self._drawn.pop(id(self.plot_training), None)  # the next evaluation draws the pair on display
                self._draw(self.plot_training, figures.training_figure(history, baselines=training_baselines(self.last_evaluation)))

    def show_status(self, status: Status) -> None:
        self._write_status(status)

    def show_runs(self, runs: list) -> None:
        current = self.session.current.name
        labels = [r.label for r in listed_runs(runs, current)[0]] or ["-"]
        with self.server.atomic():
            self.gui_runs.content = format_runs(runs, current)
            self.gui_run.options = labels
            if self.gui_run.value not in labels:
                self.gui_run.value = labels[0]
            self.gui_use_run.disabled = self.gui_save_run.disabled = not runs

    def _write_status(self, status: Status) -> None:
        training = status.state == "training"
        self.gui_train.disabled = training
        self.gui_load.disabled = training
        self.gui_episode.disabled = training
        self.gui_stop.disabled = not training
        self.gui_status.content = format_status(status)

    @property
    def message_count(self) -> int:
        """How many messages have been shown (:attr:`messages` keeps the newest MESSAGES_KEPT)."""
        return self._message_serial

    def messages_since(self, count: int) -> list[tuple[str, str]]:
        """The messages shown after the first ``count`` (those still kept)."""
        new = self._message_serial - count
        return list(self.messages)[-new:] if new > 0 else []

    def show_message(self, text: str, level: str = "info") -> None:
        """Show ``text`` in the message line; it fades after MESSAGE_TTL_S unless replaced."""
        self.messages.append((level, text))
        mark = {"warning": "⚠️ ", "error": "⛔ "}.get(level, "")
        self._message_serial += 1
        serial = self._message_serial
        content = f"{mark}{text}  \n<small>{time.strftime('%H:%M:%S')}</small>"
        self.gui_message.content = content

        def fade():
            if self._message_serial == serial and not self._closed:
                self.gui_message.content = FADED.format(content)
        timer = threading.Timer(MESSAGE_TTL_S, fade)
        timer.daemon = True
        timer.start()

    def revert_settings(self, settings: Settings) -> None:
        def apply():
            if self.gui_scenario.value != settings.scenario_name:
                return  # a new scenario was chosen meanwhile; its own request follows
            self.gui_system.value = settings.system or self.gui_system.value
            self._write_lambda(settings.lam)
            self._write_weights(list(settings.weights))
            self.gui_seed.value = str(settings.seed)
            self._seed = settings.seed
        with self._lock:
            self._sync(apply)
            self._resend()

    def export(self, what: str, client=None) -> tuple[str, bytes] | None:
        """The figures as one standalone HTML page, or the table as CSV: (file name, bytes), also sent
        to ``client`` as a download."""
        ev = self.last_evaluation
        if ev is None:
            return None
        stem = safe_file_name(f"calm-viz-{ev.scenario.system_name}-lam{ev.scenario.lam:g}-seed{ev.settings.seed}")
        if what == "csv":
            name, data = f"{stem}.csv", figures.results_csv(ev.table).encode()
        else:
            figs = {"Landscape": self.plot_landscape.figure, "Pareto": self.plot_pareto.figure,
                    "Trajectories": self.plot_trajectories.figure,
                    "Training": self.plot_training.figure}
            name = f"{stem}.html"
            data = figures.standalone_html(figs, title=stem, table_md=figures.results_markdown(ev.table)).encode()
        if client is not None and hasattr(client, "send_file_download"):
            client.send_file_download(name, data, save_immediately=True)
        return name, data

    def close(self) -> None:
        self._closed = True
        self.worker.close()
        self.scene.close()


def _harden(server, dashboard):
    """Guard ``server`` for ``dashboard`` (see :mod:`calm_viz.app.guard`)."""
    from .guard import harden
    return harden(server, dashboard)


def serve(host: str = "127.0.0.1", port: int = 8080, scenario: str = DEFAULT_SCENARIO, *,
          block: bool = True, allow_remote: bool = False, allow_origins=(), **kw) -> tuple[viser.ViserServer, Dashboard]:
    """Start the server and the dashboard; with ``block``, run until Ctrl-C.

    ``host`` is resolved first (:func:`calm_viz.app.hosts.check_bind_host`): a name that does not
    resolve, an address of another machine, or one other machines can reach without
    ``allow_remote`` raises ValueError before anything binds. ``allow_origins`` (``http://host:port``)
    are web origins allowed besides the dashboard's own.
    """
    import contextlib
    import io

    from .guard import protect
    from .hosts import check_bind_host, display_url, normalize_origin

    host = check_bind_host(host, allow_remote=allow_remote).host
    allow_origins = [normalize_origin(o) for o in allow_origins]
    set_torch_threads(1)
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner prints http://::1:PORT for IPv6; ours is below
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
        import signal

        def on_term(signum, frame):
            raise KeyboardInterrupt  # SIGTERM stops the dashboard as Ctrl-C does: the worker first

        previous = signal.signal(signal.SIGTERM, on_term) if threading.current_thread() is threading.main_thread() else None
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            dash.close()
            server.stop()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    return server, dash
