import pytest

from formflight.scenario import (
    ScenarioError,
    load_scenario,
    scenario_from_dict,
    set_dotted,
    shipped_scenarios,
    with_overrides,
)


def paper_dict():
    return {
        "name": "t",
        "leader": {"path": {"kind": "circle", "radius_m": 1.0, "angular_speed_rad_s": 0.5, "height_m": 1.0}},
        "followers": [{"name": "follower1", "angle_deg": 90.0, "distance_m": 1.0}],
    }


def err(d):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(d, "test.toml")
    return exc.value


def test_shipped_scenarios_load():
    names = shipped_scenarios()
    assert {"paper", "three_followers"} <= set(names)
    for n in names:
        sc = load_scenario(n)
        assert sc.names[0] == "leader"
    assert len(load_scenario("three_followers").followers) >= 3


def test_unknown_key_names_key_and_allowed():
    d = paper_dict()
    d["control"] = {"kpp": 3.0}
    e = err(d)
    assert e.key == "control.kpp" and "unknown key" in str(e) and "kp" in e.allowed


def test_wrong_type():
    d = paper_dict()
    d["control"] = {"kp": "fast"}
    e = err(d)
    assert e.key == "control.kp" and e.value == "fast"


def test_negative_mass():
    d = paper_dict()
    d["vehicle"] = {"mass_kg": -1.0}
    e = err(d)
    assert e.key == "vehicle.mass_kg" and e.value == -1.0 and "greater than 0" in e.allowed


def test_weights_must_sum_to_one():
    d = paper_dict()
    d["control"] = {"velocity_filter": "fir", "weights": [0.3, 0.3, 0.3]}
    e = err(d)
    assert e.key == "control.weights" and "sum to 1" in e.allowed


def test_negative_weight():
    d = paper_dict()
    d["control"] = {"velocity_filter": "fir", "weights": [0.6, 0.6, -0.2]}
    assert "must be >= 0" in err(d).allowed


def test_formation_leaving_the_arena():
    d = paper_dict()
    d["followers"][0]["distance_m"] = 2.8
    e = err(d)
    assert e.key == "followers[0].distance_m" and "outside the arena" in e.allowed


def test_leader_path_leaving_the_arena():
    d = paper_dict()
    d["leader"]["path"]["radius_m"] = 2.4
    assert err(d).key == "leader.path"


def test_followers_too_close():
    d = paper_dict()
    d["followers"].append({"name": "follower2", "angle_deg": 100.0, "distance_m": 1.0})
    e = err(d)
    assert e.key == "followers" and "closer than min_separation_m" in e.allowed


def test_duplicate_names():
    d = paper_dict()
    d["followers"].append({"name": "follower1", "angle_deg": 270.0, "distance_m": 1.0})
    assert "unique" in err(d).allowed


def test_settle_longer_than_flight():
    d = paper_dict()
    d["duration_s"] = 10.0
    assert err(d).key == "settle_s"


def test_unknown_vehicle_override():
    d = paper_dict()
    d["vehicles"] = {"ghost": {"mass_kg": 1.0}}
    assert "no such vehicle" in err(d).allowed


def test_unknown_shipped_name():
    with pytest.raises(ScenarioError, match="shipped"):
        load_scenario("nope")


def test_bad_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("name = [unclosed")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)


def test_overrides_revalidate():
    sc = load_scenario("paper")
    sc2 = with_overrides(sc, {"control.kp": 4.0, "followers[0].angle_deg": 120.0})
    assert sc2.control.kp == 4.0 and sc2.followers[0].angle_deg == 120.0 and sc.control.kp == 6.25
    with pytest.raises(ScenarioError):
        with_overrides(sc, {"control.kp": -1})


def test_set_dotted_creates_tables():
    d = {}
    set_dotted(d, "a.b.c", 1)
    set_dotted(d, "l[1].x", 2)
    assert d == {"a": {"b": {"c": 1}}, "l": [{}, {"x": 2}]}


def test_path_through_the_centre_is_refused():
    d = paper_dict()
    d["leader"]["path"] = {
        "kind": "figure8",
        "half_width_m": 1.2,
        "half_height_m": 1.6,
        "angular_speed_rad_s": 0.3,
        "height_m": 1.2,
    }
    d["formation"] = {"d_lc_m": 0.8}
    e = err(d)
    assert e.key == "leader.path" and "max_reference_speed" in e.allowed


# ---- offset geometries, shapes and shape changes ----------------------------------------


def shapes_dict(**formation):
    d = paper_dict()
    d["leader"]["path"].update(radius_m=0.5, angular_speed_rad_s=0.25)
    d["followers"] = [{"name": f"f{k}"} for k in range(1, 5)]
    d["formation"] = {"geometry": "world", "shape": "line", "spacing_m": 0.85, **formation}
    return d


def test_shape_changes_are_tabled_in_formation_time():
    sc = load_scenario("wedge_switch")
    tables = sc.shape_tables()
    assert len(tables) == 4 and all(t.shape == (3, 4) for t in tables)
    assert tables[0][:, :2].tolist() == [[0.0, 0.0], [20.0, 5.0], [40.0, 5.0]]
    assert tables[2][0, 2:].tolist() == [0.0, 1.7]  # second rank of the line, on the left


