"""Helpers shared by the benchmark scripts: machine description, JSON output, N-vehicle scenarios."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

from formflight.scenario import Scenario, load_scenario, with_overrides

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d"),
    }


def write_json(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    p = RESULTS / f"{name}.json"
    p.write_text(json.dumps({"machine": machine(), **payload}, indent=2))
    return p


def ring_scenario(n_vehicles: int, duration_s: float = 60.0) -> Scenario:
    """Leader plus n-1 followers evenly spaced on a circle (radius 2 m for many vehicles)."""
    base = load_scenario("paper")
    radius = 1.0 if n_vehicles <= 4 else 2.0
    followers = [
        {"name": f"follower{k}", "angle_deg": 360.0 * k / n_vehicles, "distance_m": radius}
        for k in range(1, n_vehicles)
    ]
    return with_overrides(
        base,
        {
            "duration_s": duration_s,
            "followers": followers,
            "leader.path.radius_m": radius,
            "formation.min_separation_m": min(0.8, 0.8 * 2 * 3.1416 * radius / n_vehicles),
        },
    )


def table(rows: list[dict], cols: list[str]) -> str:
    """A plain text table."""
    w = [max(len(c), *(len(f"{r[c]}") for r in rows)) for c in cols]
    out = ["  ".join(c.rjust(wi) for c, wi in zip(cols, w, strict=True))]
    out += ["  ".join(f"{r[c]}".rjust(wi) for c, wi in zip(cols, w, strict=True)) for r in rows]
    return "\n".join(out)
