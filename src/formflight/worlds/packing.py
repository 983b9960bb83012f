"""The scenario packed for the compiled code: the parameter rows and schedule a scenario fixes
before any randomness, and the run's metadata. Shared by the three worlds: the simulator
(:mod:`formflight.worlds.sim`), the simulated lab (:mod:`formflight.worlds.sitl`) and the ground station
(:mod:`formflight.worlds.station`), so that each packs a scenario the same way and none of them
needs another's module for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..ground.avoidance import AVOIDANCE_NAMES
from ..ground.control import CP, FF_NAMES, ROLE_FOLLOWER, ROLE_LEADER, SMC_NAMES, TARGET_NAMES
from ..ground.estimation import FILTER_NAMES
from ..ground.formation import GEOMETRY_NAMES, SH
from ..ground.mission import LAND_FINAL_SPEED_M_S, LAND_FINAL_Z_M, MP
from ..ground.safety import ON_LOSS_NAMES, SF
from ..vehicle.airframe import VehicleParams, pack_vehicles
from ..vehicle.autopilot import pack_autopilot
from ..vehicle.dynamics import MODEL_FULL, MODEL_PAPER

if TYPE_CHECKING:
    from ..scenario import Scenario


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
    """Flight schedule (the :data:`formflight.ground.mission.MP` layout) from a scenario:
    arm, spin up, take off, join, formation for ``duration_s``, land at ``land_speed_m_s``."""
    m = sc.mission
    t_takeoff = m.arm_s + m.spinup_s
    t_join = t_takeoff + m.takeoff_s
    t_form = t_join + m.join_s
    land_depth = 0.15  # the landing reference ends this far below the floor [m]
    top = max([sc.leader_height] + [sc.follower_height(k) for k in range(len(sc.followers))])
    # the longest landing: the min-jerk part from the highest vehicle, then the final part
    first = max(top - min(top, LAND_FINAL_Z_M), 0.0) / m.land_speed_m_s
    return MP.new(
        T_ARM=m.arm_s,
        T_TAKEOFF=t_takeoff,
        TO_DUR=m.takeoff_s,
        T_JOIN=t_join,
        JOIN_DUR=m.join_s,
        T_FORM=t_form,
        FORM_DUR=sc.duration_s,
        T_LAND=t_form + sc.duration_s,
        LAND_DEPTH=land_depth,
        LAND_SPEED=m.land_speed_m_s,
        LAND_DUR=max(first, 0.5) + (min(top, LAND_FINAL_Z_M) + land_depth) / LAND_FINAL_SPEED_M_S,
        IDLE_FRAC=m.idle_thrust_frac,
    )


@dataclass
class Setup:
    """Everything a scenario fixes before any randomness: vehicles, controller, autopilot,
    schedule, path and pads. Shared by the simulator, the SITL lab and the ground station.

    Shapes: ``vp`` (N, VP.SIZE), ``cp`` (N, CP.SIZE), ``op`` (N, OP.SIZE), ``mp`` (MP.SIZE,),
    ``tp`` path array, ``pads`` (N, 2) [m], ``sf`` (SF.SIZE,) the safety rules' thresholds.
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
        return float(self.mp[MP.T_LAND] + self.mp[MP.LAND_DUR] + 2.0)


def run_info(sc: Scenario, st: Setup, seed: int) -> RunInfo:
    """Names, schedule and metric settings of a run of ``sc`` (simulated or flown)."""
    return RunInfo(
        names=st.names,
        t_end=st.t_end,
        t_form=float(st.mp[MP.T_FORM]),
        t_land=float(st.mp[MP.T_LAND]),
        settle_s=sc.settle_s,
        ramp_s=sc.ramp_s,
        seed=seed,
        scenario=sc.name,
    )


def setup(sc: Scenario) -> Setup:
    """Build the deterministic arrays of a scenario (see :class:`Setup`)."""
    names = sc.names
    mp = schedule(sc)
    # vehicles
    model = MODEL_PAPER if sc.vehicle.model == "paper" else MODEL_FULL
    params = [
        sc.vehicle.params(sc.vehicles.get(name), sc.disturbances.get(name, sc.disturbance)) for name in names
    ]
    vp = pack_vehicles(params)
    pads = sc.pads()
    op = pack_autopilot([sc.autopilot.params() for _ in names])
    return Setup(
        names=names,
        params=params,
        model=model,
        vp=vp,
        cp=_controller_rows(sc, params, mp, pads),
        op=op,
        mp=mp,
        tp=sc.pack_path(),
        pads=pads,
        sf=pack_safety(sc),
    )


