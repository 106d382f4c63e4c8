import subprocess
import sys

import pytest
from pydantic import ValidationError

from twin.config import Scenario, ScenarioError, VizConfig, load_scenario, parse_scenario, scenario_to_toml
from conftest import ROOT, SCENES


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_every_scene_loads_and_round_trips(path, write_toml):
    scenario = load_scenario(path)
    assert isinstance(scenario, Scenario)
    again = load_scenario(write_toml(scenario_to_toml(scenario), name=f"{path.stem}.toml"))
    assert again.model_dump(exclude={"breathing": {"trace_file", "log_file"}}) == \
        scenario.model_dump(exclude={"breathing": {"trace_file", "log_file"}})


def test_unknown_key_names_file_key_and_allowed(write_toml):
    path = write_toml("[breathing]\nperiod = 4.0\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message and "'breathing.period'" in message and "period_s" in message


def test_out_of_range_names_key_value_and_range(write_toml):
    path = write_toml("[breathing]\nperiod_s = -1.0\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and "breathing.period_s = -1.0" in message and "greater than or equal to 1" in message


def test_unknown_table_is_an_error(write_toml):
    with pytest.raises(ScenarioError, match="unknown key 'camera'"):
        load_scenario(write_toml("[camera]\nx = 1\n"))


def test_missing_trace_file(write_toml):
    path = write_toml('[breathing]\nmodel = "trace"\ntrace_file = "nope.csv"\n')
    with pytest.raises(ScenarioError, match=r"breathing.trace_file = 'nope.csv': no such file"):
        load_scenario(path)


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "absent.toml")


@pytest.mark.parametrize("tables, match", [
    ({"breathing": {"model": "lujan", "period_cv": 0.1}}, "period_cv is only used with model = 'irregular'"),
    # the loop is set at the tumor: any hysteresis up to the AP motion runs, at any chest lag
    ({"breathing": {"hysteresis_mm": 5.0, "tumor_ap_mm": 4.0}}, "hysteresis_mm = 5.0 exceeds tumor_ap_mm = 4.0"),
    ({"breathing": {"tumor_lag_s": 0.8, "period_s": 4.0}}, r"\|tumor_lag_s\| = 0.8 exceeds 0.18 period_s = 0.72 s"),
    ({"breathing": {"tumor_lag_s": 1.5}}, "breathing.tumor_lag_s = 1.5: Input should be less than or equal to 1"),
    ({"breathing": {"cardiac_mm": [1.0, 2.0]}}, "cardiac_mm needs 3 values"),
    ({"breathing": {"tumor_drift_mm_per_min": [1.0, 2.0, 3.0, 4.0]}}, "tumor_drift_mm_per_min needs 3 values"),
    ({"breathing": {"model": "trace"}}, "needs trace_file"),
    ({"breathing": {"model": "log"}}, "needs log_file"),
    ({"breathing": {"model": "log", "log_file": "x.csv", "tumor_si_mm": 10.0}},
     r"breathing.tumor_si_mm is only used with model = 'lujan' or 'irregular' or 'trace', not 'log'$"),
    # the table is one class per model (a discriminated union); the file spells no tag
    ({"breathing": {"model": "4d"}}, r"breathing.model = '4d': allowed lujan, irregular, trace, log$"),
    ({"breathing": {"model": "trace", "trace_file": "x.csv", "chest_ratio_cv": 0.1}},
     r"breathing.chest_ratio_cv is only used with model = 'lujan' or 'irregular', not 'trace'$"),
    ({"breathing": {"period": 4.0}}, r"unknown key 'breathing.period'; allowed here: abdomen_rise_mm, breath_holds, "
                                     r"cardiac_mm, chest_lag_s, chest_ratio_cv, chest_rise_mm, coughs, heart_rate_bpm, heart_rate_cv, "
                                     r"hysteresis_mm, model, n, period_s, skin_regional_cv, tumor_amplitude_cv, tumor_ap_mm, "
                                     r"tumor_chest_share, tumor_drift_mm_per_min, tumor_drift_walk_mm_per_min, tumor_lag_s, "
                                     r"tumor_lag_walk_s_per_min, tumor_lr_mm, tumor_si_mm$"),
    ({"breathing": {"period_s": 0.5}}, r"breathing.period_s = 0.5: Input should be greater than or equal to 1"),
    ({"tumor": {"offset_mm": [1.0, 2.0]}}, "needs 3 values"),
    ({"tumor": {"lobe": "liver"}}, "tumor.lobe = 'liver'"),
    ({"tracking": {"methods": ["3dr"]}}, r"\[tracking\] needs an \[xray\] table"),
    ({"xray": {}, "tracking": {"methods": ["3dr", "3dr"]}}, "lists a method twice"),
    # names come from the trackers' registry (twin.tracking.METHODS), not a second list
    ({"xray": {}, "tracking": {"methods": ["3dr", "l1"]}},
     r"tracking.methods = \['3dr', 'l1'\]: unknown method 'l1'; allowed: 2dr, 3dr, 2dr-layered, 3dr-layered, of, phog, pl1, template$"),
])
def test_inconsistent_keys(tables, match):
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(tables)


ALL_TABLES = {"markers": {}, "kinect": {}, "xray": {}, "tracking": {"methods": ["3dr"]}, "surface": {}}


def test_list_keys_are_frozen_too():
    scenario = parse_scenario({"markers": {}, "xray": {}, "tracking": {"methods": ["3dr"]}})
    assert scenario.tracking.methods == ("3dr",) and isinstance(scenario.markers.landmarks, tuple)
    assert isinstance(scenario.breathing.breath_holds, tuple) and isinstance(scenario.breathing.coughs, tuple)


@pytest.mark.parametrize("component, field, value", [
    (None, "breathing", None),             # the scenario itself: no component swapped in place
    ("scenario", "duration_s", 5.0),
    ("breathing", "period_s", 3.0),
    ("tumor", "radius_mm", 20.0),
    ("phantom", "young_kpa", 6.0),
    ("markers", "noise_mm", 0.5),
    ("kinect", "rate_hz", 15.0),
    ("xray", "size_px", 256),
    ("tracking", "n_hypotheses", 100),
    ("surface", "rate_hz", 15.0),
])
def test_configs_are_frozen(component, field, value):
    """Assignment to any config, top level or component, is pydantic's frozen_instance error
    (not some other failure, e.g. a validation error of the value) and leaves the value as it was;
    variants are made with model_copy(update=...)."""
    scenario = parse_scenario(ALL_TABLES)
    config = scenario if component is None else getattr(scenario, component)
    before = getattr(config, field)
    assert before != value                 # the assignment would be visible
    with pytest.raises(ValidationError, match="Instance is frozen") as info:
        setattr(config, field, value)
    assert [(e["type"], e["loc"]) for e in info.value.errors()] == [("frozen_instance", (field,))]
    assert getattr(config, field) == before
    variant = config.model_copy(update={field: value})
    assert getattr(variant, field) == value and getattr(config, field) == before


SECRET = "root:x:0:0:root:/root:/bin/bash"
"""A line of a file that is no trace: an error must never show it."""


@pytest.mark.parametrize("content, match", [
    (SECRET + "\n" + SECRET + "\n", r"the first line is not the header 'time_s,value'$"),
    ("time_s,value\n" + "".join(f"{i / 10},{SECRET}\n" for i in range(20)),
     r"the lines after the header are not 2 comma-separated numbers$"),
    ("time_s,value\n" + "".join(f"{i / 10},{i},{i}\n" for i in range(20)), r"needs 2 columns \(time_s,value\), got 3$"),
    ("time_s,value\n" + "".join(f"{i / 10},{i}\n" for i in range(5)), r"needs at least 10 rows, has 5$"),
    ("time_s,value\n" + "".join(f"{i / 10},{'nan' if i == 7 else i}\n" for i in range(20)), "NaN or infinite"),
    ("time_s,value\n" + "".join(f"{(i % 10) / 10},{i}\n" for i in range(20)), "time_s does not increase strictly$"),
    ("time_s,value\n" + "".join(f"{i / 10},{i}\n" for i in range(40)),
     r"covers 3.9 s but scenario.duration_s = 20.0"),
])
def test_a_bad_trace_file_is_refused_at_load_without_its_content(content, match, write_toml):
    (write_toml(content, name="trace.csv"))
    path = write_toml('[breathing]\nmodel = "trace"\ntrace_file = "trace.csv"\n')
    with pytest.raises(ScenarioError, match=match) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message and SECRET not in message
    assert message.startswith(f"{path}: ")


def test_a_binary_trace_file_is_refused_at_load(write_toml, tmp_path):
    (tmp_path / "trace.csv").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ScenarioError, match=r"not a text file; needs a CSV with the header 'time_s,value'$"):
        load_scenario(write_toml('[breathing]\nmodel = "trace"\ntrace_file = "trace.csv"\n'))


