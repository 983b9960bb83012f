"""Scenario files (TOML): vehicles, formation, leader path, gains, rates, noise, validated.

Every problem is reported as one line that names the key, the value and what is allowed
(:class:`ScenarioError`); the CLI prints it and exits non-zero. Units are in the key names
(``_m``, ``_s``, ``_hz``, ``_deg``); degrees appear only here, the code works in radians.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import UserError
from .ground.estimation import DEFAULT_WEIGHTS, validate_weights
from .ground.formation import (
    MAX_SHAPES,
    OFFSET_GEOMETRIES,
    SHAPE_NAMES,
    FollowerSpec,
    FormationPlan,
    closest_pair,
    shape_offsets,
)
from .ground.trajectory import pack_circle, pack_figure8, pack_waypoints, plan, plan_many
from .interfaces.link.simulated import LinkConfig
from .interfaces.mocap.simulated import MocapConfig
from .vehicle.airframe import VehicleParams
from .vehicle.autopilot import AutopilotParams

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


class ScenarioError(UserError, ValueError):
    """A scenario problem: ``key``, the offending ``value`` and what is ``allowed``."""

    def __init__(self, key: str, value: Any, allowed: str, source: str = "scenario") -> None:
        self.key, self.value, self.allowed, self.source = key, value, allowed, source
        super().__init__(f"{source}: {key} = {value!r}: {allowed}")


class _Section(BaseModel):
    # no NaN or infinity anywhere: every number in a scenario is a finite quantity
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Rates(_Section):
    """Loop rates [Hz]; none has to divide another."""

    physics_hz: float = Field(1000.0, gt=0, le=100000)
    mocap_hz: float = Field(200.0, gt=0, le=10000)
    control_hz: float = Field(200.0, gt=0, le=10000)
    autopilot_hz: float = Field(500.0, gt=0, le=10000)
    log_hz: float = Field(200.0, gt=0, le=10000)


class VehicleModel(_Section):
    """Vehicle parameters: Table I, and the documented assumptions beyond it
    (``vehicle.airframe.ASSUMPTIONS``); the one source of their defaults
    (``vehicle.airframe.VehicleParams``)."""

    model: Literal["full", "paper"] = "full"
    mass_kg: float = Field(0.79, gt=0, le=50)
    gravity_m_s2: float = Field(9.794, gt=0, le=30)
    arm_m: float = Field(0.150, gt=0, le=2)
    jxx: float = Field(0.0031, gt=0)
    jyy: float = Field(0.0031, gt=0)
    jzz: float = Field(0.00609, gt=0)
    thrust_to_weight: float = Field(2.0, gt=1.05, le=10)
    min_thrust_frac: float = Field(0.02, ge=0, lt=0.5)
    yaw_moment_m: float = Field(0.016, gt=0, le=0.2)
    thrust_coeff: float = Field(1.1e-5, gt=0, le=1)
    motor_tau_s: float = Field(0.02, ge=0, le=0.5)
    drag_xy: float = Field(0.10, ge=0)
    drag_z: float = Field(0.15, ge=0)
    max_speed_m_s: float = Field(12.0, gt=0, le=100)

    def params(
        self,
        override: VehicleOverride | None = None,
        disturbance: Disturbance | None = None,
    ) -> VehicleParams:
        """The physical parameters of one vehicle: these, with a vehicle's ``override`` of
        some of them and its constant ``disturbance`` (force [N; world], torque [N m; body])."""
        d = self.model_dump(exclude={"model"})
        if override is not None:
            d.update({k: v for k, v in override.model_dump().items() if v is not None})
        dist = disturbance or Disturbance()
        return VehicleParams(**d, disturbance_force_n=dist.force_n, disturbance_torque_nm=dist.torque_nm)


class VehicleOverride(_Section):
    """Per-vehicle overrides of [vehicle] (any subset of its keys except model)."""

    mass_kg: float | None = Field(None, gt=0, le=50)
    arm_m: float | None = Field(None, gt=0, le=2)
    jxx: float | None = Field(None, gt=0)
    jyy: float | None = Field(None, gt=0)
    jzz: float | None = Field(None, gt=0)
    thrust_to_weight: float | None = Field(None, gt=1.05, le=10)
    motor_tau_s: float | None = Field(None, ge=0, le=0.5)
    drag_xy: float | None = Field(None, ge=0)
    drag_z: float | None = Field(None, ge=0)


class Disturbance(_Section):
    """Per-vehicle disturbances: constant offsets and 1-cosine gusts."""

    force_n: Vec3 = (0.0, 0.0, 0.0)
    torque_nm: Vec3 = (0.0, 0.0, 0.0)
    gust_rate_per_s: float = Field(0.0, ge=0, le=10)
    gust_peak_n: float = Field(0.0, ge=0, le=20)
    gust_duration_s: float = Field(1.0, gt=0, le=60)


class Path_(_Section):
    """Leader path (formation phase). ``kind = "external"``: a leader the station does not
    fly in formation (a pilot's, or one on its own mission): its followers know only its
    mocap pose; in ``simulate`` and ``sitl`` it flies the path ``flies`` (with the keys
    below), hidden from the followers' feed-forward."""

    kind: Literal["circle", "figure8", "waypoints", "external"] = "circle"
    #: an external leader's own path in simulate and sitl (its mission in the lab)
    flies: Literal["circle", "figure8", "waypoints"] = "circle"
    center_m: Vec2 = (0.0, 0.0)
    radius_m: float = Field(1.0, gt=0, le=10)
    angular_speed_rad_s: float = Field(0.5, ge=-5, le=5)
    start_angle_deg: float = 0.0
    half_width_m: float = Field(1.2, gt=0, le=10)
    half_height_m: float = Field(1.2, gt=0, le=10)
    height_m: float = Field(1.0, gt=0, le=10)
    ramp_s: float = Field(3.0, ge=0, le=60)
    waypoints: list[tuple[float, float, float, float]] = Field(default_factory=list)

    @property
    def shape(self) -> str:
        """The path the leader flies: ``kind``, or ``flies`` for an external leader."""
        return self.flies if self.kind == "external" else self.kind

    @property
    def external(self) -> bool:
        return self.kind == "external"


class Leader(_Section):
    name: str = Field("leader", min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    pad_m: Vec2 | None = None
    path: Path_ = Path_()


class Follower(_Section):
    """One follower: its place on eq 14 (``angle_deg``, ``distance_m``: geometries ``atan2``
    and ``paper``) or its offset from the leader (``offset_m`` [m; formation frame], else
    from ``formation.shape``: geometries ``heading`` and ``world``)."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    angle_deg: float | None = Field(None, ge=-360, le=360)
    distance_m: float | None = Field(None, gt=0, le=10)
    offset_m: Vec2 | None = None
    height_m: float | None = Field(None, gt=0, le=10)
    pad_m: Vec2 | None = None


Shape = Literal["line", "column", "wedge", "polygon"]


class FormationChange(_Section):
    """A scheduled change of shape (offset geometries): from ``t_s`` [s into the formation
    phase] every follower's offset blends (minimum jerk) to the new shape over
    ``transition_s``. The new shape is a named ``shape`` at ``spacing_m`` (default: the
    formation's) or an explicit ``offsets_m``, one [dx, dy] per follower."""

    t_s: float = Field(ge=0, le=86400)
    shape: Shape | None = None
    spacing_m: float | None = Field(None, gt=0, le=10)
    offsets_m: list[Vec2] | None = None
    transition_s: float = Field(3.0, gt=0, le=600)


class Formation(_Section):
    #: ``atan2`` (eq 14', default), ``paper`` (eq 14 as printed), ``heading`` (offsets in the
    #: leader's course frame: x forward, y left) or ``world`` (offsets in the world frame)
    geometry: Literal["atan2", "paper", "heading", "world"] = "atan2"
    #: offset geometries: the named shape of followers without ``offset_m``, neighbours
    #: ``spacing_m`` apart (formflight.ground.formation.shape_offsets)
    shape: Shape | None = None
    spacing_m: float = Field(1.0, gt=0, le=10)
    changes: list[FormationChange] = Field(default_factory=list)
    #: ``check`` (default): the loader refuses planned references closer than
    #: min_separation_m; ``allow``: plans may cross (for the avoidance filter to resolve, or to
    #: study a crossing without it: ``fly`` then requires ``control.avoidance = "cbf"``)
    planned_separation: Literal["check", "allow"] = "check"
    d_lc_m: float | None = Field(None, gt=0, le=10)
    rho_min_m: float = Field(0.2, ge=0, le=10)
    rho_max_m: float = Field(3.0, gt=0, le=20)
    min_separation_m: float = Field(0.8, ge=0, le=10)
    max_reference_speed_m_s: float = Field(2.0, gt=0, le=12)


class Control(_Section):
    """Ground-station control law (defaults and reasons: docs/control.md)."""

    kp: float = Field(6.25, ge=0, le=400)
    ki: float = Field(0.5, ge=0, le=100)
    kd: float = Field(5.0, ge=0, le=100)
    kdp: float = Field(0.0, ge=0, le=100)
    kdv: float = Field(0.0, ge=0, le=10)
    i_limit_m_s2: float = Field(1.0, ge=0, le=20)
    kp_z: float = Field(9.0, ge=0, le=400)
    ki_z: float = Field(1.0, ge=0, le=100)
    kd_z: float = Field(6.0, ge=0, le=100)
    i_limit_z_m_s2: float = Field(2.0, ge=0, le=20)
    smc: Literal["smooth", "sat", "sign", "off"] = "smooth"
    c: float = Field(2.5, ge=0, le=100)
    k_smc: float = Field(0.5, ge=0, le=20)
    delta: float = Field(0.3, gt=0, le=20)
    tilt_max_deg: float = Field(25.0, gt=0, le=60)
    az_min_m_s2: float = Field(-5.0, ge=-9.0, le=0)
    az_max_m_s2: float = Field(5.0, ge=0, le=30)
    yaw_deg: float = 0.0
    velocity_filter: Literal["recursive", "fir", "none"] = "recursive"
    filter_target: Literal["both", "reference"] = "both"
    weights: Vec3 | None = None
    #: the followers' feed-forward: the leader's ``plan``, its motion ``estimated`` from
    #: mocap by a Kalman filter (all a follower of a leader it does not fly can know),
    #: the reference velocity ``differenced``, or ``none``
    feedforward: Literal["plan", "none", "differenced", "estimated"] = "plan"
    #: ``estimated``: the filter's white-jerk spectral density [m^2/s^5] (its measurement
    #: noise is mocap.noise_m)
    leader_jerk_psd_m2_s5: float = Field(1.0, gt=0, le=1e6)
    #: your own law for the followers in formation, by import path: "package.module:function"
    #: or "path/to/file.py:function", decorated with formflight.ground.law.formation_law
    #: (docs/control.md); None: the station's own law
    law: str | None = None
    #: collision avoidance on every commanded acceleration (formflight.ground.avoidance):
    #: ``off`` or ``cbf`` (a control-barrier-function filter keeping avoidance_distance_m)
    avoidance: Literal["off", "cbf"] = "off"
    #: the distance the filter keeps [m] (default: formation.min_separation_m)
    avoidance_distance_m: float | None = Field(None, gt=0, le=10)
    avoidance_k0: float = Field(4.0, gt=0, le=100)  # the barrier's gains [1/s^2], [1/s]
    avoidance_k1: float = Field(4.0, gt=0, le=100)


class Mocap(_Section):
    rate_hz: float | None = Field(None, gt=0, le=10000)
    noise_m: float = Field(0.001, ge=0, le=0.5)
    noise_deg: float = Field(0.1, ge=0, le=30)
    latency_s: float = Field(0.005, ge=0, le=1)
    dropout_rate_per_s: float = Field(0.05, ge=0, le=100)
    dropout_mean_s: float = Field(0.02, gt=0, le=10)

    def config(self, rate_hz: float) -> MocapConfig:
        """The simulated mocap's settings; ``rate_hz`` [Hz] applies when the table sets
        none (the scenario's ``rates.mocap_hz``)."""
        return MocapConfig(
            rate_hz=self.rate_hz or rate_hz,
            noise_m=self.noise_m,
            noise_deg=self.noise_deg,
            latency_s=self.latency_s,
            dropout_rate_per_s=self.dropout_rate_per_s,
            dropout_mean_s=self.dropout_mean_s,
        )


class Link(_Section):
    rate_hz: float = Field(50.0, gt=0, le=10000)
    latency_s: float = Field(0.010, ge=0, le=2)
    loss: float = Field(0.01, ge=0, lt=1)

    def config(self) -> LinkConfig:
        """The simulated radio's settings."""
        return LinkConfig(rate_hz=self.rate_hz, latency_s=self.latency_s, loss=self.loss)


class Autopilot(_Section):
    att_rp: float = Field(12.0, gt=0, le=100)
    att_yaw: float = Field(4.0, gt=0, le=100)
    rate_rp: float = Field(30.0, gt=0, le=500)
    rate_yaw: float = Field(10.0, gt=0, le=500)
    rate_i: float = Field(40.0, ge=0, le=2000)
    rate_max_rad_s: float = Field(6.0, gt=0, le=50)
    failsafe_s: float = Field(1.0, gt=0, le=60)
    failsafe_thrust_frac: float = Field(0.9, gt=0, lt=1)
    #: transport delay of the attitude setpoint into the onboard attitude loop [s] (measured
    #: on real firmware by ``formflight identify``; docs/model.md); 0: none
    att_delay_s: float = Field(0.0, ge=0, le=0.5)

    def params(self) -> AutopilotParams:
        """The onboard loop's gains and failsafe of one vehicle."""
        return AutopilotParams(**self.model_dump())


class Mission(_Section):
    arm_s: float = Field(0.5, ge=0, le=60)
    spinup_s: float = Field(1.0, ge=0, le=60)
    takeoff_s: float = Field(3.0, gt=0, le=60)
    join_s: float = Field(5.0, gt=0, le=120)
    land_speed_m_s: float = Field(0.4, gt=0, le=3)
    idle_thrust_frac: float = Field(0.1, ge=0, le=0.5)


class Arena(_Section):
    x_m: Vec2 = (-2.5, 2.5)
    y_m: Vec2 = (-2.5, 2.5)
    z_m: Vec2 = (0.0, 2.7)
    margin_m: float = Field(0.25, ge=0, le=2)
    #: what the ground station does with a vehicle outside the arena itself (the geofence,
    #: ``fly --geofence-margin`` inside it, has already landed it): ``land`` (default, as
    #: PX4's and ArduPilot's own fences do) or ``kill`` (motors off: it falls)
    exit_action: Literal["land", "kill"] = "land"


class Safety(_Section):
    """The safety rules (:mod:`formflight.ground.safety`); ``fly``'s options override them."""

    #: the geofence: the arena shrunk by this on every side and at the ceiling [m]; less
    #: than ``arena.margin_m``, the plans' clearance, so that a vehicle on its plan never
    #: reaches it (``fly --geofence-margin``)
    geofence_margin_m: float = Field(0.15, ge=0, lt=2)
    #: the separation rule's threshold as a fraction of ``formation.min_separation_m`` (the
    #: plans' clearance): below it every vehicle lands
    separation_fraction: float = Field(0.6, gt=0, le=1)
    #: the mocap watchdog: a vehicle without a valid pose this long lands [s]
    #: (``fly --mocap-timeout``)
    mocap_timeout_s: float = Field(0.1, gt=0, le=10)
    #: what the others do when one vehicle is lost (``fly --on-loss``)
    on_loss: Literal["land", "hold", "continue"] = "land"
    #: in ``simulate``/``compare``/``sweep``: ``count`` each rule's onsets (the run stays
    #: unsupervised) or ``act`` on them as ``fly`` does
    in_simulation: Literal["count", "act"] = "count"


class Variant(_Section):
    """A named set of overrides (dotted keys, e.g. ``"control.kp" = 4.0``) for ``compare``."""

    name: str = Field(min_length=1)
    description: str = ""
    overrides: dict[str, Any] = Field(default_factory=dict)


class Scenario(_Section):
    """A whole scenario. ``duration_s`` is the formation phase; take-off, join and landing
    come before and after it."""

    name: str = "scenario"
    description: str = ""
    duration_s: float = Field(60.0, gt=0, le=86400)
    settle_s: float = Field(10.0, ge=0, le=86400)
    seed: int = Field(0, ge=0)
    rates: Rates = Rates()
    vehicle: VehicleModel = VehicleModel()
    vehicles: dict[str, VehicleOverride] = Field(default_factory=dict)
    disturbance: Disturbance = Disturbance()
    disturbances: dict[str, Disturbance] = Field(default_factory=dict)
    leader: Leader = Leader()
    followers: list[Follower] = Field(default_factory=list)
    formation: Formation = Formation()
    control: Control = Control()
    mocap: Mocap = Mocap()
    link: Link = Link()
    autopilot: Autopilot = Autopilot()
    mission: Mission = Mission()
    arena: Arena = Arena()
    safety: Safety = Safety()
    variants: list[Variant] = Field(default_factory=list)

    # ---- derived values used by the simulator and the station ----
    @property
    def names(self) -> list[str]:
        """Vehicle (rigid-body) names, leader first."""
        return [self.leader.name] + [f.name for f in self.followers]

    @property
    def follower_specs(self) -> list[FollowerSpec]:
        """The followers' eq-14 places (angle and distance 0 for offset geometries)."""
        return [
            FollowerSpec(f.name, f.angle_deg or 0.0, f.distance_m or 0.0, f.height_m) for f in self.followers
        ]

    def shape_tables(self) -> list[np.ndarray]:
        """Offset geometries: every follower's shape schedule, (K, 4) rows of (start [s into
        the formation phase], transition [s], dx, dy [m; formation frame]); the first row is
        the initial shape. Empty for eq-14 geometries. Assumes a checked scenario."""
        fo = self.formation
        if fo.geometry not in OFFSET_GEOMETRIES:
            return []
        n = len(self.followers)
        named = shape_offsets(fo.shape, n, fo.spacing_m) if fo.shape is not None else None
        first = [f.offset_m if f.offset_m is not None else named[k] for k, f in enumerate(self.followers)]  # type: ignore[index]
        rows = [[(0.0, 0.0, float(first[k][0]), float(first[k][1]))] for k in range(n)]
        for ch in fo.changes:
            if ch.offsets_m is not None:
                new = np.asarray(ch.offsets_m, dtype=float)
            else:
                new = shape_offsets(ch.shape or "line", n, ch.spacing_m or fo.spacing_m)
            for k in range(n):
                rows[k].append((ch.t_s, ch.transition_s, float(new[k, 0]), float(new[k, 1])))
        return [np.asarray(r, dtype=float) for r in rows]

    @property
    def formation_plan(self) -> FormationPlan:
        """The formation as the checks, the pads, the pre-flight and the metrics see it."""
        return FormationPlan(
            geometry=self.formation.geometry,
            d_lc=self.d_lc,
            rho_min=self.formation.rho_min_m,
            rho_max=self.formation.rho_max_m,
            followers=tuple(self.follower_specs),
            shapes=tuple(self.shape_tables()),
            heading0=self.initial_heading,
        )

    @property
    def initial_heading(self) -> float:
        """The course [rad] of the leader's plan when it first moves (the ``heading``
        geometry holds it until the leader's estimated speed is trustworthy); 0 for a path
        that never moves."""
        tp = self.pack_path()
        for tau in np.linspace(0.0, self.duration_s, 4001)[1:]:
            _, _, _, vx, vy = plan(tp, float(tau))[:5]
            if vx * vx + vy * vy > 1e-12:
                return math.atan2(vy, vx)
        return 0.0

    def planned_references(self, n: int = 720) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """The formation phase as planned, sampled at ``n`` times: (tau (n,) [s], the
        leader's plan (n, 9) [m, m/s, m/s^2], every follower's reference (n, 2) [m])."""
        tp = self.pack_path()
        tau = np.linspace(0.0, self.duration_s, n)
        lead = plan_many(tp, tau)
        return tau, lead, self.formation_plan.references(lead[:, :2], lead[:, 3:5], tau)

    @property
    def weights(self) -> tuple[float, float, float]:
        """eq-12 weights in force (explicit, or the default for the chosen filter)."""
        if self.control.weights is not None:
            return tuple(self.control.weights)  # type: ignore[return-value]
        return DEFAULT_WEIGHTS[self.control.velocity_filter]

    @property
    def d_lc(self) -> float:
        """D_LC [m]: the leader's nominal distance from the centre (eq 15)."""
        if self.formation.d_lc_m is not None:
            return self.formation.d_lc_m
        p = self.leader.path
        if p.shape == "circle" and p.center_m == (0.0, 0.0):
            return p.radius_m
        xy = self.sample_leader_path(400)[:, :2]
        return float(np.mean(np.hypot(xy[:, 0], xy[:, 1])))

    def pack_path(self) -> np.ndarray:
        """The leader path in the packed layout of :mod:`formflight.ground.trajectory`."""
        p = self.leader.path
        if p.shape == "circle":
            return pack_circle(
                p.center_m,
                p.radius_m,
                p.angular_speed_rad_s,
                p.height_m,
                self.duration_s,
                p.ramp_s,
                math.radians(p.start_angle_deg),
            )
        if p.shape == "figure8":
            return pack_figure8(
                p.center_m,
                p.half_width_m,
                p.half_height_m,
                p.angular_speed_rad_s,
                p.height_m,
                self.duration_s,
                p.ramp_s,
            )
        wp = np.asarray(p.waypoints, dtype=float)
        return pack_waypoints(wp[:, 0], wp[:, 1:4], self.duration_s)

    def sample_leader_path(self, n: int = 2000) -> np.ndarray:
        """Planned leader positions over the formation phase, (n, 3) [m]."""
        tp = self.pack_path()
        return np.ascontiguousarray(plan_many(tp, np.linspace(0.0, self.duration_s, n))[:, :3])

    @property
    def ramp_s(self) -> float:
        """The leader path's ramp-up/down time [s] (waypoint legs start and end at rest: 0)."""
        return self.leader.path.ramp_s if self.leader.path.shape != "waypoints" else 0.0

    @property
    def leader_height(self) -> float:
        p = self.leader.path
        if p.shape == "waypoints":
            return float(p.waypoints[0][3])
        return p.height_m

    def follower_height(self, k: int) -> float:
        h = self.followers[k].height_m
        return self.leader_height if h is None else h

    def pads(self) -> np.ndarray:
        """Take-off pads (N, 2) [m]: given, or the ground projection of where each vehicle is
        at the start of the formation phase."""
        tp = self.pack_path()
        start = np.array([plan(tp, 0.0)])
        pads = [self.leader.pad_m or (float(start[0, 0]), float(start[0, 1]))]
        refs = self.formation_plan.references(start[:, :2], start[:, 3:5], np.zeros(1))
        for f, ref in zip(self.followers, refs, strict=True):
            pads.append(f.pad_m if f.pad_m is not None else (float(ref[0, 0]), float(ref[0, 1])))
        return np.asarray(pads, dtype=float)


SHIPPED_DIR = "scenarios"


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with formflight."""
    root = resources.files("formflight").joinpath(SHIPPED_DIR)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _allowed_keys(loc: tuple, model: type[BaseModel] = Scenario) -> list[str]:
    """Field names allowed at the parent of ``loc`` (for 'unknown key' messages)."""
    cur: Any = model
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if not (isinstance(cur, type) and issubclass(cur, BaseModel)) or part not in cur.model_fields:
            return []
        ann = cur.model_fields[part].annotation
        args = getattr(ann, "__args__", ())
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            cur = ann
        else:
            sub = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
            cur = sub[0] if sub else None
    if isinstance(cur, type) and issubclass(cur, BaseModel):
        return list(cur.model_fields)
    return []


def _format_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def scenario_from_dict(data: dict, source: str = "scenario") -> Scenario:
    """Validate a scenario dict (as read from TOML) into a :class:`Scenario`.

    Raises:
        ScenarioError: for the first problem found, naming key, value and what is allowed.
    """
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        key = _format_loc(loc)
        if err["type"] == "extra_forbidden":
            allowed = _allowed_keys(loc)
            hint = f"unknown key; allowed here: {', '.join(allowed)}" if allowed else "unknown key"
            raise ScenarioError(key, err.get("input"), hint, source) from None
        if err["type"] == "finite_number":
            raise ScenarioError(key, err.get("input"), "must be a finite number", source) from None
        raise ScenarioError(key, err.get("input"), err["msg"], source) from None
    check_scenario(sc, source)
    return sc


def check_scenario(sc: Scenario, source: str = "scenario") -> None:
    """Cross-field checks that a schema cannot express (weights, settle time, unique names,
    the formation inside the arena, separation of references and pads)."""
    c = sc.control
    _check_att_delay(sc, source)
    try:
        validate_weights(sc.weights, c.velocity_filter if c.velocity_filter != "none" else "fir")
    except ValueError as exc:
        raise ScenarioError("control.weights", list(sc.weights), str(exc), source) from None
    ramp = sc.ramp_s
    if sc.settle_s >= sc.duration_s - ramp:
        raise ScenarioError(
            "settle_s",
            sc.settle_s,
            f"must be less than duration_s - ramp_s = {sc.duration_s - ramp:g} s "
            "(metrics are measured after settling, before the ramp-down)",
            source,
        )
    names = sc.names
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ScenarioError("followers[].name", sorted(dup)[0], "vehicle names must be unique", source)
    for key in list(sc.vehicles) + list(sc.disturbances):
        if key not in names:
            raise ScenarioError(
                f"vehicles.{key}" if key in sc.vehicles else f"disturbances.{key}",
                key,
                f"no such vehicle; vehicles are {', '.join(names)}",
                source,
            )
    p = sc.leader.path
    if p.shape == "circle" and p.angular_speed_rad_s == 0.0:
        raise ScenarioError("leader.path.angular_speed_rad_s", 0.0, "must not be 0 for a circle", source)
    if p.shape == "waypoints":
        wp = p.waypoints
        if len(wp) < 1:
            raise ScenarioError("leader.path.waypoints", wp, "needs at least one [t, x, y, z]", source)
        ts = [w[0] for w in wp]
        if ts[0] != 0.0 or any(b <= a for a, b in itertools.pairwise(ts)):
            raise ScenarioError(
                "leader.path.waypoints", ts, "times must start at 0 and increase strictly", source
            )
        if ts[-1] > sc.duration_s:
            raise ScenarioError(
                "leader.path.waypoints", ts[-1], f"last time must be <= duration_s = {sc.duration_s}", source
            )
    if c.law is not None:
        from .ground.law import load_law

        try:
            load_law(c.law)
        except ValueError as exc:
            raise ScenarioError("control.law", c.law, str(exc), source) from None
    if p.external and c.feedforward == "plan":
        raise ScenarioError(
            "control.feedforward",
            "plan",
            "leader.path.kind = 'external': the leader's plan is hidden from its followers; use "
            "'estimated' (its motion from mocap), 'differenced' or 'none'",
            source,
        )
    if sc.formation.rho_min_m >= sc.formation.rho_max_m:
        raise ScenarioError(
            "formation.rho_min_m",
            sc.formation.rho_min_m,
            f"must be less than rho_max_m = {sc.formation.rho_max_m}",
            source,
        )
    for key, (lo, hi) in (
        ("arena.x_m", sc.arena.x_m),
        ("arena.y_m", sc.arena.y_m),
        ("arena.z_m", sc.arena.z_m),
    ):
        if not lo < hi:
            raise ScenarioError(key, [lo, hi], "must be [low, high] with low < high", source)
    if not sc.safety.geofence_margin_m < sc.arena.margin_m:
        raise ScenarioError(
            "safety.geofence_margin_m",
            sc.safety.geofence_margin_m,
            f"must be less than arena.margin_m = {sc.arena.margin_m} (the plans' clearance from the "
            "arena's walls): a vehicle on its plan would otherwise be at the geofence",
            source,
        )
    # the formation inside the arena (with margin)
    leader_xyz = sc.sample_leader_path(720)
    ar = sc.arena
    m = ar.margin_m

    def inside(xy: np.ndarray, z: float) -> bool:
        return bool(
            np.all(xy[:, 0] >= ar.x_m[0] + m)
            and np.all(xy[:, 0] <= ar.x_m[1] - m)
            and np.all(xy[:, 1] >= ar.y_m[0] + m)
            and np.all(xy[:, 1] <= ar.y_m[1] - m)
            and ar.z_m[0] < z <= ar.z_m[1] - m
        )

    if not inside(leader_xyz[:, :2], sc.leader_height):
        worst = leader_xyz[np.argmax(np.abs(leader_xyz[:, :2]).max(axis=1))]
        raise ScenarioError(
            "leader.path",
            f"reaches ({worst[0]:.2f}, {worst[1]:.2f}, {sc.leader_height:.2f}) m",
            f"must stay inside the arena x {ar.x_m}, y {ar.y_m}, z {ar.z_m} m with a {m} m margin",
            source,
        )
    _check_formation(sc, source)
    # a sample every 0.05 s where shapes change (a transition is seconds long), else 720
    n = min(40000, max(720, int(sc.duration_s / 0.05))) if sc.formation.changes else 720
    tau, lead, refs = sc.planned_references(n)
    eq14 = not sc.formation_plan.offset
    kind = "eq-14' " if eq14 else ""
    for k, (f, ref) in enumerate(zip(sc.followers, refs, strict=True)):
        dt = tau[1] - tau[0]
        speed = np.linalg.norm(np.diff(ref, axis=0), axis=1) / dt
        if speed.max() > sc.formation.max_reference_speed_m_s:
            j = int(np.argmax(speed))
            why = (
                "eq 14' is polar about the centre, so a leader passing near (0, 0) swings the follower's "
                "bearing; keep the path away from the centre"
                if eq14
                else "slow the leader or the shape changes (longer transition_s)"
            )
            raise ScenarioError(
                "leader.path" if eq14 else "formation",
                f"passes ({lead[j, 0]:.2f}, {lead[j, 1]:.2f}) m" if eq14 else f"at t = {tau[j]:.1f} s",
                f"makes {f.name}'s {kind}reference move at {speed.max():.1f} m/s, more than "
                f"formation.max_reference_speed_m_s = {sc.formation.max_reference_speed_m_s}: {why}",
                source,
            )
        if not inside(ref, sc.follower_height(k)):
            j = int(np.argmax(np.abs(ref).max(axis=1)))
            far = ref[j]
            raise ScenarioError(
                f"followers[{k}].distance_m" if eq14 else "formation",
                f.distance_m if eq14 else f"{f.name} at t = {tau[j]:.1f} s",
                f"puts {f.name}'s reference at ({far[0]:.2f}, {far[1]:.2f}) m, outside "
                f"the arena x {ar.x_m}, y {ar.y_m} m with a {m} m margin",
                source,
            )
    if sc.followers and sc.formation.planned_separation == "check":
        d, pair, when = closest_pair([lead[:, :2], *refs], names, tau)
        if d < sc.formation.min_separation_m:
            raise ScenarioError(
                "followers",
                [f.name for f in sc.followers],
                f"references of {pair} come {d:.3f} m apart at t = {when:.1f} s of the formation phase, "
                f"closer than min_separation_m = {sc.formation.min_separation_m} m",
                source,
            )
    pads = sc.pads()
    for a in range(len(pads)):
        if not (ar.x_m[0] <= pads[a, 0] <= ar.x_m[1] and ar.y_m[0] <= pads[a, 1] <= ar.y_m[1]):
            raise ScenarioError(f"{names[a]}.pad_m", pads[a].tolist(), "must be inside the arena", source)
        for b in range(a + 1, len(pads)):
            d = float(np.hypot(*(pads[a] - pads[b])))
            if d < sc.formation.min_separation_m:
                raise ScenarioError(
                    f"{names[b]}.pad_m",
                    pads[b].tolist(),
                    f"is {d:.2f} m from {names[a]}'s pad; pads must be at least "
                    f"formation.min_separation_m = {sc.formation.min_separation_m} m apart",
                    source,
                )


def _check_att_delay(sc: Scenario, source: str) -> None:
    """``autopilot.att_delay_s`` fits the onboard ring of setpoints at ``rates.autopilot_hz``:
    at most ``ATT_DELAY_TICKS - 1`` autopilot periods (0.51 s at the default 500 Hz)."""
    from .vehicle.autopilot import ATT_DELAY_TICKS

    delay, hz = sc.autopilot.att_delay_s, sc.rates.autopilot_hz
    if round(delay * hz) > ATT_DELAY_TICKS - 1:
        raise ScenarioError(
            "autopilot.att_delay_s",
            delay,
            f"at most {ATT_DELAY_TICKS - 1} autopilot periods, {(ATT_DELAY_TICKS - 1) / hz:.3g} s at "
            f"rates.autopilot_hz = {hz:g} (the onboard ring of setpoints)",
            source,
        )


def _check_formation(sc: Scenario, source: str) -> None:
    """The formation's keys agree with its geometry: eq 14 needs every follower's angle and
    distance; offsets need every follower's offset (its own ``offset_m`` or the shape's),
    and shape changes in order, apart, within the formation phase and with the right count."""
    fo = sc.formation
    n = len(sc.followers)
    if fo.geometry not in OFFSET_GEOMETRIES:
        for k, f in enumerate(sc.followers):
            for key in ("angle_deg", "distance_m"):
                if getattr(f, key) is None:
                    raise ScenarioError(
                        f"followers[{k}].{key}",
                        None,
                        f"is required by formation.geometry = {fo.geometry!r}",
                        source,
                    )
            if f.offset_m is not None:
                raise ScenarioError(
                    f"followers[{k}].offset_m",
                    list(f.offset_m),
                    "needs formation.geometry = 'heading' or 'world' (eq 14 places followers by "
                    "angle_deg and distance_m)",
                    source,
                )
        for key, value in (("shape", fo.shape), ("changes", fo.changes or None)):
            if value is not None:
                raise ScenarioError(
                    f"formation.{key}", value if key == "shape" else len(fo.changes),
                    "needs formation.geometry = 'heading' or 'world'", source,
                )  # fmt: skip
        return
    for k, f in enumerate(sc.followers):
        for key in ("angle_deg", "distance_m"):
            if getattr(f, key) is not None:
                raise ScenarioError(
                    f"followers[{k}].{key}",
                    getattr(f, key),
                    f"is used by geometries 'atan2' and 'paper' only; with {fo.geometry!r} give offset_m "
                    "or formation.shape",
                    source,
                )
        if f.offset_m is None and fo.shape is None:
            raise ScenarioError(
                f"followers[{k}].offset_m",
                None,
                f"is required by formation.geometry = {fo.geometry!r} unless formation.shape is set "
                f"({', '.join(SHAPE_NAMES)})",
                source,
            )
    if len(fo.changes) > MAX_SHAPES - 1:
        raise ScenarioError("formation.changes", len(fo.changes), f"at most {MAX_SHAPES - 1} changes", source)
    prev_end = 0.0
    for c, ch in enumerate(fo.changes):
        key = f"formation.changes[{c}]"
        if (ch.shape is None) == (ch.offsets_m is None):
            raise ScenarioError(
                key, ch.model_dump(exclude_none=True), "needs exactly one of shape and offsets_m", source
            )
        if ch.offsets_m is not None and len(ch.offsets_m) != n:
            raise ScenarioError(
                f"{key}.offsets_m", len(ch.offsets_m), f"needs one [dx, dy] per follower ({n})", source
            )
        if ch.t_s < prev_end:
            raise ScenarioError(
                f"{key}.t_s",
                ch.t_s,
                f"must be at or after {prev_end:g} s (the previous change's end: changes are in order and "
                "do not overlap)",
                source,
            )
        prev_end = ch.t_s + ch.transition_s
        if prev_end > sc.duration_s:
            raise ScenarioError(
                f"{key}.transition_s",
                ch.transition_s,
                f"ends at {prev_end:g} s, after the formation phase (duration_s = {sc.duration_s:g} s)",
                source,
            )


def load_scenario(name_or_path: str | Path = "paper") -> Scenario:
    """Load a scenario from a TOML path or a shipped name (``paper``, ``three_followers``...).

    Raises:
        ScenarioError: unknown name, unreadable file, bad TOML or an invalid value.
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(
                "SCENARIO",
                str(name_or_path),
                f"no such file; shipped scenarios: {', '.join(shipped_scenarios())}",
                "formflight",
            )
        text, source = p.read_text(), str(p)
    else:
        names = shipped_scenarios()
        if str(name_or_path) not in names:
            raise ScenarioError(
                "SCENARIO",
                str(name_or_path),
                f"not a file or shipped scenario; shipped: {', '.join(names)}",
                "formflight",
            )
        text = resources.files("formflight").joinpath(SHIPPED_DIR, f"{name_or_path}.toml").read_text()
        source = f"{name_or_path}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("(file)", source, f"is not valid TOML: {exc}", source) from None
    if p.is_file():
        _law_beside(data, p.parent)
    return scenario_from_dict(data, source)


def _law_beside(data: dict, folder: Path) -> None:
    """A scenario file's ``control.law = "file.py:function"`` with a relative path names a
    file beside the scenario (as a sweep spec's scenario does): made absolute here, so that
    the run's metadata, a sweep's workers and the station all find the same file."""
    control = data.get("control")
    law = control.get("law") if isinstance(control, dict) else None
    if isinstance(control, dict) and isinstance(law, str):
        where, sep, name = law.rpartition(":")
        if sep and where.endswith(".py") and not Path(where).expanduser().is_absolute():
            control["law"] = f"{(folder / where).resolve()}:{name}"


def set_dotted(data: dict, key: str, value: Any) -> None:
    """Set ``data["a"]["b"] = value`` for ``key = "a.b"``; ``followers[1].angle_deg`` indexes
    lists. Missing tables are created."""
    parts = key.split(".")
    cur: Any = data
    for i, part in enumerate(parts):
        idx = None
        if part.endswith("]") and "[" in part:
            part, idx_s = part[:-1].split("[")
            idx = int(idx_s)
        last = i == len(parts) - 1
        if idx is not None:
            lst = cur.setdefault(part, [])
            while len(lst) <= idx:
                lst.append({})
            if last:
                lst[idx] = value
            else:
                cur = lst[idx]
        elif last:
            cur[part] = value
        else:
            cur = cur.setdefault(part, {})


def with_overrides(sc: Scenario, overrides: dict[str, Any], source: str = "override") -> Scenario:
    """A copy of ``sc`` with dotted-key overrides applied and the result re-validated."""
    data = sc.model_dump(mode="python", exclude_none=True)
    for key, value in overrides.items():
        set_dotted(data, key, value)
    return scenario_from_dict(data, source)


def read_overlay(path: str | Path) -> dict[str, Any]:
    """An overlay file (TOML): tables of scenario keys to merge over a scenario, e.g. the
    ``[autopilot]`` and ``[vehicle]`` / ``[vehicles.NAME]`` tables ``formflight identify``
    writes. Any scenario key may appear (``name`` is kept from the scenario).

    Raises:
        ScenarioError: no such file, not valid TOML, or empty, naming the file.
    """
    p = Path(path)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "no such file"
        raise ScenarioError(
            "--overlay", str(path), f"{what}; an overlay is a TOML file of scenario tables", "formflight"
        )
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError("(file)", str(path), f"is not valid TOML: {exc}", str(path)) from None
    if not data:
        raise ScenarioError("(file)", str(path), "is empty; an overlay holds scenario tables", str(path))
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> None:
    """Merge ``over`` into ``base`` in place: tables key by key, anything else replaced."""
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


def with_overlays(sc: Scenario, paths: list[str] | list[Path]) -> Scenario:
    """A copy of ``sc`` with each overlay file (:func:`read_overlay`) merged over it in
    order (tables key by key, so a later file wins), each result validated: a bad key or
    value is reported naming the overlay file, the key, the value and what is allowed."""
    for path in paths:
        data = sc.model_dump(mode="python", exclude_none=True)
        _merge(data, read_overlay(path))
        data["name"] = sc.name
        sc = scenario_from_dict(data, str(path))
    return sc
