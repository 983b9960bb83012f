"""Simulation: a validated scenario becomes a :class:`~formflight.worlds.loop.World` with its
randomness drawn (mocap noise and occlusions, radio loss, gusts: one seed, independent
streams), runs to the end of its landing on the compiled loop (:mod:`formflight.worlds.loop`), and
comes back as a :class:`~formflight.log.FlightLog`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..events import EV_PHASE, EV_SAFETY, EVENT_NAMES
from ..ground.law import load_law
from ..ground.mission import PHASE_NAMES
from ..ground.safety import RULE_NAMES
from ..interfaces.link.simulated import generate_loss
from ..interfaces.link.simulated import ring_size as link_ring
from ..interfaces.mocap.simulated import generate_noise
from ..interfaces.mocap.simulated import ring_size as mocap_ring
from ..log import FlightLog
from ..precompile import begin
from .loop import World, new_world, timed_advance
from .packing import RunInfo, run_info, run_meta, setup
from .state import CLK, GP, GU, new_state, world_params

if TYPE_CHECKING:
    from ..scenario import Disturbance, Scenario


def _gust_events(d: Disturbance, t_end: float, rng: np.random.Generator, max_events: int) -> np.ndarray:
    """1-cosine gust events (max_events, GU.SIZE) for one vehicle: Poisson arrivals,
    horizontal direction uniform, peak force ``gust_peak_n``; never overlapping."""
    out = np.zeros((max_events, GU.SIZE))
    out[:, GU.T0] = np.inf
    if d.gust_rate_per_s <= 0.0 or d.gust_peak_n <= 0.0:
        return out
    t, k = 0.0, 0
    while k < max_events:
        t += rng.exponential(1.0 / d.gust_rate_per_s)
        if t >= t_end:
            break
        ang = rng.uniform(0.0, 2.0 * math.pi)
        GU.pack(
            out[k],
            T0=t,
            DURATION=d.gust_duration_s,
            F=(d.gust_peak_n * math.cos(ang), d.gust_peak_n * math.sin(ang), 0.0),
        )
        t += d.gust_duration_s
        k += 1
    return out


def build_world(
    sc: Scenario, seed: int | None = None, log_hz: float | None = None, reuse_log: bool = False
) -> tuple[World, RunInfo]:
    """Turn a validated scenario into a :class:`World` ready to :meth:`World.advance`.
    ``reuse_log``: the world's log is this thread's scratch log (see
    :func:`formflight.worlds.loop.new_world`), for a run whose log is not kept.

    Randomness: one ``SeedSequence(seed)`` spawns independent streams for mocap noise,
    occlusions, link loss and gusts, so a change to one (say, the link) leaves the others'
    draws identical, and every variant of a study sees the same noise for the same seed.
    """

    begin()  # on a cold cache, a helper process starts compiling the loop's kernels
    seed = sc.seed if seed is None else int(seed)
    st = setup(sc)
    names, n = st.names, len(st.names)
    t_end = st.t_end
    mcfg = sc.mocap.config(sc.rates.mocap_hz)
    lcfg = sc.link.config()
    ss = np.random.SeedSequence(seed)
    s_mocap, s_link, s_gust = (np.random.default_rng(s) for s in ss.spawn(3))
    n_frames = int(math.ceil(t_end * mcfg.rate_hz)) + 2
    mnoise, mmiss = generate_noise(mcfg, n_frames, n, s_mocap)
    lloss = generate_loss(lcfg, int(math.ceil(t_end * lcfg.rate_hz)) + 2, n, s_link)
    max_g = 1 + int(
        max([d.gust_rate_per_s for d in [sc.disturbance, *sc.disturbances.values()]]) * t_end * 2 + 8
    )
    gusts = np.stack(
        [_gust_events(sc.disturbances.get(name, sc.disturbance), t_end, s_gust, max_g) for name in names]
    )
    gp = world_params(
        sc,
        st,
        mocap_hz=mcfg.rate_hz,
        control_hz=sc.rates.control_hz,
        mocap_latency_s=mcfg.latency_s,
        link_hz=lcfg.rate_hz,
        link_latency_s=lcfg.latency_s,
        log_hz=log_hz or sc.rates.log_hz,
    )
    log_len = int(math.ceil(t_end * gp[GP.FLOG])) + 2
    world = new_world(
        new_state(st, link_ring=link_ring(lcfg), gusts=gusts),
        vp=st.vp,
        cp=st.cp,
        op=st.op,
        gp=gp,
        mp=st.mp,
        tp=sc.pack_path(),
        sf=st.sf,
        mnoise=mnoise,
        mmiss=mmiss,
        lloss=lloss,
        mocap_ring=mocap_ring(mcfg, sc.rates.control_hz),
        log_len=log_len,
        law=load_law(sc.control.law) if sc.control.law else None,
        reuse_log=reuse_log,
    )
    info = run_info(sc, st, seed)
    return world, info


@dataclass
class SimResult:
    """A finished run: its log, info, timing and the world's final arrays.

    ``wall_s`` is the compiled loop alone; ``prepare_s`` the one-off compile (or cache load)
    before it."""

    log: FlightLog
    info: RunInfo
    prepare_s: float  # compiling or loading the compiled loop (not in wall_s)
    wall_s: float
    sim_s: float
    physics_steps: int
    world: World

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the compiled loop."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


def events_of(world: World, names: list[str]) -> list[tuple[float, str, str, float | str]]:
    """The world's event table as (t, vehicle, event name, value) rows."""
    out = []
    for k in range(min(int(world.evn[0]), world.ev.shape[0])):
        t, v, code, val = world.ev[k]
        code = int(code)
        name = EVENT_NAMES.get(code, str(code))
        value: float | str = val
        if code == EV_PHASE:
            value = PHASE_NAMES[int(val)]
        elif code == EV_SAFETY:
            value = RULE_NAMES[int(val)]
        out.append((float(t), names[int(v)], name, value))
    return out


