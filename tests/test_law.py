"""Your own law (formflight.ground.law): found by import path, flown in place of the
station's law for the followers in formation, through the same limits."""

import math
from pathlib import Path

import numpy as np
import pytest

from formflight.ground.law import load_law
from formflight.log import LF
from formflight.scenario import ScenarioError, load_scenario, with_overrides
from formflight.studies.metrics import compute_metrics
from formflight.worlds.sim import simulate

EXAMPLE = str((Path(__file__).parents[1] / "examples" / "consensus_law.py").resolve())

PUSH = """
from formflight.ground.law import formation_law

@formation_law
def push(cs, cp, i, t, dt):
    return 100.0, 0.0, 0.0

def plain(cs, cp, i, t, dt):
    return 0.0, 0.0, 0.0
"""


def test_a_law_is_found_by_path_or_module_and_refused_clearly(tmp_path):
    f = tmp_path / "laws.py"
    f.write_text(PUSH)
    assert load_law(f"{f}:push")(np.zeros((1, 200)), np.zeros((1, 200)), 0, 0.0, 0.005) == (100.0, 0.0, 0.0)
    for spec, says in (
        ("nocolon", "must be 'module:function'"),
        (f"{tmp_path}/missing.py:push", "no such file"),
        (f"{f}:absent", "has no absent"),
        (f"{f}:plain", "not decorated with formflight.ground.law.formation_law"),
        ("formflight.nothere:law", "importing formflight.nothere failed"),
    ):
        with pytest.raises(ValueError, match=says):
            load_law(spec)
    with pytest.raises(ScenarioError) as exc:
        with_overrides(load_scenario("paper"), {"control.law": f"{f}:plain"})
    assert exc.value.key == "control.law" and "not decorated" in exc.value.allowed


def test_the_example_consensus_law_flies_three_followers(tmp_path, monkeypatch):
    # the example scenario names its law by a path relative to itself: found from anywhere
    monkeypatch.chdir(tmp_path)
    sc = load_scenario(str(Path(EXAMPLE).with_name("consensus.toml")))
    assert sc.control.law == f"{EXAMPLE}:consensus"
    res = simulate(sc)
    m = compute_metrics(res.log)
    assert m["flight"]["all_landed_disarmed"] and m["formation"]["rms_error_m"] < 0.03
    # it is the law that flew them: the station's own law's sliding variables are not
    # computed in formation (the law has none), as they are without it
    t = res.log.t
    form = (t > res.info.t_form + 1.0) & (t < res.info.t_land - 1.0)
    own = simulate(load_scenario("three_followers")).log
    assert np.all(res.log.data[form, 1:, LF["sigma_x"]] == 0.0)
    assert np.all(np.any(own.data[form, 1:, LF["sigma_x"]] != 0.0, axis=0))


def test_a_laws_command_goes_through_the_limits(tmp_path):
    f = tmp_path / "laws.py"
    f.write_text(PUSH)
    sc = with_overrides(
        load_scenario("paper"), {"control.law": f"{f}:push", "duration_s": 12.0, "settle_s": 2.0}
    )
    res = simulate(sc)
    t = res.log.t
    k = int(np.searchsorted(t, res.info.t_form + 0.5))
    ax, az = res.log.data[k, 1, LF["ax_cmd"]], res.log.data[k, 1, LF["az_cmd"]]
    # 100 m/s^2 asked; the tilt limit (25 deg) leaves |a_xy| <= (g + a_z) tan 25 deg
    assert math.isclose(ax, (sc.vehicle.gravity_m_s2 + az) * math.tan(math.radians(25.0)), rel_tol=1e-9)
    assert res.log.data[k, 0, LF["ax_cmd"]] < 5.0  # the leader keeps the station's law


def test_a_scenario_files_relative_law_path_is_read_from_its_folder(tmp_path, monkeypatch):
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "laws.py").write_text(PUSH)
    (tmp_path / "lab" / "s.toml").write_text('[control]\nlaw = "laws.py:push"\n')
    (tmp_path / "lab" / "bad.toml").write_text('[control]\nlaw = "gone.py:push"\n')
    monkeypatch.chdir(tmp_path)
    assert load_scenario("lab/s.toml").control.law == f"{(tmp_path / 'lab' / 'laws.py').resolve()}:push"
    with pytest.raises(ScenarioError) as exc:
        load_scenario("lab/bad.toml")
    assert (
        exc.value.key == "control.law" and str((tmp_path / "lab" / "gone.py").resolve()) in exc.value.allowed
    )
