"""Side by side with RotorPy (pip install rotorpy) on the same flight: two quadrotors tracking
a 1 m circle at 1 m height for 20 s.

Usage: python benchmarks/bench_rotorpy.py [--rate 200]
RotorPy runs one Environment per vehicle (its standard API), each at ``--rate`` Hz with its
SE3 controller and mocap model; formflight runs its paper scenario (1 kHz physics, 200 Hz
Vicon with noise/latency/dropouts, 200 Hz formation control, radio, 500 Hz autopilot) with a
20 s formation phase, plus its take-off, join and landing. Each real-time factor is
simulated time / wall time of the simulation itself, best of 3. Writes
benchmarks/results/rotorpy.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json

from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.sim import build_world


def rotorpy_rtf(rate: float, t_final: float = 20.0) -> float:
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.environments import Environment
    from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    best = float("inf")
    omega = 0.5  # rad/s, as formflight's paper scenario
    for _ in range(3):
        wall = 0.0
        for phase in (0.0, np.pi / 2):  # two vehicles, a quarter orbit apart
            traj = ThreeDCircularTraj(
                center=np.array([0.0, 0.0, 1.0]),
                radius=np.array([1.0, 1.0, 0.0]),
                freq=np.array([omega / (2 * np.pi)] * 3),
            )
            x0 = {
                "x": np.array([np.cos(phase), np.sin(phase), 1.0]) * np.array([1, 1, 1]),
                "v": np.zeros(3),
                "q": np.array([0, 0, 0, 1.0]),
                "w": np.zeros(3),
                "wind": np.zeros(3),
                "rotor_speeds": np.ones(4) * 1788.53,
            }
            env = Environment(
                vehicle=Multirotor(quad_params, initial_state=x0),
                controller=SE3Control(quad_params),
                trajectory=traj,
                sim_rate=rate,
            )
            t0 = time.perf_counter()
            env.run(t_final=t_final, use_mocap=True, plot=False, animate_bool=False, verbose=False)
            wall += time.perf_counter() - t0
        best = min(best, wall)
    return t_final / best


def formflight_rtf() -> tuple[float, float]:
    sc = with_overrides(load_scenario("paper"), {"duration_s": 20.0, "settle_s": 5.0})
    build_world(sc, 0)[0].advance(1.0)  # compiled code from the cache
    best, t_end = float("inf"), 0.0
    for _ in range(3):
        world, info = build_world(sc, 1)
        t0 = time.perf_counter()
        world.advance(info.t_end)
        best = min(best, time.perf_counter() - t0)
        t_end = info.t_end
    return t_end / best, t_end


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rate", type=float, default=200.0, help="RotorPy sim rate [Hz]")
    args = ap.parse_args()
    ff, t_end = formflight_rtf()
    try:
        rp = rotorpy_rtf(args.rate)
    except ImportError as exc:
        print(f"RotorPy is not installed ({exc}); pip install rotorpy")
        sys.exit(1)
    print(f"{'simulator':12s} {'real-time factor':>18s}")
    print(f"{'RotorPy':12s} {rp:18.1f}   (2 vehicles, {args.rate:g} Hz, 20 s)")
    print(f"{'formflight':12s} {ff:18.1f}   (2 vehicles, full chain, {t_end:.1f} s incl. take-off/landing)")
    print(f"ratio formflight / RotorPy: {ff / rp:.0f}x")
    p = write_json(
        "rotorpy", {"rotorpy_rtf": rp, "rotorpy_rate_hz": args.rate, "formflight_rtf": ff, "ratio": ff / rp}
    )
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
