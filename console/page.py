"""The console's shared page (one for every client): theme and layout, the state
banner, the alarm lines, the twist gauge, Status, the plots and the minimap (docked
left), the 3-D scene and the initial camera. Per-page controls are built on connect
(console.app.Console.connect)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from console.access import guard_gui_updates
from console.indicators import StateBanner
from console.panels import AlertBanner, PlotsPanel, StatusPanel, TwistPanel
from console.scene import SceneView, field_legend_html
from console.scene_aids import scene_legend_html

RIGHT_PANEL_PX = 380  # controls and Status (right)
LEFT_PANEL_PX = 340  # plots and the top view (left)
#: a page whose 3-D view would be narrower than this (px) starts with the left column
#: (plots, top view) folded to its rail — at 1024×768 the two docked columns left the
#: scene a 300 px strip; the operator unfolds it with its ">>" (fold_left_column_if_narrow)
MIN_SCENE_PX = 560
TOP_VIEW_WAITING = "Top view: drawn at the first estimate of the capsule."


@dataclass
class Page:
    """The shared page's parts (module doc)."""

    state_banner: StateBanner
    alerts: AlertBanner
    twist_panel: TwistPanel
    status: StatusPanel
    plots_panel: viser.PanelHandle
    plots: PlotsPanel
    minimap: viser.GuiHtmlHandle
    scene: SceneView
    legend_html: str
    tube: np.ndarray | None  # the tube's centreline (M, 3) m, None on hardware
    tube_length_m: float | None


def build_page(server: viser.ViserServer, sensor_positions, tube, arm_base, *,
               read_only: bool, on_acknowledge_twist: Callable[[int | None], None]) -> Page:
    """Lay the shared page out on ``server`` (``sensor_positions`` (N, 3) m; ``tube``
    (centreline (M, 3) m, radius (M,) m) or None; ``arm_base`` (3,) m or None: core.layout's)."""
    server.gui.configure_theme(
        control_width="large", show_logo=False, show_share_button=False,
        brand_color=(41, 128, 185),
    )
    # layout: controls + status docked right, live plots docked left
    server.gui.main_panel.dock_right()
    server.gui.main_panel.set_width(RIGHT_PANEL_PX)
    guard_gui_updates(server.gui)
    state_banner = StateBanner(server.gui, order=0)
    # below the Control folder (order 10): a line appearing must not move the buttons
    alerts = AlertBanner(server.gui, order=12)
    twist_panel = TwistPanel(server.gui, on_acknowledge_twist, order=15)
    status = StatusPanel(server.gui, order=20)
    plots_panel = server.gui.add_panel()
    plots_title = ("Top view · recorded (60 s)" if read_only
                   else "Top view · plots (last 60 s)")
    with plots_panel.add_tab(plots_title, viser.Icon.CHART_LINE):
        # the top view first: below the three plots it was cut off at 1400×900 (a split
        # panel of its own took half the column and cut the plots instead)
        minimap = server.gui.add_html(TOP_VIEW_WAITING)
        plots = PlotsPanel(server.gui, folder=False)
    centreline = None if tube is None else np.asarray(tube[0], dtype=float)
    length = None if centreline is None else float(
        np.sum(np.linalg.norm(np.diff(centreline, axis=0), axis=1)))
    plots_panel.dock_left()
    plots_panel.set_width(LEFT_PANEL_PX)
    scene_kw = {} if arm_base is None else {"arm_base": arm_base}
    scene = SceneView(server.scene, sensor_positions, tube=tube, **scene_kw)
    sp = np.asarray(sensor_positions, dtype=float)
    cx, cy = float(sp[:, 0].mean()), float(sp[:, 1].mean())
    server.initial_camera.fov = math.radians(45.0)
    # the operator's view of the array, close enough to see the capsule and the tube
    server.initial_camera.position = (cx + 0.25, cy - 0.75, 0.58)
    server.initial_camera.look_at = (cx, cy + 0.02, 0.06)
    return Page(state_banner=state_banner, alerts=alerts, twist_panel=twist_panel,
                status=status, plots_panel=plots_panel, plots=plots,
                minimap=minimap,
                scene=scene, legend_html=field_legend_html() + scene_legend_html(),
                tube=centreline, tube_length_m=length)


def fold_left_column_if_narrow(client: viser.ClientHandle, page: Page,
                               min_scene_px: int = MIN_SCENE_PX) -> None:
    """On ``client``'s page, fold the left column (plots and top view) to its rail once,
    the first time the page reports a 3-D view narrower than ``min_scene_px`` (its
    camera messages carry the canvas size). Once only: an operator who unfolds it keeps
    it. For that page only — the others keep their layout.

    viser 1.1 has no per-client placement call for a server-scoped panel; the collapse
    message is sent on the client's own GUI channel with the client scope's run id and
    counter, which the page takes as a fresh, deliberate command (viser's
    GuiSetPanelPositionMessage doc). Pinned with viser (pyproject), checked by
    tests/test_console_browser.py at 1024×768."""
    from viser._messages import GuiSetPanelCollapsedMessage

    done = False

    def on_camera(camera: viser.CameraHandle) -> None:
        nonlocal done
        width = int(camera.image_width)
        if done or width <= 0 or width >= min_scene_px:
            return
        done = True
        gui = client.gui
        gui._websock_interface.queue_message(GuiSetPanelCollapsedMessage(
            page.plots_panel._impl.uuid, True, counter=gui._next_layout_counter(),
            run_id=gui._layout_run_id))

    client.camera.on_update(on_camera)
