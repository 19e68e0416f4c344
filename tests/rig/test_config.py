"""Strict rig loading: every bad rig file is a SettingsError whose message names the dotted key."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from nlospipe.errors import SettingsError
from nlospipe.rig.config import RigSettings, load_rig, rig_from_dict
from nlospipe.strict import check_fields, field_spec, load_dataclass, to_plain

SMALL_RIG_PATH = Path(__file__).resolve().parents[2] / "calib" / "rigs" / "small.toml"


def edited_rig(tmp_path, *edits: tuple[str, str], name: str = "rig.toml"):
    """small.toml with each ``(old, new)`` text replacement applied; ``old`` must occur exactly once."""
    text = SMALL_RIG_PATH.read_text()
    for old, new in edits:
        assert text.count(old) == 1, f"edit target {old!r} must occur once in small.toml"
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def load_error(path) -> str:
    with pytest.raises(SettingsError) as info:
        load_rig(path)
    return str(info.value)


# --- the shipped rigs ---------------------------------------------------------------------------

def test_small_rig_loads_with_its_file_values(small_rig):
    s = small_rig.settings
    assert s.name == "small"
    assert (s.camera.width_px, s.camera.height_px) == (24, 18)
    assert s.camera.position == (1.0, 0.0, 2.0)
    assert s.laser.spot == (-0.7, 0.0, 0.0)
    assert len(s.pmd.frequencies_mhz) == 23          # 10..120 MHz in 5 MHz steps
    assert s.pmd.measurement_count == 46
    assert small_rig.base_dir == SMALL_RIG_PATH.parent


def test_paper_rig_has_the_papers_sweep_and_time_bins(paper_rig):
    pmd = paper_rig.settings.pmd
    freqs = pmd.frequencies_mhz
    assert len(freqs) == 221
    assert freqs[0] == pytest.approx(10.0) and freqs[-1] == pytest.approx(120.0)
    np.testing.assert_allclose(np.diff(freqs), 0.5, rtol=0, atol=1e-12)
    assert tuple(pmd.phases_deg) == (0.0, 90.0)
    assert pmd.measurement_count == 221 * 2
    t = pmd.time_ns
    assert len(t) == 199
    assert t[0] == pytest.approx(22.44)
    np.testing.assert_allclose(np.diff(t), 0.33, rtol=0, atol=1e-12)
    assert t[-1] == pytest.approx(22.44 + 198 * 0.33)
    cam = paper_rig.settings.camera
    assert (cam.width_px, cam.height_px) == (165, 120)
    assert (cam.invalid_left, cam.invalid_right, cam.invalid_top, cam.invalid_bottom) == (1, 2, 1, 0)


def test_rig_settings_are_frozen(small_rig):
    with pytest.raises(dataclasses.FrozenInstanceError):
        small_rig.settings.camera.width_px = 10  # type: ignore[misc]


def test_to_dict_round_trips_and_makes_file_references_absolute(small_rig):
    plain = small_rig.to_dict()
    corr = plain["pmd"]["correlation_file"]
    assert Path(corr).is_absolute() and Path(corr).is_file()
    assert corr.endswith("calib/correlation/pmd_correlation_ubc.npz")
    again = rig_from_dict(plain, "/nowhere")
    s = small_rig.settings
    assert again.settings == dataclasses.replace(s, pmd=dataclasses.replace(s.pmd, correlation_file=corr))


def test_integer_accepted_for_a_float_and_stored_as_float(tmp_path):
    rig = load_rig(edited_rig(tmp_path, ("albedo = 0.8", "albedo = 1")))
    assert rig.settings.wall.albedo == 1.0 and isinstance(rig.settings.wall.albedo, float)


# --- unknown and missing keys -----------------------------------------------------------------

def test_unknown_top_level_key_is_named(tmp_path):
    msg = load_error(edited_rig(tmp_path, ('name = "small"', 'name = "small"\nnmae = "typo"')))
    assert "unknown key 'nmae'" in msg
    assert "rig.toml" in msg                       # the file is named too


def test_unknown_nested_key_is_named_with_its_dotted_path(tmp_path):
    msg = load_error(edited_rig(tmp_path, ("width_px = 24", "widht_px = 24")))
    assert "unknown key 'camera.widht_px'" in msg
    assert "width_px" in msg                       # the known keys are listed as a hint


def test_unknown_table_is_named(tmp_path):
    msg = load_error(edited_rig(tmp_path, ("[ambient]", "[ambeint]")))
    assert "unknown key 'ambeint'" in msg


def test_missing_required_key_is_named(tmp_path):
    msg = load_error(edited_rig(tmp_path, ("time_bins = 199\n", "")))
    assert "missing required key 'pmd.time_bins'" in msg


def test_missing_required_table_is_named(tmp_path):
    text = SMALL_RIG_PATH.read_text()
    start, stop = text.index("[volume]"), text.index("[pmd]")
    path = tmp_path / "rig.toml"
    path.write_text(text[:start] + text[stop:])
    assert "missing required key 'volume'" in load_error(path)


def test_optional_tables_take_their_defaults(tmp_path):
    text = SMALL_RIG_PATH.read_text()
    path = tmp_path / "rig.toml"
    path.write_text(text[: text.index("[sensor]")])      # drop [sensor] and [ambient]
    rig = load_rig(path)
    assert rig.settings.sensor == RigSettings.__dataclass_fields__["sensor"].default
    assert rig.settings.sensor.adc_bits == 12


# --- values ---------------------------------------------------------------------------------

@pytest.mark.parametrize("old, new, key, words", [
    ("albedo = 0.8", "albedo = 1.5", "wall.albedo", "1.5 is out of range (must be <= 1.0)"),
    ("albedo = 0.8", "albedo = 0.0", "wall.albedo", "out of range (must be > 0.0)"),   # open lower bound
    ("adc_bits = 12", "adc_bits = 2", "sensor.adc_bits", "2 is out of range (must be >= 4)"),
    ("time_bins = 199", "time_bins = 1", "pmd.time_bins", "out of range"),
    ("fov_deg = 24.56", "fov_deg = 180.0", "camera.fov_deg", "180.0 deg is out of range"),
    ("voxel_size_m = 0.1", "voxel_size_m = 0.0001", "volume.voxel_size_m", "out of range"),
    ("phases_deg = [0.0, 90.0]", "phases_deg = [0.0, 400.0]", "pmd.phases_deg[1]", "out of range"),
])
def test_out_of_range_value_is_named(tmp_path, old, new, key, words):
    msg = load_error(edited_rig(tmp_path, (old, new)))
    assert msg.split(": ", 1)[1].startswith(f"{key}: ")
    assert words in msg


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_number_is_rejected(tmp_path, value):
    msg = load_error(edited_rig(tmp_path, ("albedo = 0.8", f"albedo = {value}")))
    assert "wall.albedo: must be finite" in msg


@pytest.mark.parametrize("old, new, key, words", [
    ("origin = [0.0, 0.0, 0.0]", "origin = [0.0, 0.0]", "wall.origin", "expected 3 values, got 2"),
    ("spot = [-0.7, 0.0, 0.0]", "spot = [-0.7, 0.0, 0.0, 1.0]", "laser.spot", "expected 3 values, got 4"),
    ("origin = [0.0, 0.0, 0.0]", "origin = 0.0", "wall.origin", "expected a list"),
])
def test_wrong_vector_length_or_shape_is_named(tmp_path, old, new, key, words):
    msg = load_error(edited_rig(tmp_path, (old, new)))
    assert f"{key}: {words}" in msg


@pytest.mark.parametrize("old, new, key, words", [
    ("width_px = 24", 'width_px = "24"', "camera.width_px", "expected a number"),
    ("width_px = 24", "width_px = 24.5", "camera.width_px", "expected an integer"),
    ("albedo = 0.8", "albedo = true", "wall.albedo", "expected a number"),          # bool is not a number
    ('name = "small"', "name = 3", "name", "expected a string"),
    ("up = [0.0, 1.0, 0.0]", 'up = [0.0, "one", 0.0]', "camera.up[1]", "expected a number"),
])
def test_wrong_type_is_named(tmp_path, old, new, key, words):
    msg = load_error(edited_rig(tmp_path, (old, new)))
    assert f"{key}: {words}" in msg


def test_scalar_where_a_table_belongs_is_named(small_rig):
    plain = small_rig.to_dict()
    plain["sensor"] = 5
    with pytest.raises(SettingsError, match=r"^sensor: expected a table, got 5$"):
        rig_from_dict(plain)


def test_choice_outside_the_allowed_strings_is_named(tmp_path):
    msg = load_error(edited_rig(tmp_path, ('correlation = "measured"', 'correlation = "foo"')))
    assert "pmd.correlation: 'foo' is not one of 'measured', 'harmonic'" in msg


@pytest.mark.parametrize("edits, words", [
    ((("fov_deg = 24.56", "fov_deg = 24.56\nfocal_px = 50.0"),), "camera: give exactly one of fov_deg and focal_px"),
    ((("fov_deg = 24.56\n", ""),), "camera: give exactly one of fov_deg and focal_px"),
    ((("frequency_stop_mhz = 120.0", "frequency_stop_mhz = 5.0"),),
     "pmd: frequency_stop_mhz must be >= frequency_start_mhz"),
    ((("max_corner = [-0.1, 0.4, 2.5]", "max_corner = [-0.1, -0.5, 2.5]"),),
     "volume: max_corner must exceed min_corner"),
    ((("invalid_left = 1", "invalid_left = 23"),), "camera: invalid_left + invalid_right leave no valid column"),
    ((('correlation_file = "../correlation/pmd_correlation_ubc.npz"\n', ""),),
     "pmd: correlation = 'measured' needs correlation_file"),
    ((("normal = [0.0, 0.0, 1.0]", "normal = [0.0, 0.0, 0.0]"),), "wall: normal must not be the zero vector"),
    ((("frequency_stop_mhz = 120.0", "frequency_stop_mhz = 117.0"),),
     "pmd: frequency_stop_mhz - frequency_start_mhz must be a whole number of frequency_step_mhz"),
    ((("up = [0.0, 1.0, 0.0]", "up = [0.0, 0.0, 0.0]"),), "camera: up must not be the zero vector"),
    ((("look_at = [0.0, 0.0, 0.0]", "look_at = [1.0, 0.0, 2.0]"),), "camera: look_at must differ from position"),
    ((("min_corner = [-0.9, -0.4, 1.5]", "min_corner = [-0.9, -0.4, -2.5]"),
      ("max_corner = [-0.1, 0.4, 2.5]", "max_corner = [-0.1, 0.4, -1.5]")),
     "the hidden-volume box lies behind the wall"),
])
def test_cross_field_checks_name_their_table(tmp_path, edits, words):
    assert words in load_error(edited_rig(tmp_path, *edits))


def test_invalid_toml_is_a_settings_error_naming_the_file(tmp_path):
    path = edited_rig(tmp_path, ("width_px = 24", "width_px = = 24"), name="broken.toml")
    msg = load_error(path)
    assert "broken.toml" in msg and "is not valid TOML" in msg
    assert re.search(r"line \d+", msg)                # tomllib's position is passed on


def test_missing_file_is_a_settings_error(tmp_path):
    msg = load_error(tmp_path / "nope.toml")
    assert "nope.toml" in msg and "does not exist" in msg


def test_folder_instead_of_file_is_a_settings_error(tmp_path):
    assert "does not exist" in load_error(tmp_path)


def test_tables_with_defaults_are_still_strict(small_rig):
    """A table that has a default (sensor) is checked key by key when it is given."""
    plain = to_plain(small_rig.settings)
    plain["sensor"] = {"bogus": 1}
    with pytest.raises(SettingsError, match=r"unknown key 'sensor\.bogus'"):
        load_dataclass(RigSettings, plain)


# --- check_fields: the same checks on an instance built in Python ----------------------------------

@dataclasses.dataclass(frozen=True)
class _Inner:
    x: int = 1


@dataclasses.dataclass(frozen=True)
class _Checked:
    edge_m: float | None = field_spec(None, unit="m", lo=0.001, hi=1.0)
    count: int = field_spec(0, lo=0, hint="0: auto")
    fraction: float = field_spec(0.5, lo=0.0, hi=1.0, hi_open=True)
    rate: float = field_spec(1.0, lo=0.0, lo_open=True)
    mode: str = field_spec("a", choices=("a", "b"))
    flag: bool = field_spec(False)
    point: tuple[float, ...] = field_spec((0.0, 0.0, 0.0), length=3, lo=-1.0)
    inner: _Inner = dataclasses.field(default_factory=_Inner)

    def __post_init__(self):
        check_fields(self)


@pytest.mark.parametrize("changes, message", [
    (dict(edge_m=5.0), "edge_m: 5.0 m is out of range (must be <= 1.0 m)"),
    (dict(edge_m=0.0), "edge_m: 0.0 m is out of range (must be >= 0.001 m)"),
    (dict(edge_m=float("nan")), "edge_m: must be finite, got nan"),
    (dict(edge_m=float("inf")), "edge_m: must be finite, got inf"),
    (dict(edge_m="0.1"), "edge_m: expected a number, got '0.1'"),
    (dict(edge_m=True), "edge_m: expected a number, got True"),  # bool is not a number
    (dict(count=-1), "count: -1 is out of range (must be >= 0; 0: auto)"),
    (dict(count=2.0), "count: expected an integer, got 2.0"),  # an instance keeps what it got: no 2.0 for an int
    (dict(count=None), "count: expected a number, got None"),  # None only where the annotation allows it
    (dict(fraction=1.0), "fraction: 1.0 is out of range (must be < 1.0)"),  # hi_open
    (dict(rate=0.0), "rate: 0.0 is out of range (must be > 0.0)"),
    (dict(mode="c"), "mode: 'c' is not one of 'a', 'b'"),
    (dict(flag=1), "flag: expected true or false, got 1"),
    (dict(point=(0.0, 0.0)), "point: expected 3 values, got 2"),
    (dict(point=(0.0, -2.0, 0.0)), "point[1]: -2.0 is out of range (must be >= -1.0)"),
    (dict(inner={"x": 1}), "inner: expected _Inner settings, got {'x': 1}"),
])
def test_check_fields_refuses_what_load_dataclass_refuses(changes, message):
    with pytest.raises(SettingsError) as info:
        _Checked(**changes)
    assert str(info.value) == message


def test_check_fields_accepts_valid_instances_unchanged():
    ok = _Checked(edge_m=1, count=np.int64(3), fraction=np.float32(0.25), point=[0.0, 1.0, 2.0])
    assert ok.edge_m == 1 and ok.count == 3 and ok.point == [0.0, 1.0, 2.0]  # checked, not converted
    assert _Checked(edge_m=None, fraction=0.0).edge_m is None
    with pytest.raises(SettingsError, match="count: expected an integer"):  # numpy floats are no integers either
        _Checked(count=np.float64(2.0))


def test_load_dataclass_keeps_converting_and_honours_hi_open():
    loaded = load_dataclass(_Checked, {"count": 3.0, "edge_m": 1, "fraction": 0.0})
    assert loaded.count == 3 and isinstance(loaded.count, int) and isinstance(loaded.edge_m, float)
    with pytest.raises(SettingsError, match=re.escape("fraction: 1.0 is out of range (must be < 1.0)")):
        load_dataclass(_Checked, {"fraction": 1.0})
