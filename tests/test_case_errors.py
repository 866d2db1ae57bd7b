"""Bad input gets a clear error naming file, component, field and reason (issue 2)."""

import copy
import json

import pytest

from wadc.case.loader import case_from_dict, load_case
from wadc.errors import CaseError
from wadc.sim.system import build_system, validate_case_devices


@pytest.fixture(scope="module")
def raw():
    return load_case("kundur-textbook").model_dump(by_alias=True, exclude={"source", "variant"})


def _err(raw, mutate, source="bad.toml", devices=False):
    data = copy.deepcopy(raw)
    mutate(data)
    with pytest.raises(CaseError) as err:
        case = case_from_dict(data, source)
        if devices:
            validate_case_devices(case)
    msg = str(err.value)
    assert source in msg
    return msg


def test_unknown_bus_reference(raw):
    msg = _err(raw, lambda d: d["line"][0].update({"to": 99}))
    assert "line #1 (L5-6)" in msg and "'to'" in msg and "unknown bus 99" in msg


def test_duplicate_bus_id(raw):
    msg = _err(raw, lambda d: d["bus"][1].update({"id": 1}))
    assert "bus 1" in msg and "duplicate" in msg


def test_zero_impedance(raw):
    # negative r, x, b are legal (series compensation); a zero series impedance is not
    msg = _err(raw, lambda d: d["line"][2].update({"x": 0.0, "r": 0.0}))
    assert "line #3 (L7-8a)" in msg and "field 'x'" in msg and "zero series impedance" in msg


def test_non_positive_inertia(raw):
    msg = _err(raw, lambda d: d["generator"][1]["machine"].update({"H": -1.0}), devices=True)
    assert "generator G2, machine" in msg and "field 'H'" in msg and "> 0" in msg


def test_missing_swing_bus(raw):
    msg = _err(raw, lambda d: d["generator"][2].update({"slack": False}))
    assert "no swing" in msg


def test_islanded_bus(raw):
    def cut(d):
        d["bus"].append({"id": 12, "base_kv": 230.0})
    msg = _err(raw, cut)
    assert "bus 12" in msg and "islanded" in msg


def test_islanded_by_out_of_service_branch(raw):
    def cut(d):
        for tr in d["transformer"]:
            if tr["id"] == "T1":
                tr["in_service"] = False
    msg = _err(raw, cut)
    assert "bus 1" in msg and "islanded" in msg


def test_nan_value(raw):
    msg = _err(raw, lambda d: d["load"][0].update({"p_mw": float("nan")}))
    assert "load #1 (L7).p_mw" in msg and "finite" in msg


def test_wrong_type(raw):
    msg = _err(raw, lambda d: d["bus"][4].update({"base_kv": "230 kV"}))
    assert "bus #5" in msg and "base_kv" in msg


def test_wrong_units_in_device_parameter(raw):
    msg = _err(raw, lambda d: d["generator"][0]["machine"].update({"Td10": "8 s"}), devices=True)
    assert "generator G1, machine, field 'Td10'" in msg and "must be a number" in msg


def test_unknown_field(raw):
    msg = _err(raw, lambda d: d["line"][0].update({"reactance": 0.1}))
    assert "line #1" in msg and "unknown field" in msg


def test_a_transformer_from_a_bus_to_itself(raw):
    msg = _err(raw, lambda d: d["transformer"][0].update({"to": d["transformer"][0]["from"]}))
    assert "transformer #1 (T1): connects bus 1 to itself" in msg and "islanded" not in msg


def test_empty_ids_and_a_load_named_as_a_generators_controller(raw):
    def mutate(d):
        d["generator"][1]["id"] = " "
        d["load"][0]["id"] = "G1.exc"       # would shadow G1's exciter in events and results
    msg = _err(raw, mutate)
    assert "generator #2, field 'id': empty" in msg
    assert "load G1.exc: id is the name of generator G1's controller" in msg


def test_a_key_given_twice_in_a_json_case(raw, tmp_path):
    text = json.dumps(raw)[:-1] + ', "system": {"frequency_hz": 50}}'      # json.loads would keep the last
    path = tmp_path / "twice.json"
    path.write_text(text)
    with pytest.raises(CaseError, match="key 'system' is given twice"):
        load_case(str(path))


def test_a_model_name_that_is_not_a_string(raw):
    msg = _err(raw, lambda d: d["generator"][0].update({"exciter": {"model": 5}}), devices=True)
    assert "a model name is a string, got 5" in msg


def test_unknown_device_model(raw):
    msg = _err(raw, lambda d: d["generator"][0].update({"exciter": {"model": "SEXS9"}}), devices=True)
    assert "generator G1, exciter" in msg and "unknown exciter model 'SEXS9'" in msg


def test_limits_min_above_max(raw):
    def bad(d):
        d["generator"][0]["exciter"] = {"model": "ST1A", "KA": 200.0, "VRMAX": -4.0, "VRMIN": 4.0}
    msg = _err(raw, bad, devices=True)
    assert "generator G1, exciter" in msg and "VRMIN" in msg and "above VRMAX" in msg


def test_zip_shares_must_sum_to_one(raw):
    msg = _err(raw, lambda d: d["load"][0].update({"p_zip": {"z": 0.5, "i": 0.6, "p": 0.0}}))
    assert "load #1 (L7)" in msg and "sum to 1" in msg


