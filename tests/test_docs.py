"""The study-file reference must name every key the loader accepts, and the documented [diagnosis]
examples must be ones the loader accepts."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

from demcal.core.design import DESIGN_FIELDS
from demcal.core.schema import CONTACT, MATERIAL, NUMERICS, PHYSICS, STUDY
from demcal.diagnosis.settings import read_settings
from demcal.experiments import EXPERIMENTS, load_study

DOC = Path(__file__).resolve().parents[1] / "docs" / "study-file.md"


def test_every_study_key_is_documented():
    text = DOC.read_text()
    schemas = [STUDY, MATERIAL, CONTACT, PHYSICS, NUMERICS, DESIGN_FIELDS,
               *(e.conditions for e in EXPERIMENTS.values())]
    missing = [k for schema in schemas for k in schema if f"`{k}`" not in text]
    assert not missing, f"docs/study-file.md does not describe {missing}"
    for name in EXPERIMENTS:
        assert f"[{name}]" in text


def test_the_condition_tables_say_which_keys_take_a_series():
    # "(a list makes a series)" on a key's row exactly where its field takes a list.
    text = DOC.read_text()
    for name, experiment in EXPERIMENTS.items():
        section = text.split(f"### [{name}]", 1)[1].split("\n### ", 1)[0]
        for key, spec in experiment.conditions.items():
            row = re.search(rf"^\| `{key}` \|.*$", section, flags=re.M)
            assert row, f"[{name}] {key}: no row"
            assert ("a list makes a series" in row[0]) == spec.series, f"[{name}] {key}: {row[0]}"


def test_the_documented_diagnosis_sections_are_valid_ones():
    # The [diagnosis] examples of the README and docs/diagnosis.md, read as the heap-size study's own.
    study = load_study(DOC.parents[1] / "studies" / "scenarios" / "heap-size.toml")
    found = 0
    for page in (DOC.parents[1] / "README.md", DOC.parent / "diagnosis.md"):
        for block in re.findall(r"```toml\n(.*?)```", page.read_text(), flags=re.S):
            if "[diagnosis]" not in block:
                continue
            section = tomllib.loads(block)["diagnosis"]
            example = dataclasses.replace(study, extra={**study.extra, "diagnosis": section})
            settings = read_settings(example, ["repose_angle_deg"])
            assert settings.measured or "measured" not in section
            found += 1
    assert found == 2
