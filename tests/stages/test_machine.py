"""``nlospipe.machine``: what a benchmark report says of the machine and the numeric packages."""

from __future__ import annotations

from importlib.metadata import version

from nlospipe import machine


def test_the_description_names_the_numeric_packages_as_installed():
    described = machine.machine_description()
    assert " cores, " in described and " GiB RAM, Python " in described
    for name in machine.NUMERIC_PACKAGES:
        assert f"{name} {version(name)}" in described


def test_a_missing_package_is_said_to_be_missing(monkeypatch):
    monkeypatch.setattr(machine, "NUMERIC_PACKAGES", ("numpy", "no-such-package-nlospipe"))
    assert machine.numeric_stack() == f"numpy {version('numpy')}, no-such-package-nlospipe not installed"
