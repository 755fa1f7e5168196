"""A top view of the path so far (SVG, bed frame x right / y up, millimetres).

:func:`minimap_svg` draws the array's outline, in simulation the known tube's centreline,
the capsule's trail since Start, where it started, where it is (and, in simulation, the
true position and the tube's end), with a 100 mm scale. Display only.
"""

from __future__ import annotations

import html

import numpy as np

WIDTH_PX, HEIGHT_PX = 320, 200
MARGIN_M = 0.04


def _polyline(xy: np.ndarray, to_px) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in (to_px(p) for p in xy))


def minimap_svg(sensor_positions, tube_xy=None, trail_xy=None, capsule_xy=None,
                truth_xy=None, end_reached: bool = False) -> str:
    """SVG text. Arrays are (N, 2) or (N, 3) m (z is ignored); None leaves a part out."""
    sp = np.asarray(sensor_positions, dtype=float)[:, :2]
    lo, hi = sp.min(axis=0) - MARGIN_M, sp.max(axis=0) + MARGIN_M
    scale = min((WIDTH_PX - 10) / (hi[0] - lo[0]), (HEIGHT_PX - 24) / (hi[1] - lo[1]))

    def to_px(p) -> tuple[float, float]:
        return 5 + (p[0] - lo[0]) * scale, 5 + (hi[1] - p[1]) * scale

    parts = []
    (x0, y1), (x1, y0) = to_px(sp.min(axis=0)), to_px(sp.max(axis=0))
    parts.append(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{x1 - x0:.1f}" height="{y1 - y0:.1f}"'
                 ' fill="#eef1f4" stroke="#9aa5b1" stroke-dasharray="3 2"/>')
    if tube_xy is not None and len(tube_xy) > 1:
        t = np.asarray(tube_xy, dtype=float)[:, :2]
        parts.append(f'<polyline points="{_polyline(t, to_px)}" fill="none" stroke="#e8a0a0"'
                     ' stroke-width="7" stroke-linecap="round" opacity="0.6"/>')
        ex, ey = to_px(t[-1])
        colour = "#c0392b" if end_reached else "#7f8c8d"
        parts.append(f'<text x="{ex:.1f}" y="{ey - 6:.1f}" font-size="10" fill="{colour}" '
                     f'text-anchor="middle">{"END REACHED" if end_reached else "end"}</text>')
    # the trail: one array, or a list of pieces (console.scene.Trail.pieces: no line is
    # drawn across a gap — a glitch or lost frames — that would spike off the path)
    pieces = [] if trail_xy is None else (
        [np.asarray(q, dtype=float) for q in trail_xy] if isinstance(trail_xy, list)
        else [np.asarray(trail_xy, dtype=float)])
    pieces = [q[:, :2] for q in pieces if len(q)]
    for q in pieces:
        if len(q) > 1:
            parts.append(f'<polyline points="{_polyline(q, to_px)}" fill="none" '
                         'stroke="#34495e" stroke-width="2"/>')
    if pieces and sum(len(q) for q in pieces) > 1:
        sx, sy = to_px(pieces[0][0])
        parts.append(f'<circle cx="{sx:.1f}" cy="{sy:.1f}" r="3" fill="none" stroke="#34495e"/>')
    if truth_xy is not None:
        tx, ty = to_px(np.asarray(truth_xy, dtype=float))
        parts.append(f'<circle cx="{tx:.1f}" cy="{ty:.1f}" r="4" fill="none" '
                     'stroke="#aa5adc" stroke-width="2"/>')
    if capsule_xy is not None:
        cx, cy = to_px(np.asarray(capsule_xy, dtype=float))
        parts.append(f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="4" fill="#1d7a46"/>')
    bar = 0.1 * scale
    by = HEIGHT_PX - 10
    parts.append(f'<line x1="8" y1="{by}" x2="{8 + bar:.1f}" y2="{by}" stroke="#222" '
                 'stroke-width="2"/>')
    parts.append(f'<text x="{12 + bar:.1f}" y="{by + 4}" font-size="10">100 mm · x →, y ↑'
                 "</text>")
    body = "".join(parts)
    # (the panel's tab says "Top view"; the drawing scales to the panel's width)
    legend = "Trail since Start (dark), start ○, capsule ● (estimate), truth ○ (sim, violet)"
    return ('<div style="font-size:12px;margin-bottom:2px;">'
            f'{html.escape(legend)}'
            f'</div><svg id="rrma-minimap" width="100%" style="max-width:{WIDTH_PX}px" '
            f'viewBox="0 0 {WIDTH_PX} {HEIGHT_PX}">{body}</svg>')
