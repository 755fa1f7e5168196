"""What the controller derives from the estimates: heading, filtered position, progress,
speed and net roll (SI; see the package doc for the definitions)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.controller.config import ControllerConfig
from core.geometry import rotate_towards, unit
from core.types import CapsuleEstimate


class PathMemory:
    """The explored path: the tracked position every ``path_step`` m of new ground, in the
    order explored, the newest ``path_memory`` m kept. A capsule that slides back moves
    inside it and adds nothing until it passes the frontier again; :meth:`direction` is
    the path's forward direction where the capsule is (the chord over the last
    ``heading_path_window`` m of path up to the nearest point)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self._pts = np.zeros((max(8, int(math.ceil(config.path_memory / config.path_step)) + 2),
                              3))
        self._n = 0
        self._lp: np.ndarray | None = None  # the track low-passed by ``path_tau``
        self._dir_cache: tuple | None = None  # ((n, j, x_j), direction) of the last query

    def reset(self) -> None:
        self._n = 0
        self._lp = None
        self._dir_cache = None

    @property
    def points(self) -> np.ndarray:
        """(k, 3) m, the explored path, oldest first."""
        return self._pts[: self._n].copy()

    def add(self, p: np.ndarray, speed: float = 0.0) -> None:
        """The track's position ``p`` (3,) m, low-passed by ``path_tau`` — at most
        ``heading_tau_length`` / ``speed`` (m/s) (the capsule's wobble in a loose lumen and
        the fits' noise are not the path; a fast capsule's low-pass would lag it by
        speed × path_tau on its bends): a new point if it is ``path_step`` beyond every
        point kept and nearest to the frontier (the newest three)."""
        cfg = self.config
        if self._lp is None:
            self._lp = np.array(p, dtype=float)
        else:
            tau = _tau_at_speed(cfg.path_tau, speed, cfg.heading_tau_length)
            self._lp += min(1.0, cfg.period / tau) * (p - self._lp)
        p = self._lp
        n = self._n
        if n == 0:
            self._pts[0] = p
            self._n = 1
            return
        if self._near_newest(p):  # (most ticks: no new ground, no search)
            return
        d2 = np.einsum("ij,ij->i", self._pts[:n] - p, self._pts[:n] - p)
        j = int(np.argmin(d2))
        if d2[j] < cfg.path_step * cfg.path_step or j < n - 3:
            return
        if n == len(self._pts):  # drop the oldest beyond the memory
            self._pts[:-1] = self._pts[1:].copy()
            n -= 1
        self._pts[n] = p
        self._n = n + 1

    def direction(self, p: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
        """(unit forward direction, chord length m) of the explored path at the point
        nearest ``p`` (default: the low-passed track, where the capsule is): the chord to
        it from the newest earlier point at least ``heading_path_window`` m away (or the
        farthest earlier one); None if that chord is shorter than ``heading_path_min``."""
        cfg, n = self.config, self._n
        if n < 2:
            return None
        if p is None:
            if self._lp is None:
                return None
            p = self._lp
        pts = self._pts[:n]
        if self._near_newest(p):  # at the frontier (most ticks): the newest point
            j = n - 1
        else:
            j = int(np.argmin(np.einsum("ij,ij->i", pts - p, pts - p)))
        if j == 0:
            return None
        key = (n, j, float(pts[j, 0]))
        if self._dir_cache is not None and self._dir_cache[0] == key:
            return self._dir_cache[1]
        c = pts[j] - pts[:j]  # chords from every earlier point
        d2 = np.einsum("ij,ij->i", c, c)
        far = np.nonzero(d2 >= cfg.heading_path_window**2)[0]
        k = int(far[-1]) if len(far) else int(np.argmax(d2))
        length = math.sqrt(float(d2[k]))
        out = None
        if length >= cfg.heading_path_min:
            out = (_end_tangent(pts[k:j + 1], c[k] / length), length)
        self._dir_cache = (key, out)
        return out

    def _near_newest(self, p: np.ndarray) -> bool:
        """Whether ``p`` lies within ``path_step`` of the newest point (plain floats)."""
        q = self._pts[self._n - 1]
        dx, dy, dz = float(p[0] - q[0]), float(p[1] - q[1]), float(p[2] - q[2])
        return dx * dx + dy * dy + dz * dz < self.config.path_step**2


def _tau_at_speed(tau: float, speed: float, length: float) -> float:
    """A low-pass time constant ``tau`` (s), at most ``length`` (m) of travel at ``speed``
    (m/s)."""
    return length / speed if speed * tau > length else tau


def _end_tangent(pts: np.ndarray, chord: np.ndarray) -> np.ndarray:
    """The path's unit direction at the last of ``pts`` (k, 3) m: its azimuth the
    derivative at the end of a parabola in arc length fitted to the points' horizontal
    positions (least squares), not their chord's — the chord of L on a bend of radius R
    lags the tangent there by L/2R (12° for 25 mm on 60 mm) — its elevation the chord's
    (the parabola's end slope is 3–4× noisier, and the heading's elevation is fused with
    it: ``heading_path_slope_std``). ``chord`` (unit) for fewer than 4 points, a chord
    within 1° of vertical, or when the fit turns more than the chord's own lag could (a
    kink of noise, > 45° from it)."""
    h = math.hypot(float(chord[0]), float(chord[1]))
    if len(pts) < 4 or h < math.sin(math.radians(1.0)):
        return chord
    d = np.diff(pts, axis=0)
    sl = np.concatenate([[0.0], np.cumsum(np.sqrt(np.einsum("ij,ij->i", d, d)))])
    sl = sl - sl[-1]  # 0 at the end
    x = np.column_stack([np.ones_like(sl), sl, sl * sl])
    t = np.linalg.lstsq(x, pts[:, :2], rcond=None)[0][1]  # d(x, y)/ds at s = 0
    n = math.hypot(float(t[0]), float(t[1]))
    if not n > 0:
        return chord
    tx, ty = float(t[0]) / n, float(t[1]) / n
    if (tx * float(chord[0]) + ty * float(chord[1])) / h < math.cos(math.radians(45.0)):
        return chord
    return np.array([tx * h, ty * h, float(chord[2])])


def _elevation(v: np.ndarray) -> float:
    return math.asin(max(-1.0, min(1.0, float(v[2]) / math.sqrt(float(v @ v)))))


class Heading:
    """ω̂_dc: the estimated axis, low-pass filtered and rate-limited, its sign the
    explored path's (before there is one, the heading's at Start, which begins as the
    operator's ``initial_heading``): it never flips. The localizer gives the unsigned
    axis from the moment's sweep plane and its sign from real progress only
    (``core.localization.axis``; it is seeded with the same heading at Start); only
    estimates it reports as observed (``axis_source`` ``normal`` or ``trajectory``) with
    a 1-σ below ``heading_max_axis_std`` are used.

    Against the explored path (:class:`PathMemory`, issue 24):

    * **elevation** — the axis's elevation is fused with the path's slope (inverse
      variances: the axis's 1-σ at least ``heading_axis_elevation_floor``, the path's
      √2 σ_position / chord ⊕ ``heading_path_slope_std``; before ``heading_path_min`` of
      path, the initial heading's elevation with ``heading_initial_elevation_std``): a
      sweep plane tilted by a few degrees cannot pitch the heading and halve the magnet's
      forward offset d·sin α;
    * **azimuth** — likewise fused with the path's (the axis's 1-σ at least
      ``heading_axis_azimuth_floor``, the path's √2 σ_position / chord ⊕
      ``heading_path_azimuth_std``): a capsule yawed in a loose lumen points the magnet
      half way back towards the way the lumen goes (the paper's heading is the capsule's
      moving direction; the axis alone left the heading 30–66° off the tube's tangent in
      5 of 8 long-intestine runs, 2 of 8 with this);
    * **direction** — an axis estimate more than ``heading_max_path_angle`` from the
      path's forward direction (before there is a path: from the heading at Start, the
      operator's) is refused (the heading is held): it cannot turn round unseen, nor
      start sideways from a capsule dragged across by the magnet's approach; refused for
      ``tumble_pause_s`` in a row, :attr:`tumble` says so (the controller pauses, and the
      operator is told).

    * **at speed** — the low-pass (``heading_tau``) and the rate limit
      (``heading_max_rate``) are the creeping capsule's; a capsule running at speed v
      through a bend of radius R turns its tangent at v/R (29°/s at 20 mm/s on the long
      intestine's 40 mm bends: past the 20°/s limit, the 0.5 s low-pass 14° behind), so
      the rate limit is at least v / ``heading_min_bend_radius`` and the low-pass at most
      ``heading_tau_length`` of travel (v from the track's velocity low-passed as a
      vector: a capsule rolling to and fro is not fast); the explored path's low-pass
      likewise, and its direction is the parabola's end tangent, not the chord's (which
      lags by L/2R).

    ``status``: ``"assumed"`` until the axis has been observed (it needs the capsule to
    rotate or to move: under DMA at rest it is not), then ``"observed"`` while it is and
    ``"held"`` while it is not (the last observation is kept); ``"path"`` while it is not
    but the explored path has a direction (≥ ``heading_path_min`` of it) and the capsule
    has gone ``heading_path_window`` since the axis was last seen (or it never was): the
    heading then follows the path, filtered and rate-limited like an axis — the capsule's moving
    direction, which a capsule creeping under DMA (too slowly for the localizer's 1 s
    window to call it progress) shows only over millimetres (colon155, DMA, seed 4: the
    held heading drifted 34° off the bending colon over 80 mm). The first observation
    replaces the assumption at once (its sign still the assumed one's); later ones are
    filtered and rate-limited."""

    #: the localizer's axis sources that are an observation (else: none, or held)
    OBSERVED = ("normal", "trajectory")
    #: s: refusals further apart than this are not one run (the tumble needs a run)
    REFUSAL_GAP_S = 0.5

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.value = unit(config.initial_heading)
        self.status = "assumed"
        self.path = PathMemory(config)
        self.refused_since: float | None = None  # s, the first of the refusals in a row
        self.refused_angle = 0.0  # rad, the last refused axis's angle from the path
        self.refusals = 0  # axis estimates refused since the start
        self._refused_last = 0.0  # s, the last refusal's estimate time
        #: the gate's direction while there is no explored path: the heading at Start
        self._start_heading: np.ndarray | None = self.value.copy()
        self._epoch: int | None = None  # the localizer's model epoch the path was made in
        #: m/s, the track's velocity low-passed over ``heading_tau`` as a vector (a
        #: capsule rolling to and fro in its trough is not fast), and its norm
        self._v = np.zeros(3)
        self.speed = 0.0
        self._observed_at: np.ndarray | None = None  # m, where the axis was last observed

    def restart(self, gate: bool = True) -> None:
        """A new propulsion from here (Start): the explored path is forgotten; until there
        is one again the heading now (the operator's at the first Start) is the gate's
        direction, or none (``gate`` False: the operator has looked at a capsule the
        estimates saw turned, and goes on from what they see)."""
        self.path.reset()
        self.refused_since = None
        self._start_heading = self.value.copy() if gate else None

    @property
    def tumble(self) -> bool:
        """Every axis estimate for ``tumble_pause_s`` (estimate time) was refused, the
        refusals never more than :attr:`REFUSAL_GAP_S` apart."""
        return (self.refused_since is not None
                and self._refused_last - self.refused_since >= self.config.tumble_pause_s)

    def update(self, est: CapsuleEstimate) -> None:
        cfg, dt = self.config, self.config.period
        info = est.info or {}
        p = np.asarray(est.position, float)
        finite = bool(np.isfinite(p).all())
        epoch = info.get("model_epoch")
        if epoch != self._epoch:
            if self._epoch is not None and self.path.points.shape[0]:
                # the localizer's field model changed enough to move its positions by
                # ≈ 1 mm: the path so far is another model's (its slope, e.g., the
                # estimate sliding as the actuator's centre is learnt, not the tube's)
                self.path.reset()
                if self._start_heading is not None:
                    self._start_heading = self.value.copy()
            self._epoch = epoch
        v = info.get("track_velocity_m_s")
        if v is not None and finite:
            v = np.asarray(v, float)
            if np.all(np.isfinite(v)):
                self._v += min(1.0, dt / cfg.heading_tau) * (v - self._v)
                self.speed = float(np.sqrt(self._v @ self._v))
        if finite:
            self.path.add(p, self.speed)
        axis_std = float(info.get("axis_std_rad", 0.0))
        observed = est.axis is not None and info.get("axis_source", "normal") in self.OBSERVED
        ref = self.path.direction() if finite else None
        if not observed or axis_std > cfg.heading_max_axis_std:
            if ref is not None and self._path_takes_over(p, ref[0]):
                # no axis for a while, but a path: the capsule's moving direction is the
                # path's
                self.value = rotate_towards(self.value, ref[0], self._max_step(),
                                            self._frac())
                self.status = "path"
            elif self.status in ("observed", "path"):
                self.status = "held"
            return
        gate = ref[0] if ref is not None else self._start_heading
        # the axis's sign: the way the capsule has come (the path; before it, the heading
        # at Start), not the heading in use, which may itself be what went wrong
        a = unit(est.axis)
        if a @ (self.value if gate is None else gate) < 0:
            a = -a
        if gate is not None:
            ang = math.acos(max(-1.0, min(1.0, float(a @ gate))))
            if ang > cfg.heading_max_path_angle:  # turned across the path: refused
                self.refusals += 1
                self.refused_angle = ang
                t = float(est.t)
                if self.refused_since is None or t - self._refused_last > self.REFUSAL_GAP_S:
                    self.refused_since = t  # (a new run of refusals)
                self._refused_last = t
                if self.status == "observed":
                    self.status = "held"
                return
        self.refused_since = None
        if finite:
            self._observed_at = p.copy()
        a = self._fused_elevation(a, axis_std, ref, float(est.position_std_m))
        if self.status == "assumed":  # the first observation replaces the assumption
            self.value = a
        else:
            self.value = rotate_towards(self.value, a, self._max_step(), self._frac())
        self.status = "observed"

    def _max_step(self) -> float:
        """rad a tick: ``heading_max_rate``, or at speed the turn of the tightest bend
        (speed / ``heading_min_bend_radius``)."""
        cfg = self.config
        return max(cfg.heading_max_rate, self.speed / cfg.heading_min_bend_radius) * cfg.period

    def _frac(self) -> float:
        """The low-pass's fraction a tick: over ``heading_tau``, at speed over
        ``heading_tau_length`` of travel."""
        cfg = self.config
        return min(1.0, cfg.period / _tau_at_speed(cfg.heading_tau, self.speed,
                                                   cfg.heading_tau_length))

    def _path_takes_over(self, p: np.ndarray, path_dir: np.ndarray) -> bool:
        """Whether the path's direction replaces a heading no axis supports now: before
        any axis, a path within ``heading_max_path_angle`` of the heading at Start; after
        one, once the capsule is ``heading_path_window`` from where the axis was last
        observed (nearer, the held axis is the better guess: in a bend the path's chord
        lags the tube by half its turn)."""
        cfg = self.config
        if self.status == "assumed" or self._observed_at is None:
            return (self._start_heading is None or float(path_dir @ self._start_heading)
                    >= math.cos(cfg.heading_max_path_angle))
        d = p - self._observed_at
        return float(d @ d) >= cfg.heading_path_window ** 2

    def _fused_elevation(self, a: np.ndarray, axis_std: float,
                         ref: tuple[np.ndarray, float] | None, pos_std: float) -> np.ndarray:
        """``a`` with its elevation and its azimuth fused with the path's (class doc)."""
        cfg = self.config
        h = math.hypot(float(a[0]), float(a[1]))
        if h < 1e-6:  # (an axis straight up: no azimuth to keep)
            return a
        if ref is None:
            el_p, sp = _elevation(np.asarray(cfg.initial_heading, float)), \
                cfg.heading_initial_elevation_std
        else:
            pos_std = pos_std if math.isfinite(pos_std) else 0.0
            el_p = _elevation(ref[0])
            sp = math.hypot(math.sqrt(2.0) * pos_std / ref[1], cfg.heading_path_slope_std)
        sa = max(axis_std if math.isfinite(axis_std) else 0.0, cfg.heading_axis_elevation_floor)
        wa, wp = 1.0 / (sa * sa), 1.0 / (sp * sp)
        el = (wa * _elevation(a) + wp * el_p) / (wa + wp)
        ax, ay = float(a[0]) / h, float(a[1]) / h
        if ref is not None and cfg.heading_axis_azimuth_floor > 0:
            hp = math.hypot(float(ref[0][0]), float(ref[0][1]))
            if hp > 1e-6:
                sa_z = max(axis_std if math.isfinite(axis_std) else 0.0,
                           cfg.heading_axis_azimuth_floor)
                sp_z = math.hypot(math.sqrt(2.0) * pos_std / ref[1],
                                  cfg.heading_path_azimuth_std)
                waz, wpz = 1.0 / (sa_z * sa_z), 1.0 / (sp_z * sp_z)
                az_a = math.atan2(ay, ax)
                d = math.atan2(float(ref[0][1]), float(ref[0][0])) - az_a
                d = (d + math.pi) % (2.0 * math.pi) - math.pi
                az = az_a + wpz / (waz + wpz) * d
                ax, ay = math.cos(az), math.sin(az)
        c = math.cos(el)
        return np.array([ax * c, ay * c, math.sin(el)])


@dataclass(frozen=True)
class ProgressMark:
    """The travelled distance ``travelled`` (m) at controller time ``t`` (s)."""

    t: float
    travelled: float


class Progress:
    """Travelled distance (signed, along the heading, in quanta of ``progress_step``),
    speed over ``speed_window`` and net roll (turns) since the last :meth:`reset`.

    ``path`` (m) is the same signed progress without the quanta: the low-pass filtered
    position's steps along the heading, summed tick by tick (the autopilot's speed over
    its window; localization noise does not add up in it, the filter's steps telescope)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.travelled = 0.0  # m, in quanta of progress_step
        self.path = 0.0  # m, unquantized
        self.speed = 0.0  # m/s, of ``path`` over speed_window
        self.net_roll = 0.0  # turns
        self.stuck_ref = ProgressMark(0.0, 0.0)  # where the stuck rule counts from
        self._anchor: np.ndarray | None = None  # m, where the current quantum started
        self._p_prog: np.ndarray | None = None  # m, the low-pass filtered position
        self._prev_m: np.ndarray | None = None  # the last moment direction (unit)
        self._roll_axis: np.ndarray | None = None  # the axis the roll is counted about
        self._hist: deque[ProgressMark] = deque()  # over speed_window
        self.reset(0.0)

    def reset(self, t: float) -> None:
        self.travelled = 0.0
        self.path = 0.0
        self.speed = 0.0
        self.net_roll = 0.0
        self._anchor = None
        self._p_prog = None
        self._prev_m = None
        self._roll_axis = None
        self._hist = deque()
        self.mark(t)

    def mark(self, t: float) -> None:
        """Progress is counted for stuck detection from here (Start, Resume)."""
        self.stuck_ref = ProgressMark(t, self.travelled)

    def update(self, t: float, p: np.ndarray, moment_dir, heading: np.ndarray,
               roll_axis: np.ndarray | None = None) -> None:
        """One estimate. ``roll_axis``: the capsule's own axis where it is known (the
        normal of the plane its moment sweeps); the net roll is counted about it, else
        about the heading. (About the heading in use, which swung past 90° from the axis
        while the capsule was dragged through bends, a capsule that turned 5.5 times
        read at most 0.56 turns: the long intestine, seed 1, in Auto; about its axis the
        count follows the simulated truth there.)"""
        cfg, dt = self.config, self.config.period
        if self._p_prog is None:
            self._p_prog = p.copy()
            self._anchor = p.copy()
        else:
            dp = min(1.0, dt / cfg.progress_tau) * (p - self._p_prog)
            self._p_prog += dp
            self.path += float(dp @ heading)
        step = self._p_prog - self._anchor
        if np.linalg.norm(step) >= cfg.progress_step:
            self.travelled += float(step @ heading)
            self._anchor = self._p_prog.copy()
        self._update_speed(t)
        a = heading if roll_axis is None else np.asarray(roll_axis, float)
        q = heading if self._roll_axis is None else self._roll_axis
        if float(a @ q) < 0.0:  # one sense of roll (the heading's), whatever the source
            a = -a
        self._roll_axis = a
        self._update_roll(np.asarray(moment_dir, float), a)

    def _update_speed(self, t: float) -> None:
        """The speed over ``speed_window``: of the unquantized ``path`` (the low-pass
        filtered position's steps along the heading), not of ``travelled`` — its 2 mm
        quanta made a 0.5 mm/s capsule read 0 and 1 mm/s by turns (issue 26)."""
        hist = self._hist
        hist.append(ProgressMark(t, self.path))
        while hist and hist[0].t < t - self.config.speed_window:
            hist.popleft()
        t_old, s_old = hist[0].t, hist[0].travelled
        self.speed = (self.path - s_old) / (t - t_old) if t > t_old else 0.0

    def _update_roll(self, m: np.ndarray, h: np.ndarray) -> None:
        """Net roll: the moment's angle about the heading, unwrapped tick to tick."""
        m = m - (m @ h) * h
        nm = math.sqrt(float(m @ m))
        if nm <= 1e-6:
            return
        m = m / nm
        q = self._prev_m
        if q is not None:  # signed angle q → m about h: atan2(h·(q × m), q·m)
            cx = q[1] * m[2] - q[2] * m[1]
            cy = q[2] * m[0] - q[0] * m[2]
            cz = q[0] * m[1] - q[1] * m[0]
            d = math.atan2(float(h[0] * cx + h[1] * cy + h[2] * cz), float(q @ m))
            self.net_roll += d / (2.0 * math.pi)
        self._prev_m = m

    def stuck(self, t: float) -> bool:
        """No ``min_progress`` for ``stuck_time`` (moves the reference on progress)."""
        cfg = self.config
        t_ref, s_ref = self.stuck_ref.t, self.stuck_ref.travelled
        if abs(self.travelled - s_ref) >= cfg.min_progress:  # moving, either way
            self.stuck_ref = ProgressMark(t, self.travelled)
            return False
        return t - t_ref > cfg.stuck_time


class PositionFilter:
    """Low-pass of the estimated position used for the arm target (``position_tau``)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.value: np.ndarray | None = None

    def update(self, p: np.ndarray) -> None:
        cfg = self.config
        if self.value is None:
            self.value = p.copy()
        else:
            self.value += min(1.0, cfg.period / cfg.position_tau) * (p - self.value)
