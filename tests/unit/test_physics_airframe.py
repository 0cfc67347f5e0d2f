"""Airframe: defaults from the formation paper, TOML loading with errors naming the bad key."""

import dataclasses

import pytest

from simulator.physics.airframe import Airframe, AirframeError, default_airframe, load_airframe


def test_default_is_paper_table_and_matches_dataclass_defaults():
    af = default_airframe()
    assert af.mass_kg == 1.3
    assert af.inertia_diag_kgm2 == (6.23e-3, 6.23e-3, 1.12e-3)
    assert af.gravity_mps2 == 9.81
    assert af == Airframe()  # shipped TOML and code defaults agree (source is not compared)
    assert load_airframe() == af and load_airframe("default") == af


def test_derived_quantities():
    af = default_airframe()
    assert af.max_thrust_N / af.weight_N == pytest.approx(2.0, abs=0.1)
    assert af.hover_thrust_01 == pytest.approx(af.weight_N / af.max_thrust_N)
    assert 4 * af.k_thrust_N_per_radps2 * af.hover_omega_radps**2 == pytest.approx(af.weight_N)
    assert 0.02 <= af.motor_tau_s <= 0.03
    assert af.collision_radius_m == pytest.approx(0.25)


def test_unknown_key_is_named(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text("mass_kg = 1.0\nmas_kg = 2.0\n")
    with pytest.raises(AirframeError, match="mas_kg") as ei:
        Airframe.from_toml(p)
    assert str(p) in str(ei.value)


@pytest.mark.parametrize(
    "text, key",
    [
        ("mass_kg = -1.0", "mass_kg"),
        ('mass_kg = "heavy"', "mass_kg"),
        ("inertia_diag_kgm2 = [1.0, 2.0]", "inertia_diag_kgm2"),
        ("inertia_diag_kgm2 = [1.0, 0.0, 1.0]", "inertia_diag_kgm2"),
        ('layout = "h"', "layout"),
        ("omega_min_radps = 2000.0", "omega_min_radps"),
        ("omega_max_radps = 100.0", "omega_max_radps"),
        ("drag_body_Ns_per_m = [0.1, -0.1, 0.1]", "drag_body_Ns_per_m"),
    ],
)
def test_bad_values_are_named(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text + "\n")
    with pytest.raises(AirframeError, match=key):
        Airframe.from_toml(p)


def test_invalid_toml_and_missing_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("mass_kg = = 1\n")
    with pytest.raises(AirframeError, match="invalid TOML"):
        Airframe.from_toml(p)
    with pytest.raises(AirframeError, match="no such"):
        load_airframe(tmp_path / "nope.toml")


def test_partial_file_takes_defaults_and_replace_validates(tmp_path):
    p = tmp_path / "plus.toml"
    p.write_text('name = "plus"\nlayout = "+"\nmass_kg = 1.0\n')
    af = load_airframe(p)
    assert af.layout == "+" and af.mass_kg == 1.0 and af.arm_length_m == Airframe().arm_length_m
    assert af.replace(mass_kg=2.0).mass_kg == 2.0
    with pytest.raises(AirframeError, match="motor_tau_s"):
        af.replace(motor_tau_s=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        af.mass_kg = 3.0  # type: ignore[misc]