def simulate(
    sc: Scenario,
    seed: int | None = None,
    *,
    log_hz: float | None = None,
    progress: Callable[[float, float], None] | None = None,
    chunk_s: float = 10.0,
) -> SimResult:
    """Run a scenario to the end of its landing.

    Args:
        sc: a validated :class:`~formflight.scenario.Scenario`.
        seed: overrides ``sc.seed``.
        log_hz: log decimation (default ``sc.rates.log_hz``).
        progress: optional callable(sim_time_done [s], sim_time_total [s]).
        chunk_s: simulated seconds per compiled call (progress granularity).

    Returns:
        :class:`SimResult`; ``wall_s`` counts only the compiled loop.
    """
    world, info = build_world(sc, seed, log_hz)
    # compile, or load the compiled code from the disk cache, outside the timed loop
    t0 = time.perf_counter()
    world.advance(0.0)
    prepare = time.perf_counter() - t0
    wall = 0.0
    t = 0.0
    while t < info.t_end - 1e-9:
        t = min(info.t_end, t + chunk_s)
        wall += timed_advance(world, t)
        if progress is not None:
            progress(t, info.t_end)
    log = log_of(world, info, sc)
    return SimResult(
        log=log,
        info=info,
        prepare_s=prepare,
        wall_s=wall,
        sim_s=info.t_end,
        physics_steps=int(world.clock[CLK.NPHYS]),
        world=world,
    )


def log_of(world: World, info: RunInfo, sc: Scenario) -> FlightLog:
    """The run's log as a :class:`~formflight.log.FlightLog` (views of the world's arrays)."""
    n = int(world.clock[CLK.NLOG])
    return FlightLog(
        names=info.names,
        t=world.log_t[:n],
        data=world.log[:n],
        events=events_of(world, info.names),
        # a simulation's own: the safety rules' onsets are in the events (formflight.ground.safety)
        meta={**run_meta(sc, info), "safety_in_simulation": sc.safety.in_simulation},
    )