def test_a_change_that_crosses_the_leader_names_the_pair_and_the_time():
    # from a wedge to a square whose first place is ahead-left: follower f3 (second rank,
    # left arm) must pass its neighbour f1 on the way, and the loader says when
    changes = [{"t_s": 10.0, "shape": "polygon", "spacing_m": 1.2, "transition_s": 3.0}]
    e = err(shapes_dict(shape="wedge", spacing_m=1.2, changes=changes))
    assert e.key == "followers" and "closer than min_separation_m" in e.allowed
    assert "at t = 1" in e.allowed  # during the change, 10 to 13 s into the formation phase


def test_bad_shape_keys_name_the_key():
    e = err(
        shapes_dict(
            changes=[{"t_s": 10.0, "shape": "wedge", "transition_s": 4.0}, {"t_s": 12.0, "shape": "line"}]
        )
    )
    assert e.key == "formation.changes[1].t_s" and "do not overlap" in e.allowed
    e = err(shapes_dict(changes=[{"t_s": 10.0, "offsets_m": [[0.0, 1.0]]}]))
    assert e.key == "formation.changes[0].offsets_m" and "one [dx, dy] per follower (4)" in e.allowed
    e = err(shapes_dict(changes=[{"t_s": 10.0}]))
    assert e.key == "formation.changes[0]" and "exactly one of shape and offsets_m" in e.allowed
    e = err(shapes_dict(changes=[{"t_s": 58.0, "shape": "wedge", "transition_s": 4.0}]))
    assert e.key == "formation.changes[0].transition_s" and "after the formation phase" in e.allowed
    d = shapes_dict(shape=None)
    e = err(d)
    assert e.key == "followers[0].offset_m" and "unless formation.shape is set" in e.allowed
    d["followers"][0]["angle_deg"] = 90.0
    assert err(d).key == "followers[0].angle_deg"
    d = paper_dict()
    d["formation"] = {"shape": "wedge"}
    assert err(d).key == "formation.shape"
    d = paper_dict()
    del d["followers"][0]["distance_m"]
    e = err(d)
    assert e.key == "followers[0].distance_m" and "required by formation.geometry = 'atan2'" in e.allowed


def test_explicit_offsets_and_a_shape_outside_the_arena():
    d = shapes_dict(shape=None)
    for f, off in zip(d["followers"], [(-0.9, 0.9), (-0.9, -0.9), (0.9, 0.9), (0.9, -0.9)], strict=True):
        f["offset_m"] = off
    sc = scenario_from_dict(d)
    assert sc.shape_tables()[1][0].tolist() == [0.0, 0.0, -0.9, -0.9]
    e = err(shapes_dict(spacing_m=1.2))  # the line reaches 0.5 + 2.4 m
    assert e.key == "formation" and "outside the arena" in e.allowed


def test_an_external_leader_flies_a_hidden_path_and_needs_an_estimate():
    d = paper_dict()
    d["leader"]["path"].update(kind="external", flies="circle")
    e = err(d)
    assert e.key == "control.feedforward" and "hidden from its followers" in e.allowed
    d["control"] = {"feedforward": "estimated"}
    sc = scenario_from_dict(d)
    assert sc.leader.path.external and sc.leader.path.shape == "circle"
    plain = scenario_from_dict(paper_dict())
    assert sc.pack_path().tolist() == plain.pack_path().tolist()  # flies the path it names
    assert sc.d_lc == plain.d_lc


def test_att_delay_is_validated_with_the_allowed_range():
    d = paper_dict()
    assert scenario_from_dict(d).autopilot.att_delay_s == 0.0  # the default: no delay
    d["autopilot"] = {"att_delay_s": 0.6}
    e = err(d)
    assert e.key == "autopilot.att_delay_s" and e.value == 0.6 and "less than or equal to 0.5" in e.allowed
    d["autopilot"] = {"att_delay_s": -0.1}
    assert "greater than or equal to 0" in err(d).allowed
    d["autopilot"] = {"att_delay_s": 0.4}
    d["rates"] = {"autopilot_hz": 1000.0}  # 400 periods: more than the onboard ring holds
    e = err(d)
    assert e.key == "autopilot.att_delay_s" and "at most 255 autopilot periods, 0.255 s" in e.allowed


def test_overlays_merge_tables_in_order_and_name_the_file(tmp_path):
    from formflight.scenario import with_overlays

    a = tmp_path / "a.toml"
    a.write_text(
        "[autopilot]\natt_rp = 7.5\natt_delay_s = 0.15\n[vehicles.follower1]\nthrust_to_weight = 2.4\n"
    )
    b = tmp_path / "b.toml"
    b.write_text("[autopilot]\natt_delay_s = 0.05\n")
    paper = load_scenario("paper")
    sc = with_overlays(paper, [a, b])
    assert (sc.autopilot.att_rp, sc.autopilot.att_delay_s) == (7.5, 0.05)  # b wins where both set
    assert sc.autopilot.rate_rp == paper.autopilot.rate_rp and sc.name == paper.name  # the rest kept
    assert sc.vehicles["follower1"].thrust_to_weight == 2.4
    b.write_text("[vehicles.follower9]\nthrust_to_weight = 2.4\n")
    with pytest.raises(ScenarioError, match=r"b.toml: vehicles.follower9"):
        with_overlays(paper, [b])
    b.write_text("[vehicle]\nthrust_to_weight = 'strong'\n")
    with pytest.raises(ScenarioError, match=r"b.toml: vehicle.thrust_to_weight = 'strong'"):
        with_overlays(paper, [b])
    b.write_text("[autopilot\n")
    with pytest.raises(ScenarioError, match="is not valid TOML"):
        with_overlays(paper, [b])
    b.write_text("")
    with pytest.raises(ScenarioError, match="is empty"):
        with_overlays(paper, [b])
