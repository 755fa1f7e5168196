"""Capsule localization from a magnetometer array (SI units, bed frame).

* :class:`Localizer` — frame-by-frame 6-D pose (position, moment, axis ω̂_c) with
  quality outputs; see :mod:`core.localization.localizer`.
* :mod:`core.localization.model` — dipole measurement model, analytic Jacobian,
  Levenberg–Marquardt solver, linear moment scan for the global search.
* :mod:`core.localization.inputs`, :mod:`~core.localization.weights`,
  :mod:`~core.localization.quality` — the localizer's preprocessing (raw readings → field),
  per-sensor σ, and a fit's verdict.
* :mod:`core.localization.axis` — the unsigned axis from the moment's sweep plane, its
  sign from real progress only.
* :mod:`core.localization.selfcal` — the session's gains, learnt jointly with the capsule.
* :mod:`core.localization.tracker` — the causal constant-velocity tracker over the fits.
* :mod:`core.localization.calibration` — in-situ offset/gain calibration with the actuator
  (a bench sweep without capsule).
"""

from core.localization.axis import AxisEstimator, slerp
from core.localization.calibration import calibration_sweep, fit_calibration
from core.localization.localizer import DEFAULT_NOISE_T, Localizer, init_grid
from core.localization.model import Problem, Solution, field_and_jacobians, solve
from core.localization.selfcal import SelfCalibration, selfcal_path
from core.localization.tracker import ConstantVelocityTracker

__all__ = [
    "DEFAULT_NOISE_T",
    "AxisEstimator",
    "ConstantVelocityTracker",
    "Localizer",
    "Problem",
    "SelfCalibration",
    "Solution",
    "calibration_sweep",
    "field_and_jacobians",
    "fit_calibration",
    "init_grid",
    "selfcal_path",
    "slerp",
    "solve",
]
