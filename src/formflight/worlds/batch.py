"""Many independent runs at once: different seeds, gains, noise, disturbances.

Each run is a (scenario, seed) pair; runs share nothing, so they are spread over threads
(the compiled loop releases the GIL). A run that raises, diverges (non-finite state) or
leaves the arena is returned with ``status = "failed"`` and its reason, never as an
exception, so a sweep goes on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..log import FlightLog
from ..scenario import Scenario
from ..studies.metrics import compute_metrics
from .loop import CLK
from .sim import build_world, log_of


@dataclass
class RunResult:
    """Outcome of one run of a batch.

    Attributes:
        index: position in the batch.
        seed: the seed used.
        status: "ok" or "failed".
        reason: why it failed ("" when ok).
        metrics: the metrics.json dict (``None`` if the run raised before finishing).
        wall_s: compiled-loop wall time [s]; total_s: build + loop + metrics [s].
        physics_steps: physics steps per vehicle; vehicles: N.
        log: the run's log when ``keep_logs`` was set.
    """

    index: int
    seed: int
    status: str
    reason: str = ""
    metrics: dict | None = None
    wall_s: float = 0.0
    total_s: float = 0.0
    physics_steps: int = 0
    vehicles: int = 0
    log: FlightLog | None = field(default=None, repr=False)


def run_one(
    sc: Scenario, seed: int, index: int = 0, keep_log: bool = False, log_hz: float | None = None
) -> RunResult:
    """Simulate one (scenario, seed) to the end and compute its metrics, catching failures."""
    t0 = time.perf_counter()
    try:
        # a log that is not kept goes on the thread's scratch log (nothing of it outlives
        # this call: the metrics are plain numbers)
        world, info = build_world(sc, seed, log_hz, reuse_log=not keep_log)
        t1 = time.perf_counter()
        world.advance(info.t_end)
        wall = time.perf_counter() - t1
        log = log_of(world, info, sc)
        metrics, status, reason = None, "ok", ""
        if not np.all(np.isfinite(world.x)):
            status, reason = "failed", "diverged: non-finite vehicle state"
        else:
            metrics = compute_metrics(log, wall, info.t_end)
            left = metrics["flight"]["left_arena"]
            if left:
                status = "failed"
                reason = "left the arena: " + ", ".join(f"{k} at {v:.1f} s" for k, v in left.items())
            elif not metrics["flight"]["all_landed_disarmed"]:
                status, reason = "failed", "did not end landed and disarmed"
        return RunResult(
            index,
            seed,
            status,
            reason,
            metrics,
            wall,
            time.perf_counter() - t0,
            int(world.clock[CLK.NPHYS]),
            len(info.names),
            log if keep_log else None,
        )
    except Exception as exc:  # a failed run is data for a study, not a crash
        return RunResult(
            index, seed, "failed", f"{type(exc).__name__}: {exc}", None, 0.0, time.perf_counter() - t0
        )


def simulate_batch(
    runs: Sequence[tuple[Scenario, int]],
    *,
    workers: int = 1,
    keep_logs: bool = False,
    log_hz: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[RunResult]:
    """Simulate many independent runs and return their results in input order.

    Args:
        runs: (scenario, seed) pairs; scenarios may differ in anything (gains, noise, ...).
        workers: threads; the compiled loop runs without the GIL, so 2 workers use 2 cores.
        keep_logs: keep each run's log (memory: about 70 kB per vehicle per simulated minute
            at 200 Hz); metrics are always computed.
        log_hz: log rate override (metrics need >= 40 Hz for the 1-20 Hz band).
        progress: callable(done, total) after each run.
    """
    results: list[RunResult | None] = [None] * len(runs)
    done = 0
    if workers <= 1:
        for k, (sc, seed) in enumerate(runs):
            results[k] = run_one(sc, seed, k, keep_logs, log_hz)
            done += 1
            if progress:
                progress(done, len(runs))
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(run_one, sc, seed, k, keep_logs, log_hz) for k, (sc, seed) in enumerate(runs)]
            for fut in futs:
                r = fut.result()
                results[r.index] = r
                done += 1
                if progress:
                    progress(done, len(runs))
    return results  # type: ignore[return-value]


def throughput(results: Sequence[RunResult], elapsed_s: float) -> dict[str, float]:
    """Vehicle-physics-steps per second: of the compiled loops alone, and end to end."""
    steps = sum(r.physics_steps * r.vehicles for r in results)
    loop = sum(r.wall_s for r in results)
    return {
        "vehicle_steps": float(steps),
        "loop_steps_per_s": steps / loop if loop > 0 else math.nan,
        "end_to_end_steps_per_s": steps / elapsed_s if elapsed_s > 0 else math.nan,
    }