@pytest.mark.parametrize("where, field, value, fragment", [
    ("line", "from", True, "valid integer"),          # lax parsing made it bus 1, rewiring the line
    ("line", "x", True, "valid number"),
    ("line", "x", "0.11", "valid number"),
    ("line", "in_service", "no", "valid boolean"),
    ("line", "in_service", 0, "valid boolean"),
    ("load", "p_mw", "700", "valid number"),
    ("bus", "id", 5.0, "valid integer"),
])
def test_a_value_of_the_wrong_type_is_refused_not_converted(raw, where, field, value, fragment):
    msg = _err(raw, lambda d: d[where][0].update({field: value}))
    assert "#1" in msg and f"'{field}'" in msg and fragment in msg and repr(value) in msg


def test_an_int_is_a_valid_float(raw):
    data = copy.deepcopy(raw)
    data["line"][0]["x"] = 1
    assert case_from_dict(data).line[0].x == 1.0


def test_a_malformed_variant_is_named_where_it_stands_with_or_without_selecting_it(raw):
    """The file as written is checked before a variant is applied: a variant's exciter of the wrong kind is
    reported under [variants.X] (it was a Python error from applying it), one line per field."""
    for value in ("off", 5):
        for variant in (None, "manual"):
            data = copy.deepcopy(raw)
            data["variants"]["manual"]["exciter"] = value
            with pytest.raises(CaseError) as err:
                case_from_dict(data, "bad.toml", variant=variant)
            problems = err.value.problems
            assert len(problems) == 1 and problems[0].startswith("variants, field 'manual.exciter'"), problems
            assert "'none'" in problems[0] and repr(value) in problems[0]


def test_a_problem_in_a_device_a_variant_set_names_the_variant(raw):
    data = copy.deepcopy(raw)
    data["variants"]["st1a"]["exciter"] = {"model": "SEXS9"}
    case = case_from_dict(data, "bad.toml", variant="st1a")
    with pytest.raises(CaseError) as err:
        validate_case_devices(case)
    msg = str(err.value)
    assert "bad.toml with variant 'st1a' applied ([variants.st1a] sets exciter, pss)" in msg
    assert "generator G1, exciter, field 'model': unknown exciter model 'SEXS9'" in msg


def test_variants_that_replace_the_same_device_are_refused_in_either_order():
    for expr in ("manual+st1a", "st1a+manual"):
        with pytest.raises(CaseError) as err:
            load_case("kundur-textbook", variant=expr)
        assert "both set 'exciter'" in str(err.value)
    with pytest.raises(CaseError, match="an empty name"):
        load_case("kundur-textbook", variant="st1a-pss+")
    case = load_case("kundur-textbook", variant="st1a-pss+governors")       # disjoint: both apply
    assert case.generator[0].exciter["model"] == "ST1A" and case.generator[0].governor["model"] == "TGREHEAT"


def test_unknown_variant_lists_the_defined_ones():
    with pytest.raises(CaseError) as err:
        load_case("kundur-textbook", variant="st9")
    assert "variant 'st9'" in str(err.value) and "st1a-pss" in str(err.value)


def test_unknown_case_lists_bundled():
    with pytest.raises(CaseError) as err:
        load_case("kundur-missing")
    assert "kundur-textbook" in str(err.value)


def test_case_file_round_trip(tmp_path, raw):
    p = tmp_path / "case.json"
    p.write_text(json.dumps(raw))
    case = load_case(p)
    assert case.source == str(p)
    assert len(build_system(case).state_names) == 24


def test_bad_toml_names_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[system\nname = 1")
    with pytest.raises(CaseError) as err:
        load_case(p)
    assert "broken.toml" in str(err.value) and "TOML" in str(err.value)


def test_improper_pss_filter_is_rejected(raw):
    def bad(d):
        d["generator"][0]["exciter"] = {"model": "ST1A", "KA": 200.0, "VRMAX": 4.0, "VRMIN": -4.0}
        d["generator"][0]["pss"] = {"model": "IEEEST", "KS": 20.0, "T5": 10.0, "T6": 10.0, "A6": 0.1}
    msg = _err(raw, bad, devices=True)
    assert "generator G1, pss, field 'A6'" in msg and "higher order" in msg


def test_a_path_is_never_taken_for_a_bundled_name_and_empty_names_are_errors(tmp_path):
    with pytest.raises(CaseError) as err:
        load_case("./kundur-textbook")              # no such file here: not silently the bundled case
    assert "./kundur-textbook" in str(err.value) and "file not found" in str(err.value)
    for bad in ("", " "):
        with pytest.raises(CaseError, match="an empty case name"):
            load_case(bad)
    with pytest.raises(CaseError, match="an empty name"):
        load_case("kundur-textbook", variant="")


def test_a_case_file_with_a_byte_order_mark_loads(tmp_path):
    from importlib import resources
    text = (resources.files("wadc.case") / "data" / "kundur-textbook.toml").read_text(encoding="utf-8")
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert load_case(tmp_path / "bom.toml").system.name == load_case("kundur-textbook").system.name


def test_a_scenario_naming_a_missing_bus_or_branch_is_refused_on_load(raw):
    def mutate(d):
        d["scenarios"]["trip-tie"]["events"][0]["branch"] = "L8-9z"
        d["scenarios"]["fault-bus8"]["events"][0]["bus"] = 88
    msg = _err(raw, mutate)
    assert "scenario 'fault-bus8', event #1 (bus_fault), field 'bus': unknown bus 88" in msg
    assert "scenario 'trip-tie', event #1 (branch_trip), field 'branch': no branch named 'L8-9z'" in msg
