"""Vehicle parameters (Table I plus documented assumptions), the eq-5 mixer and motors.

Frames: body x forward, y left, z up (FLU). Motor layout ("plus" configuration, read off
eq 5): motor 1 at +x (front), motor 2 at -x (back), motor 3 at +y (left), motor 4 at -y
(right). Motors 3 and 4 spin so that their reaction torque is +z, motors 1 and 2 the other
way, which gives eq 5's yaw row U4 = M3 - M1 + M4 - M2 with M_i = k_m F_i.

The motor model is a first-order lag on each rotor's thrust (not on rotor speed): the
attitude loop commands thrusts, and the rotor follows with time constant ``motor_tau_s``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .._jit import inline_kernel, kernel
from ..layout import layout

#: one vehicle's physical parameters: row of an (N, VP.SIZE) float64 array
# fmt: off
VP = layout(
    "VPLayout",
    "vehicle parameters",
    [
        ("MASS", 1), ("G", 1), ("L", 1),  # [kg], [m/s^2], arm [m]
        ("JXX", 1), ("JYY", 1), ("JZZ", 1),  # inertia [kg m^2]
        ("KM", 1),  # yaw reaction torque per newton of thrust [m]
        ("TAU", 1),  # motor time constant [s]
        ("FMIN", 1), ("FMAX", 1),  # per-motor thrust limits [N]
        ("DRAG_XY", 1), ("DRAG_Z", 1),  # linear drag [N/(m/s)]
        ("FD", 3),  # constant disturbance force [N; world]
        ("TD", 3),  # constant disturbance torque [N m; body]
    ],
)
# fmt: on


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one quadrotor.

    Table I of the paper gives mass, gravity, arm length and inertia. Everything else is not
    in the paper and is a documented assumption (see ``ASSUMPTIONS``). The values have one
    source, the scenario's ``[vehicle]`` table (``formflight.scenario.VehicleModel``, whose
    defaults are the numbers quoted here); build one with ``VehicleModel().params()``.

    Attributes:
        mass_kg: m [kg] (Table I: 0.79).
        gravity_m_s2: g [m/s^2] (Table I: 9.794, the local gravity of the paper's lab).
        arm_m: L, motor centre to geometric centre [m] (Table I: 150 mm).
        jxx, jyy, jzz: principal inertia [kg m^2] (Table I).
        thrust_to_weight: total maximum thrust over weight [-] (assumption: 2.0).
        min_thrust_frac: idle thrust per motor as a fraction of its maximum (assumption).
        yaw_moment_m: k_m, propeller reaction torque per newton of thrust [m] (assumption).
        thrust_coeff: k_f, thrust per squared rotor speed [N/(rad/s)^2] (assumption; only
            used to report rotor speeds, the model lags thrust directly).
        motor_tau_s: first-order motor time constant [s] (assumption: 0.02 s, the fast end
            of the 20-40 ms range for 8-10 inch props on 2-4S).
        drag_xy, drag_z: linear translational drag [N/(m/s)] (assumption).
        max_speed_m_s: Table I's 12 m/s, used as a plausibility bound, not a dynamic limit.
        disturbance_force_n: constant force in the world frame [N], shape (3,): the paper's
            asymmetric DIY airframes and mis-calibrated ESCs, which its integral term removes.
        disturbance_torque_nm: constant torque in the body frame [N m], shape (3,).
    """

    mass_kg: float
    gravity_m_s2: float
    arm_m: float
    jxx: float
    jyy: float
    jzz: float
    thrust_to_weight: float
    min_thrust_frac: float
    yaw_moment_m: float
    thrust_coeff: float
    motor_tau_s: float
    drag_xy: float
    drag_z: float
    max_speed_m_s: float
    disturbance_force_n: tuple[float, float, float]
    disturbance_torque_nm: tuple[float, float, float]

    @property
    def max_motor_thrust_n(self) -> float:
        """Per-motor maximum thrust [N]: thrust_to_weight * m g / 4."""
        return self.thrust_to_weight * self.mass_kg * self.gravity_m_s2 / 4.0

    @property
    def hover_thrust_n(self) -> float:
        """Total thrust that balances gravity [N]: m g."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def max_rotor_speed_rad_s(self) -> float:
        """Rotor speed at maximum thrust [rad/s], from k_f (reporting only)."""
        return math.sqrt(self.max_motor_thrust_n / self.thrust_coeff)

    def as_dict(self) -> dict:
        """Plain dict of the parameters (for logs and metrics)."""
        return asdict(self)


#: Where each value that is not in Table I comes from.
ASSUMPTIONS: dict[str, str] = {
    "thrust_to_weight": "2.0: a typical hobby quadrotor of 0.8 kg on 2212 motors and 10 inch props; "
    "INTERFACES/CONTROL ask for about 2.",
    "min_thrust_frac": "0.02: ESC idle; keeps the mixer's lower bound above zero while armed.",
    "yaw_moment_m": "0.016 m: torque/thrust ratio of 10 inch props (k_m/k_f, typically 0.01-0.02 m).",
    "thrust_coeff": "1.1e-5 N/(rad/s)^2: 10x4.5 prop; gives ~590 rad/s at max thrust.",
    "motor_tau_s": "0.02 s: fast end of the 20-40 ms range measured for hobby motors.",
    "drag_xy": "0.10 N/(m/s): linear drag; at the paper's 0.5 m/s it is 0.05 N, i.e. small.",
    "drag_z": "0.15 N/(m/s): vertical drag, a little larger than horizontal.",
    "disturbance": "zero by default; scenarios set constant offsets (asymmetric airframe) and gusts.",
}


def pack_vehicles(params: tuple[VehicleParams, ...] | list[VehicleParams]) -> np.ndarray:
    """Pack vehicle parameters into the (N, VP.SIZE) float64 layout the kernels read."""
    out = np.zeros((len(params), VP.SIZE))
    for i, p in enumerate(params):
        fmax = p.max_motor_thrust_n
        VP.pack(
            out[i],
            MASS=p.mass_kg,
            G=p.gravity_m_s2,
            L=p.arm_m,
            JXX=p.jxx,
            JYY=p.jyy,
            JZZ=p.jzz,
            KM=p.yaw_moment_m,
            TAU=p.motor_tau_s,
            FMIN=p.min_thrust_frac * fmax,
            FMAX=fmax,
            DRAG_XY=p.drag_xy,
            DRAG_Z=p.drag_z,
            FD=p.disturbance_force_n,
            TD=p.disturbance_torque_nm,
        )
    return out


@inline_kernel
def mix(
    f1: float, f2: float, f3: float, f4: float, arm: float, km: float
) -> tuple[float, float, float, float]:
    """Eq 5: motor thrusts [N] -> (U1 [N], U2, U3, U4 [N m]).

    U1 = F1+F2+F3+F4, U2 = (F3-F4) L (roll), U3 = (F2-F1) L (pitch), U4 = M3-M1+M4-M2 with
    M_i = k_m F_i (yaw). Body frame FLU.
    """
    return (
        f1 + f2 + f3 + f4,
        (f3 - f4) * arm,
        (f2 - f1) * arm,
        km * (f3 + f4 - f1 - f2),
    )


@inline_kernel
def allocate(
    u1: float, u2: float, u3: float, u4: float, arm: float, km: float, fmin: float, fmax: float
) -> tuple[float, float, float, float]:
    """Inverse of eq 5 with motor saturation: (U1, U2, U3, U4) -> (F1, F2, F3, F4) [N].

    Unsaturated, it is the exact inverse of :func:`mix`. When the request does not fit in
    [fmin, fmax] per motor, priorities are: roll/pitch torque first (scaled down only if the
    differential alone does not fit), then collective thrust (shifted to fit), then yaw
    (limited to the headroom left). This keeps the vehicle upright when thrust saturates.
    """
    span = fmax - fmin
    # roll / pitch differentials (per pair, +/-)
    dr = u2 / (2.0 * arm)  # F3 = c34 + dr, F4 = c34 - dr
    dp = u3 / (2.0 * arm)  # F2 = c12 + dp, F1 = c12 - dp
    dy = u4 / (4.0 * km)  # F3,F4 += dy ; F1,F2 -= dy
    c = 0.25 * u1
    f1 = c - dp - dy
    f2 = c + dp - dy
    f3 = c + dr + dy
    f4 = c - dr + dy
    if min(f1, f2, f3, f4) >= fmin and max(f1, f2, f3, f4) <= fmax:
        return f1, f2, f3, f4  # feasible: the exact inverse of eq 5
    half = 0.5 * span
    big = max(abs(dr), abs(dp))
    if big > half:
        s = half / big
        dr *= s
        dp *= s
    # collective: fit the roll/pitch spread
    lo = c - max(abs(dr), abs(dp))
    hi = c + max(abs(dr), abs(dp))
    if lo < fmin:
        c += fmin - lo
    elif hi > fmax:
        c -= hi - fmax
    # yaw: headroom for +dy on 3,4 and -dy on 1,2
    hi34 = c + abs(dr)
    lo34 = c - abs(dr)
    hi12 = c + abs(dp)
    lo12 = c - abs(dp)
    if dy > 0.0:
        dy = min(dy, fmax - hi34, lo12 - fmin)
        dy = max(dy, 0.0)
    else:
        dy = max(dy, fmin - lo34, hi12 - fmax)
        dy = min(dy, 0.0)
    f1 = c - dp - dy
    f2 = c + dp - dy
    f3 = c + dr + dy
    f4 = c - dr + dy
    return (
        min(max(f1, fmin), fmax),
        min(max(f2, fmin), fmax),
        min(max(f3, fmin), fmax),
        min(max(f4, fmin), fmax),
    )


@kernel
def motor_lag_factor(h: float, tau: float) -> float:
    """Exact discretisation of dF/dt = (F_cmd - F)/tau over a step h [s]: 1 - exp(-h/tau)."""
    if tau <= 0.0:
        return 1.0
    return 1.0 - math.exp(-h / tau)
