"""Sensor-array layout (bed frame, m)."""

from __future__ import annotations

import numpy as np

#: The paper's array: 8 × 10 grid, 6 cm pitch, in the plane z = 0 (Sec. IV-A).
PAPER_ROWS = 8  # along y
PAPER_COLS = 10  # along x (the bed's long axis)
PAPER_PITCH_M = 0.06


def grid_positions(
    rows: int = PAPER_ROWS, cols: int = PAPER_COLS, pitch: float = PAPER_PITCH_M
) -> np.ndarray:
    """(rows·cols, 3) sensor positions centred on the origin in z = 0 (m).

    Order: row-major, index = row·cols + col, x = (col − (cols−1)/2)·pitch,
    y = (row − (rows−1)/2)·pitch.
    """
    if rows < 1 or cols < 1:
        raise ValueError(f"rows and cols must be >= 1, got {rows}, {cols}")
    if not pitch > 0:
        raise ValueError(f"pitch must be > 0 m, got {pitch}")
    ix = (np.arange(cols) - (cols - 1) / 2.0) * pitch
    iy = (np.arange(rows) - (rows - 1) / 2.0) * pitch
    xx, yy = np.meshgrid(ix, iy)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(rows * cols)])


#: Where the arm's base stands in the bed frame (m): the one home of this figure. The
#: simulated arm, the configuration's default ``[arm.base_in_bed] position_m`` and the
#: console's scene all take it from here. *estimate*: a UR5 on a pedestal beside the bed,
#: 0.45 m from the array centre (range 0.3–0.7 m to reach the whole array).
ARM_BASE_IN_BED_M: tuple[float, float, float] = (0.0, 0.45, 0.0)
