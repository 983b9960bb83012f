"""The software-in-the-loop lab: simulated vehicles in real time that speak MAVLink 2 on
loopback as PX4 or ArduCopter does, and a NatNet mocap server that serves their poses with
the simulated Vicon's noise, latency and occlusions.

Each vehicle is one UDP endpoint (``udp:127.0.0.1:PORT`` for ``formflight fly``; with
``px4_ports`` PX4 SITL's layout, the station listening with ``udpin:``), or with ``--serial``
one serial pseudo-terminal (``serial:/dev/pts/N:57600``): HEARTBEAT (1 Hz), COMMAND_LONG
arm/disarm (400, force-disarm with 21196), set mode (176: PX4 OFFBOARD = 6, ArduPilot
GUIDED = 4 / GUIDED_NOGPS = 20), land (21), terminate (185), take-off (22), with
COMMAND_ACK and STATUSTEXT reasons; SET_ATTITUDE_TARGET (quaternion + thrust) and
SET_POSITION_TARGET_LOCAL_NED (position; velocity/acceleration fed forward);
VISION_POSITION_ESTIMATE; PARAM_REQUEST_READ; telemetry as each firmware streams it
(:data:`DEFAULT_STREAMS`), changed by MAV_CMD_SET_MESSAGE_INTERVAL (511) and, on ArduPilot,
REQUEST_DATA_STREAM. On UDP a vehicle answers the last sender of valid MAVLink.

The parts: the lab's loop (:mod:`.lab`, on the wall clock or in lockstep with one station:
:mod:`.lockstep`), the firmware each vehicle runs (what both share: its MAVLink in
:mod:`.firmware`, its on-board behaviour in :mod:`.onboard`; :mod:`.px4` and
:mod:`.ardupilot`, what differs), the faults it injects (:mod:`.faults`), the mocap server
(:mod:`.mocap_server`) and the vehicles' endpoints (:mod:`.endpoints`). What each firmware
does, and the source file it is taken from, is in the methods that do it and tabled in
docs/lab-guide.md ("What formflight sitl takes from each firmware"): OFFBOARD refused without
a setpoint stream; GUIDED_NOGPS ignoring position targets; GUIDED ignoring them on the floor
until a take-off command; thrust as a climb rate unless GUID_OPTIONS bit 3; the firmware's
default attitude gain (MC_ROLL_P, ATC_ANG_RLL_P) in the onboard loop; arming refused on a
vision-only estimator without vision; disarm refused until landed; ArduPilot's auto-disarm;
setpoint-loss and GCS failsafes as their parameters say (RTL climbing to its altitude); a
blind landing without vision.

Physics and the onboard attitude loop are formflight's (``loop.advance_vehicles``), locked to
the wall clock, or with ``lockstep=True`` (``sitl --lockstep``) stepped in simulated time as
one ground station asks (``fly --clock lockstep://HOST:PORT``, :mod:`formflight.clock`).
"""

from .faults import FAULTS, Fault, parse_fault
from .lab import SitlLab
from .vehicle import SitlVehicle

__all__ = ["FAULTS", "Fault", "SitlLab", "SitlVehicle", "parse_fault"]
