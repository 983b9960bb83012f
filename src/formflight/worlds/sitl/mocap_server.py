"""The simulated lab's motion capture: the vehicles' true poses, with the scenario's mocap
noise, occlusions and latency (``[mocap]``), served over NatNet as an OptiTrack Motive
server would (:class:`formflight.interfaces.mocap.natnet.NatNetServer`)."""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from ...errors import UserError
from ...interfaces.mocap.natnet import NatNetServer
from ...interfaces.mocap.simulated import MN
from ...vehicle.dynamics import X

if TYPE_CHECKING:
    from ...scenario import Scenario
    from .faults import FaultInjector


class MocapServer:
    """Captures frames of every body at the scenario's mocap rate and sends each once its
    latency has passed. ``rng`` draws the noise and occlusions (shared with the fault
    injector, so one seed fixes a whole lab session)."""

    def __init__(
        self, sc: Scenario, names: list[str], host: str, port: int, rng: np.random.Generator
    ) -> None:
        self.sc = sc
        self.names = names
        self.rng = rng
        try:
            self.natnet = NatNetServer(
                names, host=host, command_port=port, data_port=port + 1 if port else None
            )
        except OSError as exc:
            raise UserError(f"--mocap-port: cannot listen on {host}:{port} ({exc})") from None
        self.queue: deque = deque()  # (release time [s], poses) of captured frames
        self.occluded = np.zeros(len(names), dtype=int)  # frames each body stays occluded
        self.rate_hz = sc.mocap.rate_hz or sc.rates.mocap_hz
        self.stale_frames = 0  # frames dropped as stale after a stall of this process
        self.frames_sent = 0  # frames sent over NatNet in total (a lockstep reply carries it)

    def capture(self, x: np.ndarray, t: float, faults: FaultInjector) -> None:
        """Capture a frame of the true states ``x`` (N, X.SIZE) at lab time ``t`` [s]:
        position noise ``mocap.noise_m`` [m], occlusion bursts at ``mocap.dropout_rate_per_s``
        of mean length ``mocap.dropout_mean_s``, the faults' corruptions; released
        ``mocap.latency_s`` later."""
        m = self.sc.mocap
        noise = self.rng.standard_normal((len(self.names), MN.SIZE))  # the simulator's draw (MN)
        poses = []
        for i, name in enumerate(self.names):
            if self.occluded[i] > 0:
                self.occluded[i] -= 1
            elif self.rng.random() < m.dropout_rate_per_s / self.sc.rates.mocap_hz:
                self.occluded[i] = max(1, int(math.ceil(self.rng.exponential(m.dropout_mean_s) * 200)))
            p = x[i, X.P : X.P + 3] + noise[i, MN.P : MN.P + 3] * m.noise_m
            p, q, tracked = faults.mocap_pose(name, t, p, x[i, X.Q : X.Q + 4])
            poses.append((tuple(p), tuple(q), self.occluded[i] == 0 and tracked))
        self.queue.append((t + m.latency_s, poses))
        self.release(t)

    def next_release(self) -> float:
        """When the next captured frame is due [s, lab time] (inf: none queued)."""
        return self.queue[0][0] if self.queue else math.inf

    def release(self, t: float) -> None:
        """Send every captured frame whose latency has passed (checked every loop pass, so
        frames leave one period apart, as a real system's do, not in bursts). A frame due
        more than 1.5 periods ago while a newer capture is queued (this process was not
        scheduled, and skipped the captures in between) is dropped: sent now, a moment
        before the fresh one, it would put 0.1 s of motion between two frames 5 ms apart,
        which no mocap system does (it would have sent every frame, or none)."""
        late = 1.5 / self.rate_hz
        # (1 ns of slack: a frame due at t by the schedule's arithmetic is not held back a
        # pass by a rounding error, which in lockstep would add a period of latency)
        while self.queue and self.queue[0][0] <= t + 1e-9:
            ts, ps = self.queue.popleft()
            if t - ts > late and self.queue:
                self.stale_frames += 1
                continue
            self.natnet.send_frame(ps, ts)
            self.frames_sent += 1

    @property
    def command_port(self) -> int:
        """The NatNet command port the server listens on."""
        return int(self.natnet.command_port)

    def close(self) -> None:
        self.natnet.close()
