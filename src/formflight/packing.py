"""The scenario packed for the compiled code: the parameter rows and schedule a scenario fixes
before any randomness, and the run's metadata. Shared by the three worlds: the simulator
(:mod:`formflight.sim`), the simulated lab (:mod:`formflight.sitl`) and the ground station
(:mod:`formflight.station`), so that each packs a scenario the same way and none of them
needs another's module for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .autopilot import (
    AutopilotParams,
    pack_autopilot,
)
from .control import (
    CP_ALPHA,
    CP_AZMAX,
    CP_AZMIN,
    CP_C,
    CP_DELTA,
    CP_DLF,
    CP_FF,
    CP_G,
    CP_GEOM,
    CP_HEIGHT,
    CP_ILIM,
    CP_ILIMZ,
    CP_K,
    CP_KD,
    CP_KDP,
    CP_KDV,
    CP_KDZ,
    CP_KI,
    CP_KIZ,
    CP_KP,
    CP_KPZ,
    CP_L1,
    CP_MASS,
    CP_PADX,
    CP_PADY,
    CP_RHOMAX,
    CP_RHOMIN,
    CP_ROLE,
    CP_SIZE,
    CP_SMC,
    CP_TILT,
    CP_VMODE,
    CP_VTARGET,
    CP_YAW,
    FF_NAMES,
    ROLE_FOLLOWER,
    ROLE_LEADER,
    SMC_NAMES,
    TARGET_NAMES,
)
from .dynamics import (
    MODEL_FULL,
    MODEL_PAPER,
)
from .estimation import FILTER_NAMES
from .formation import GEOMETRY_NAMES
from .mission import (
    LAND_FINAL_SPEED_M_S,
    LAND_FINAL_Z_M,
    MP_FORM_DUR,
    MP_IDLE_FRAC,
    MP_JOIN_DUR,
    MP_LAND_DEPTH,
    MP_LAND_DUR,
    MP_LAND_SPEED,
    MP_SIZE,
    MP_T_ARM,
    MP_T_FORM,
    MP_T_JOIN,
    MP_T_LAND,
    MP_T_TAKEOFF,
    MP_TO_DUR,
)
from .safety import pack_safety
from .vehicle import VehicleParams, pack_vehicles

if TYPE_CHECKING:
    from .scenario import Scenario


@dataclass
class RunInfo:
    """What a run needs besides the arrays: names, schedule and metric settings."""

    names: list[str]
    t_end: float
    t_form: float
    t_land: float
    settle_s: float
    ramp_s: float
    seed: int
    scenario: str


def schedule(sc: Scenario) -> np.ndarray:
    """Flight schedule (MP_* layout) from a scenario: arm, spin up, take off, join, formation
    for ``duration_s``, land at ``land_speed_m_s``."""
    m = sc.mission
    mp = np.zeros(MP_SIZE)
    mp[MP_T_ARM] = m.arm_s
    mp[MP_T_TAKEOFF] = m.arm_s + m.spinup_s
    mp[MP_TO_DUR] = m.takeoff_s
    mp[MP_T_JOIN] = mp[MP_T_TAKEOFF] + m.takeoff_s
    mp[MP_JOIN_DUR] = m.join_s
    mp[MP_T_FORM] = mp[MP_T_JOIN] + m.join_s
    mp[MP_FORM_DUR] = sc.duration_s
    mp[MP_T_LAND] = mp[MP_T_FORM] + sc.duration_s
    mp[MP_LAND_DEPTH] = 0.15
    mp[MP_LAND_SPEED] = m.land_speed_m_s
    top = max([sc.leader_height] + [sc.follower_height(k) for k in range(len(sc.followers))])
    # the longest landing: the min-jerk part from the highest vehicle, then the final part
    first = max(top - min(top, LAND_FINAL_Z_M), 0.0) / m.land_speed_m_s
    mp[MP_LAND_DUR] = max(first, 0.5) + (min(top, LAND_FINAL_Z_M) + mp[MP_LAND_DEPTH]) / LAND_FINAL_SPEED_M_S
    mp[MP_IDLE_FRAC] = m.idle_thrust_frac
    return mp


@dataclass
class Setup:
    """Everything a scenario fixes before any randomness: vehicles, controller, autopilot,
    schedule, path and pads. Shared by the simulator, the SITL lab and the ground station.

    Shapes: ``vp`` (N, VP_SIZE), ``cp`` (N, CP_SIZE), ``op`` (N, OP_SIZE), ``mp`` (MP_SIZE,),
    ``tp`` path array, ``pads`` (N, 2) [m], ``sf`` (SF_SIZE,) the safety rules' thresholds.
    """

    names: list[str]
    params: list[VehicleParams]
    model: int
    vp: np.ndarray
    cp: np.ndarray
    op: np.ndarray
    mp: np.ndarray
    tp: np.ndarray
    pads: np.ndarray
    sf: np.ndarray

    @property
    def t_end(self) -> float:
        """End of a whole session: landing plus 2 s [s]."""
        return float(self.mp[MP_T_LAND] + self.mp[MP_LAND_DUR] + 2.0)


def run_info(sc: Scenario, st: Setup, seed: int) -> RunInfo:
    """Names, schedule and metric settings of a run of ``sc`` (simulated or flown)."""
    return RunInfo(
        names=st.names,
        t_end=st.t_end,
        t_form=float(st.mp[MP_T_FORM]),
        t_land=float(st.mp[MP_T_LAND]),
        settle_s=sc.settle_s,
        ramp_s=sc.ramp_s,
        seed=seed,
        scenario=sc.name,
    )


def setup(sc: Scenario) -> Setup:
    """Build the deterministic arrays of a scenario (see :class:`Setup`)."""
    names = sc.names
    n = len(names)
    mp = schedule(sc)
    # vehicles
    base = sc.vehicle.model_dump()
    model = MODEL_PAPER if base.pop("model") == "paper" else MODEL_FULL
    params = []
    for name in names:
        d = dict(base)
        if name in sc.vehicles:
            d.update({k: v for k, v in sc.vehicles[name].model_dump().items() if v is not None})
        dist = sc.disturbances.get(name, sc.disturbance)
        params.append(
            VehicleParams(**d, disturbance_force_n=dist.force_n, disturbance_torque_nm=dist.torque_nm)
        )
    vp = pack_vehicles(params)

    # controller
    c = sc.control
    cp = np.zeros((n, CP_SIZE))
    pads = sc.pads()
    w = sc.weights
    for i in range(n):
        cp[i, CP_KP], cp[i, CP_KI], cp[i, CP_KD], cp[i, CP_KDP], cp[i, CP_KDV] = (
            c.kp,
            c.ki,
            c.kd,
            c.kdp,
            c.kdv,
        )
        cp[i, CP_C], cp[i, CP_K], cp[i, CP_DELTA], cp[i, CP_SMC] = c.c, c.k_smc, c.delta, SMC_NAMES[c.smc]
        cp[i, CP_ILIM] = c.i_limit_m_s2
        cp[i, CP_KPZ], cp[i, CP_KIZ], cp[i, CP_KDZ], cp[i, CP_ILIMZ] = (
            c.kp_z,
            c.ki_z,
            c.kd_z,
            c.i_limit_z_m_s2,
        )
        cp[i, CP_TILT] = math.radians(c.tilt_max_deg)
        cp[i, CP_AZMIN], cp[i, CP_AZMAX] = c.az_min_m_s2, c.az_max_m_s2
        cp[i, CP_MASS], cp[i, CP_G] = params[i].mass_kg, params[i].gravity_m_s2
        cp[i, CP_YAW] = math.radians(c.yaw_deg)
        cp[i, CP_VMODE] = FILTER_NAMES[c.velocity_filter]
        cp[i, CP_VTARGET] = TARGET_NAMES[c.filter_target]
        cp[i, CP_L1 : CP_L1 + 3] = w
        cp[i, CP_FF] = FF_NAMES[c.feedforward]
        cp[i, CP_GEOM] = GEOMETRY_NAMES[sc.formation.geometry]
        cp[i, CP_RHOMIN], cp[i, CP_RHOMAX] = sc.formation.rho_min_m, sc.formation.rho_max_m
        cp[i, CP_PADX], cp[i, CP_PADY] = pads[i]
        if i == 0:
            cp[i, CP_ROLE] = ROLE_LEADER
            cp[i, CP_HEIGHT] = sc.leader_height
        else:
            f = sc.followers[i - 1]
            cp[i, CP_ROLE] = ROLE_FOLLOWER
            cp[i, CP_ALPHA] = math.radians(f.angle_deg)
            cp[i, CP_DLF] = sc.d_lc + f.distance_m
            cp[i, CP_HEIGHT] = sc.follower_height(i - 1)

    ap = sc.autopilot.model_dump()
    op = pack_autopilot([AutopilotParams(**ap) for _ in range(n)])

    return Setup(
        names=names,
        params=params,
        model=model,
        vp=vp,
        cp=cp,
        op=op,
        mp=mp,
        tp=sc.pack_path(),
        pads=pads,
        sf=pack_safety(sc),
    )


def run_meta(sc: Scenario, info: RunInfo) -> dict:
    """Metadata that metrics and plots need from a run (also stored in the log)."""
    return {
        "scenario": sc.name,
        "seed": info.seed,
        "duration_s": sc.duration_s,
        "t_form": info.t_form,
        "t_land": info.t_land,
        "settle_s": info.settle_s,
        "ramp_s": info.ramp_s,
        "d_lc": sc.d_lc,
        "geometry": sc.formation.geometry,
        "rho_min": sc.formation.rho_min_m,
        "rho_max": sc.formation.rho_max_m,
        "min_separation_m": sc.formation.min_separation_m,
        "followers": [
            {"name": f.name, "angle_deg": f.angle_deg, "distance_m": f.distance_m} for f in sc.followers
        ],
        "arena": {"x": list(sc.arena.x_m), "y": list(sc.arena.y_m), "z": list(sc.arena.z_m)},
    }