LOG_HEADER = "time_s,tumor_x_mm,tumor_y_mm,tumor_z_mm,surrogate"


def _log_rows(n: int, step_s: float = 0.1, columns: int = 5) -> str:
    return "".join(",".join([f"{i * step_s:.2f}"] + [str(i % 7)] * (columns - 1)) + "\n" for i in range(n))


@pytest.mark.parametrize("content, match", [
    (SECRET + "\n" + _log_rows(300), r"the first line is not the header 'time_s,tumor_x_mm,tumor_y_mm,tumor_z_mm,"
                                     r"surrogate' \(optionally followed by surrogate_2,surrogate_3\)$"),
    ("time_s,tumor_x_mm,tumor_y_mm,surrogate\n" + _log_rows(300, columns=4), r"the header lacks the column\(s\) tumor_z_mm"),
    (LOG_HEADER + "\n" + "".join(f"{i / 10},{SECRET}\n" for i in range(300)), "not 5 comma-separated numbers$"),
    (LOG_HEADER + "\n" + _log_rows(5), r"needs at least 10 rows, has 5$"),
    (LOG_HEADER + "\n" + _log_rows(300).replace("\n3,", "\nnan,", 1).replace(",3,3", ",nan,3", 1), "NaN or infinite"),
    (LOG_HEADER + "\n" + _log_rows(20) + _log_rows(20), "time_s does not increase strictly$"),
    (LOG_HEADER + "\n" + _log_rows(40), r"covers 3.9 s but scenario.duration_s = 20.0; shorten the run$"),
])
def test_a_bad_log_file_is_refused_at_load_without_its_content(content, match, write_toml):
    write_toml(content, name="log.csv")
    path = write_toml('[breathing]\nmodel = "log"\nlog_file = "log.csv"\n')
    with pytest.raises(ScenarioError, match=match) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message and SECRET not in message
    assert message.startswith(f"{path}: breathing.log_file = 'log.csv'")


