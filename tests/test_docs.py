"""The study-file reference must name every key the loader accepts."""

from __future__ import annotations

from pathlib import Path

from demcal.core.design import DESIGN_FIELDS
from demcal.core.schema import CONTACT, MATERIAL, NUMERICS, PHYSICS, STUDY
from demcal.experiments import EXPERIMENTS

DOC = Path(__file__).resolve().parents[1] / "docs" / "study-file.md"


def test_every_study_key_is_documented():
    text = DOC.read_text()
    schemas = [STUDY, MATERIAL, CONTACT, PHYSICS, NUMERICS, DESIGN_FIELDS,
               *(e.conditions for e in EXPERIMENTS.values())]
    missing = [k for schema in schemas for k in schema if f"`{k}`" not in text]
    assert not missing, f"docs/study-file.md does not describe {missing}"
    for name in EXPERIMENTS:
        assert f"[{name}]" in text
