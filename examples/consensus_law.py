"""A formation law of your own: consensus on the formation errors.

Each follower i flies to its reference (the station's, for its geometry: eq 14', an offset,
a shape change) with a PD law, and also agrees with the other followers on their errors::

    e_i = p_i - r_i,   a_i = r''_i - kp e_i - kd e_i' - kc sum_j (e_i - e_j) - kcv sum_j (e_i' - e_j')

so that a disturbance that pushes one follower off its place pulls the others along with it
and the shape stays rigid, at the price of each follower's own error (consensus-based
formation control: Ren and Beard, "Distributed Consensus in Multi-vehicle Cooperative
Control", 2008, ch. 5). ``kp``, ``kd`` and the height gains are the scenario's own
(``control.kp``, ``control.kd``, ``control.kp_z``, ``control.kd_z``).

Use it from a scenario (or ``--`` nothing else changes: simulate, compare, sweep, fly)::

    [control]
    law = "examples/consensus_law.py:consensus"
"""

from formflight.ground.control import ROLE_LEADER
from formflight.ground.law import CH, CP, CS, formation_law

KC = 1.5  # consensus gain on the errors [1/s^2]
KCV = 0.5  # ... and on their rates [1/s]


@formation_law
def consensus(cs, cp, i, t, dt):
    """Follower i's acceleration [m/s^2; world] (the contract: formflight.ground.law)."""
    n = cs.shape[0]
    ex = cs[i, CS.OWN + CH.P] - cs[i, CS.R]
    ey = cs[i, CS.OWN + CH.P + 1] - cs[i, CS.R + 1]
    ez = cs[i, CS.OWN + CH.P + 2] - cs[i, CS.R + 2]
    vx = cs[i, CS.OWN + CH.OUT1] - cs[i, CS.RV]
    vy = cs[i, CS.OWN + CH.OUT1 + 1] - cs[i, CS.RV + 1]
    vz = cs[i, CS.OWN + CH.OUT1 + 2] - cs[i, CS.RV + 2]
    cx = cy = cvx = cvy = 0.0
    for j in range(n):
        if j == i or int(cp[j, CP.ROLE]) == ROLE_LEADER:
            continue
        cx += ex - (cs[j, CS.OWN + CH.P] - cs[j, CS.R])
        cy += ey - (cs[j, CS.OWN + CH.P + 1] - cs[j, CS.R + 1])
        cvx += vx - (cs[j, CS.OWN + CH.OUT1] - cs[j, CS.RV])
        cvy += vy - (cs[j, CS.OWN + CH.OUT1 + 1] - cs[j, CS.RV + 1])
    kp, kd = cp[i, CP.KP], cp[i, CP.KD]
    ax = cs[i, CS.RA] - kp * ex - kd * vx - KC * cx - KCV * cvx
    ay = cs[i, CS.RA + 1] - kp * ey - kd * vy - KC * cy - KCV * cvy
    az = cs[i, CS.RA + 2] - cp[i, CP.KPZ] * ez - cp[i, CP.KDZ] * vz
    return ax, ay, az