def test_a_log_with_optional_surrogates_loads(write_toml):
    write_toml(LOG_HEADER + ",surrogate_2,surrogate_3\n" + _log_rows(300, columns=7), name="log.csv")
    scenario = load_scenario(write_toml('[breathing]\nmodel = "log"\nlog_file = "log.csv"\n'))
    assert scenario.breathing.model == "log"


def test_the_viz_table_is_optional_and_checked(write_toml):
    """[viz] concerns the recording only: absent, the scenario resolves as without the table
    (so sweep point ids stay); present, its keys are checked like any other."""
    plain = load_scenario(write_toml("[scenario]\nname = \"v\"\n"))
    assert plain.viz is None and "[viz]" not in scenario_to_toml(plain)
    set_ = load_scenario(write_toml("[scenario]\nname = \"v\"\n[viz]\nrate_hz = 10.0\nkinect_color = false\n"))
    assert set_.viz == VizConfig(rate_hz=10.0, kinect_color=False)
    with pytest.raises(ScenarioError, match=r"viz.rate_hz = 0: Input should be greater than 0$"):
        load_scenario(write_toml("[viz]\nrate_hz = 0\n"))
    with pytest.raises(ScenarioError, match=r"unknown key 'viz.kinect_dept'; allowed here: jpeg_quality, kinect_color"):
        load_scenario(write_toml("[viz]\nkinect_dept = false\n"))


def test_loading_a_scenario_leaves_scikit_learn_unimported():
    # A scenario file is checked as it loads (the CLI's first step, before any run): that must not
    # import scikit-learn (~1 s here), which only the Pl1 baseline, the surface PCA and the hybrid models use.
    probe = ("import sys; from twin.config import load_scenario; load_scenario('scenes/regular.toml'); "
             "print('sklearn' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120,
                            check=True)
    assert result.stdout.split() == ["False"]
