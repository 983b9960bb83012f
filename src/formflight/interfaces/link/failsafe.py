"""The autopilot failsafe parameters a mocap lab depends on, and which values are unsafe there.

A link-loss or geofence failsafe that chooses Return climbs to the return altitude first
(ArduPilot ``RTL_ALT``, 15 m by default; PX4 ``RTL_RETURN_ALT``), far above a 2.7 m
ceiling; one that does nothing leaves a vehicle flying its last command. In a low-ceiling
lab each failsafe must land in place. The station reads these parameters before take-off
(PARAM_REQUEST_READ) and refuses to fly on an unsafe value (``fly --allow-unsafe-failsafe``
makes it a warning), naming the parameter, its value and the safe one.

Each dialect holds its own parameters, defaults, lab values and checks
(:class:`formflight.interfaces.link.dialect.Dialect`: ``failsafe_params``,
:meth:`~formflight.interfaces.link.dialect.Dialect.failsafe_problems`, ...); this module is
their view by dialect name.

Values and meanings are the firmwares' own: ArduPilot ``ArduCopter/Parameters.cpp``
(FS_GCS_ENABLE), ``libraries/AC_Fence/AC_Fence.cpp`` (FENCE_ACTION); PX4
``src/modules/commander/commander_params.yaml`` (COM_OBL_RC_ACT, NAV_DLL_ACT, NAV_RCL_ACT)
and ``src/modules/navigator/geofence_params.c`` (GF_ACTION).
"""

from __future__ import annotations

from collections.abc import Mapping

from .dialect import Dialect
from .registry import DIALECTS, get_dialect

#: the parameters read from each dialect, in the order they are asked for
PARAMS = {n: d.failsafe_params for n, d in DIALECTS.items()}

#: the firmwares' defaults (what a vehicle has before the lab guide's settings)
DEFAULTS = {n: dict(d.failsafe_defaults) for n, d in DIALECTS.items()}

#: the values the lab guide tells a low-ceiling mocap lab to set (each lands in place): the
#: one source of them (``docs/lab-guide.md``'s tables and ``formflight sitl --guide-params``
#: are checked against it, ``tests/test_link_failsafe.py``). The timeouts are the shortest
#: each firmware allows that a healthy link never trips: when the station dies its vision
#: relay lands the vehicles at once (:mod:`formflight.interfaces.mocap.relay`); these are the
#: backstop for when the relay dies with it (the ground PC itself fails).
LAB_VALUES = {n: dict(d.failsafe_lab_values) for n, d in DIALECTS.items()}

#: with the autopilots' own estimates as the station's mocap (``fly --mocap mavlink``): the
#: parameters that choose each estimator's height source
HEIGHT_PARAMS = {n: d.height_params for n, d in DIALECTS.items()}


def problems(dialect: str | Dialect, params: Mapping[str, float], ceiling_m: float) -> list[str]:
    """Each failsafe setting that would climb out of (or stay flying in) a lab whose
    ceiling is ``ceiling_m`` [m], as "NAME = value (meaning): why; set NAME = safe"; and
    each parameter that could not be read. ``params``: name -> value as read
    (:meth:`formflight.interfaces.link.dialect.Dialect.failsafe_problems`)."""
    return get_dialect(dialect).failsafe_problems(params, ceiling_m)


def height_problems(dialect: str | Dialect, params: Mapping[str, float]) -> list[str]:
    """With the autopilot's own position estimate as the station's only position source
    (``fly --mocap mavlink``): each setting that makes its height drift, as "NAME = value:
    why; set ...". A barometer indoors drifts by decimetres under propeller wash; on PX4's
    software-in-the-loop build (GPS height reference with the barometer fused, its defaults)
    the estimate's height drifted 0.8-1.3 m from the truth in a one-minute flight, and a
    landing flown on it hit the floor at 3.2 m/s. ``params``: name -> value as read."""
    return get_dialect(dialect).height_problems(params)
