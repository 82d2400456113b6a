from __future__ import annotations

import pytest
from tests.conftest import small_study_text

from demcal.engine import deck
from demcal.errors import DemcalError
from demcal.experiments import load_study
from demcal.experiments.repose.experiment import Repose


def _deck(write_study, text: str) -> str:
    return Repose().inputs(load_study(write_study(text)).cases()[0])["in.deck"]


def test_deck_writes_every_value_out(write_study):
    text = _deck(write_study, small_study_text())
    assert "{{" not in text and "{%" not in text
    assert "coefficientRestitution peratomtypepair 2 0.551 0.5 0.5 0.5" in text
    assert "coefficientFriction peratomtypepair 2 0.797 0.7 0.7 0.7" in text
    assert "rolling_friction epsd2" in text
    assert "nparticles 100" in text
    assert "fix lift all move/mesh mesh cylinder linear 0.0 0.0 0.1" in text
    assert "hard_particles  yes" in text  # steel's Young's modulus is above 1e9 Pa


def test_physics_switches_are_template_blocks(write_study):
    base = small_study_text()
    off = _deck(write_study, base.replace('rolling_friction_model = "epsd2"', 'rolling_friction_model = "off"'))
    assert "coefficientRollingFriction" not in off and "rolling_friction off" in off
    assert "cohesionEnergyDensity" not in off
    sjkr = _deck(write_study, base.replace('rolling_friction_model = "epsd2"',
                                           'cohesion = "sjkr"\ncohesion_energy_density = 1e5'))
    assert "cohesion sjkr" in sjkr
    assert "cohesionEnergyDensity peratomtypepair 2 100000.0 0.0 0.0 0.0" in sjkr


def test_seeds_are_distinct_primes_and_differ_between_replicates(write_study):
    cases = load_study(write_study(seeds="[1, 2]")).cases()
    decks = [Repose().inputs(c)["in.deck"] for c in cases]
    assert decks[0] != decks[1]
    from demcal.core.seeds import _is_prime, prime_seeds

    seeds = prime_seeds(1, 3) + prime_seeds(2, 3)
    assert len(set(seeds)) == 6 and all(_is_prime(s) and s > 10000 for s in seeds)


def test_strict_undefined_and_unsafe_values_are_rejected(tmp_path, monkeypatch):
    (tmp_path / "t.j2").write_text("run {{ steps }} {{ missing }}\n")
    monkeypatch.setenv("DEMCAL_TEMPLATES", str(tmp_path))
    deck._environment.cache_clear()
    try:
        with pytest.raises(DemcalError, match="'missing' is undefined"):
            deck.render("t.j2", {"steps": 10})
        with pytest.raises(DemcalError, match="not a plain identifier"):
            deck.render("t.j2", {"steps": "10\nshell rm -rf /", "missing": 1})
        with pytest.raises(DemcalError, match="not finite"):
            deck.render("t.j2", {"steps": float("nan"), "missing": 1})
        assert deck.render("t.j2", {"steps": 10, "missing": "x"}) == "run 10 x\n"
    finally:
        deck._environment.cache_clear()


def test_an_installed_package_carries_every_template_and_finds_it_without_a_checkout(monkeypatch, tmp_path):
    import sys
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    shipped = {p.name for pattern in data["share/demcal/templates"] for p in root.glob(pattern)}
    assert shipped == {p.name for p in (root / "templates").iterdir() if p.is_file()}
    monkeypatch.delenv("DEMCAL_TEMPLATES", raising=False)
    monkeypatch.setattr(deck, "_SOURCE_TEMPLATES", tmp_path / "no-checkout")
    # This checkout is installed editable: its record lists no templates, so the prefix's share/ it is.
    # (A wheel installed under another prefix, as --user does, is found through its record: checked by hand.)
    assert deck.template_dir() == Path(sys.prefix) / "share" / "demcal" / "templates"
