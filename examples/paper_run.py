"""The paper's experiment in a few lines of Python (the same run as `formflight simulate`)."""

from pathlib import Path

from formflight.scenario import load_scenario
from formflight.studies.metrics import compute_metrics
from formflight.studies.plots import paper_figures
from formflight.worlds.sim import simulate

scenario = load_scenario("paper")  # or a path to your own TOML file
result = simulate(scenario, seed=1)
metrics = compute_metrics(result.log, result.wall_s, result.sim_s)
print(
    f"formation RMS error {metrics['formation']['rms_error_m'] * 100:.1f} cm, "
    f"leader circle radius {metrics['circles']['leader']['radius_m']:.3f} m, "
    f"real-time factor {metrics['timing']['real_time_factor']:.0f}x"
)

x = result.log.field("x", "follower1")  # true x of the follower, one value per log tick
paper_figures(result.log, Path("out") / "paper_run")  # out/ is ignored by git