def _controller_rows(
    sc: Scenario, params: list[VehicleParams], mp: np.ndarray, pads: np.ndarray
) -> np.ndarray:
    """The controller's (N, CP.SIZE) parameter rows of scenario ``sc``: gains and limits of
    ``[control]``, each vehicle's mass and gravity (``params``), role and formation place
    (:func:`_role`; ``mp``: the schedule), pad ``pads`` (N, 2) [m] and filters."""
    c = sc.control
    cp = np.zeros((len(params), CP.SIZE))
    w = sc.weights
    tables = sc.shape_tables()
    heading0 = sc.initial_heading if sc.formation.geometry == "heading" else 0.0
    for i in range(len(params)):
        role = _role(sc, i, cp[i], mp, tables, heading0)
        CP.pack(
            cp[i],
            KP=c.kp,
            KI=c.ki,
            KD=c.kd,
            KDP=c.kdp,
            KDV=c.kdv,
            C=c.c,
            K=c.k_smc,
            DELTA=c.delta,
            SMC=SMC_NAMES[c.smc],
            ILIM=c.i_limit_m_s2,
            KPZ=c.kp_z,
            KIZ=c.ki_z,
            KDZ=c.kd_z,
            ILIMZ=c.i_limit_z_m_s2,
            TILT=math.radians(c.tilt_max_deg),
            AZMIN=c.az_min_m_s2,
            AZMAX=c.az_max_m_s2,
            MASS=params[i].mass_kg,
            G=params[i].gravity_m_s2,
            YAW=math.radians(c.yaw_deg),
            VMODE=FILTER_NAMES[c.velocity_filter],
            VTARGET=TARGET_NAMES[c.filter_target],
            L=w,
            FF=FF_NAMES[c.feedforward],
            GEOM=GEOMETRY_NAMES[sc.formation.geometry],
            RHOMIN=sc.formation.rho_min_m,
            RHOMAX=sc.formation.rho_max_m,
            PAD=pads[i],
            AVOID=AVOIDANCE_NAMES[c.avoidance],
            AVOID_D=c.avoidance_distance_m or sc.formation.min_separation_m,
            AVOID_K=(c.avoidance_k0, c.avoidance_k1),
            KFQ=c.leader_jerk_psd_m2_s5,
            KFR=max(sc.mocap.noise_m, 1e-4) ** 2,  # a floor: a noise-free mocap still has quantisation
            **role,
        )
    return cp


def _role(
    sc: Scenario, i: int, row: np.ndarray, mp: np.ndarray, tables: list[np.ndarray], heading0: float
) -> dict[str, float]:
    """Vehicle ``i``'s role fields of its ``CP`` row: the leader's height; a follower's
    place in the formation (angle [rad], distance [m], height [m], initial heading [rad]:
    ``heading0``), and its schedule of shapes (``tables``, from ``sc.shape_tables()``),
    packed into ``row``'s ``SH`` span with its times moved onto the simulation clock
    (``mp``: the schedule)."""
    if i == 0:
        return dict(ROLE=ROLE_LEADER, HEIGHT=sc.leader_height)
    f = sc.followers[i - 1]
    role = dict(
        ROLE=ROLE_FOLLOWER,
        ALPHA=math.radians(f.angle_deg or 0.0),
        DLF=sc.d_lc + (f.distance_m or 0.0),
        HEIGHT=sc.follower_height(i - 1),
        HEAD0=heading0,
    )
    if tables:  # the shape schedule, its times on the simulation clock
        table = tables[i - 1].copy()
        table[1:, 0] += mp[MP.T_FORM]
        rows = row[CP.span("SH")][: SH.SIZE * len(table)].reshape(len(table), SH.SIZE)
        SH.pack(rows, T=table[:, 0], DUR=table[:, 1], OFF=table[:, 2:4])
        role["NSH"] = len(table)
    return role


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
        **sc.formation_plan.to_meta(),  # d_lc, geometry, rho_min, rho_max, followers, shapes, heading0_rad
        "min_separation_m": sc.formation.min_separation_m,
        "leader_external": sc.leader.path.external,
        "arena": {"x": list(sc.arena.x_m), "y": list(sc.arena.y_m), "z": list(sc.arena.z_m)},
    }


def pack_safety(
    sc: Scenario,
    *,
    geofence_margin_m: float | None = None,
    min_separation_m: float | None = None,
    mocap_timeout_s: float | None = None,
    on_loss: str | None = None,
) -> np.ndarray:
    """The (SF.SIZE,) safety row of scenario ``sc`` (:mod:`formflight.ground.safety`): the
    fence is the arena shrunk by ``safety.geofence_margin_m`` [m] on every side and at the
    ceiling. ``fly``'s options override the scenario's values."""
    s = sc.safety
    ar = sc.arena
    m = s.geofence_margin_m if geofence_margin_m is None else geofence_margin_m
    minsep = s.separation_fraction * sc.formation.min_separation_m
    return SF.new(
        FENCE=(ar.x_m[0] + m, ar.x_m[1] - m, ar.y_m[0] + m, ar.y_m[1] - m, ar.z_m[1] - m),
        ARENA=(ar.x_m[0], ar.x_m[1], ar.y_m[0], ar.y_m[1], ar.z_m[1]),
        MINSEP=minsep if min_separation_m is None else min_separation_m,
        KILL=1.0 if ar.exit_action == "kill" else 0.0,
        MOCAP_S=s.mocap_timeout_s if mocap_timeout_s is None else mocap_timeout_s,
        ON_LOSS=ON_LOSS_NAMES[s.on_loss if on_loss is None else on_loss],
        ACT=1.0 if s.in_simulation == "act" else 0.0,
        T_ARM=sc.mission.arm_s,
    )
