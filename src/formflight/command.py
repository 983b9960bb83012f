"""The attitude command: the record the ground station's law writes for each vehicle
(:data:`formflight.ground.mission.CS` field ``CMD``), the radio carries
(:data:`formflight.interfaces.link.simulated.LR` field ``CMD``) and the onboard autopilot
flies. One declaration, so the three agree by
construction."""

from __future__ import annotations

from .layout import layout

#: attitude quaternion w, x, y, z (body -> world), collective thrust [N], armed (1/0)
CMD = layout("CMDLayout", "attitude command", [("Q", 4), ("THRUST", 1), ("ARMED", 1)])
