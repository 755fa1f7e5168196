"""The pages' cameras: the presets (:data:`console.panels.CAMERA_PRESETS`), "Focus
capsule", and following the capsule (each page that asked for it: its look-at and
position move with the capsule, the operator's zoom and orbit are kept)."""

from __future__ import annotations

import numpy as np
import viser

from console.clients import ClientRegistry
from console.panels import CAMERA_PRESETS, FOCUS_DISTANCE_M
from console.scene import SceneView

FOLLOW_MIN_M = 1e-3  # m: the capsule moved less than this: the camera (and wheel) stay


class CameraDirector:
    """Moves the cameras of the pages in ``clients`` about the capsule drawn in ``scene``."""

    def __init__(self, scene: SceneView, clients: ClientRegistry):
        self.scene, self.clients = scene, clients

    def look_point(self) -> np.ndarray:
        """What the camera presets look at (m): the capsule, else the array's centre at
        the tube's height."""
        p = self.scene.capsule_position
        if p is not None:
            return np.asarray(p, dtype=float)
        return np.array([*self.scene.sensor_positions.mean(axis=0)[:2], 0.06])

    def preset(self, client: viser.ClientHandle, name: str) -> None:
        """A camera preset or "Focus capsule" (same view direction, from FOCUS_DISTANCE_M)
        for one page; an unknown name does nothing."""
        target = self.look_point()
        cam = client.camera
        if name == "Focus capsule":
            try:
                d = np.asarray(cam.position) - np.asarray(cam.look_at)
            except AssertionError:  # camera not reported yet
                d = np.array(CAMERA_PRESETS["Operator"])
            offset = d / max(float(np.linalg.norm(d)), 1e-9) * FOCUS_DISTANCE_M
        elif name in CAMERA_PRESETS:
            offset = np.array(CAMERA_PRESETS[name])
        else:
            return
        with client.atomic():
            # position first: viser's client keeps the camera's offset to its old target
            # when the position comes second (the look-at would be lost)
            cam.position = target + offset
            cam.look_at = target
        ui = self.clients.get(client.client_id)
        if ui is not None:
            ui.followed = target

    def follow(self) -> None:
        """One display step: move each following camera by the capsule's displacement."""
        p = self.scene.capsule_position
        if p is None:
            return
        p = np.asarray(p, dtype=float)
        for ui in self.clients.all().values():
            if not ui.view.follow:
                ui.followed = None
                continue
            cam = ui.client.camera
            try:
                if ui.followed is None:  # just switched on: centre on the capsule
                    delta = p - np.asarray(cam.look_at)
                else:
                    delta = p - ui.followed
                if np.linalg.norm(delta) < FOLLOW_MIN_M:
                    continue
                look_at, position = np.asarray(cam.look_at), np.asarray(cam.position)
                with ui.client.atomic():  # (position first: see preset)
                    cam.position = position + delta
                    cam.look_at = look_at + delta
                ui.followed = p
            except (AssertionError, ValueError):  # camera not reported yet
                continue
