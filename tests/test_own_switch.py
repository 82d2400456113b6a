"""A study's own effect without Python: a copy of the deck template with a `{% if %}` block reading
`switches.NAME`, the study's `[study] template` naming it and a `[switches.NAME]` section declaring the
key (docs/effects.md, "Adding your own effect")."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from tests.conftest import SHORT_BENDING, small_study_text

from demcal.cli.app import main
from demcal.core.schema import parameter_fields
from demcal.diagnosis.effect_library import apply, library
from demcal.engine.binary import Engine
from demcal.engine.deck import template_dir
from demcal.errors import DemcalError
from demcal.execution.rundir import run_id
from demcal.execution.runner import render, run_study
from demcal.experiments import EXPERIMENTS, load_study

DRAG_BLOCK = ("{% if switches.air_drag > 0 %}\n# Air drag on the stalks.\n"
              "fix drag all viscous {{ switches.air_drag }}\n{% endif %}\n")
DECLARE = '\n[switches.air_drag]\ndefault = 0.0\nlow = 0.0\nhigh = 0.01\nunit = "kg/s"\ndoc = "air drag per sphere"\n'
# A diagnosis that tries the own switch's effect (its [diagnosis] keys can be added after it).
DIAGNOSIS = """
[diagnosis]
parameters = { "contacts.stalk-stalk.rolling_friction" = [0.1, 0.5] }
candidates = ["air_drag"]
"""
EFFECT = """
[effects.air_drag]
doc = "air drag slows the falling stalks"
parameters = { "physics.air_drag" = [0.0, 4e-5] }
off = { "physics.air_drag" = 0.0 }
"""


def own_template(folder: Path, name: str = "repose-drag.lmp.j2", shipped: str = "repose.lmp.j2",
                 anchor: str = "fix gravi all gravity", block: str = DRAG_BLOCK) -> Path:
    """A copy of a shipped deck template with `block` before the line that starts with `anchor`."""
    text = (template_dir() / shipped).read_text()
    at = text.index(anchor)
    path = folder / name
    path.write_text(text[:at] + block + text[at:])
    return path


def with_physics(text: str, lines: str) -> str:
    """The small study's text with `lines` added to its [physics] section."""
    return text.replace("[physics]\n", f"[physics]\n{lines}", 1)


def study_with(tmp_path: Path, extra: str = DECLARE, template: str | None = "repose-drag.lmp.j2",
               physics: str = "") -> Path:
    own_template(tmp_path)
    line = f'\ntemplate = "{template}"' if template else ""
    text = small_study_text(name="drag", segments=60).replace("seeds = [1]", f"seeds = [1]{line}", 1)
    path = tmp_path / "study.toml"
    path.write_text(with_physics(text, physics) + extra)
    return path


def deck(study) -> str:
    return render(study)[0][1]["in.deck"]


def test_at_its_default_the_own_template_renders_the_shipped_deck(tmp_path):
    """The same deck, so the same run id: runs made before the switch was declared are reused."""
    own = load_study(study_with(tmp_path))
    shipped = load_study(study_with(tmp_path, extra="", template=None))
    assert deck(own) == deck(shipped)
    assert run_id(render(own)[0][1], "v") == run_id(render(shipped)[0][1], "v")
    on = own.with_physics({**own.physics, "air_drag": 2e-5})
    assert "fix drag all viscous 2e-05" in deck(on)
    assert "fix drag" not in deck(shipped)


def test_the_switch_is_a_parameter_like_demcals_own(tmp_path):
    study = load_study(study_with(tmp_path, extra=DECLARE + '\n[factors]\n"physics.air_drag" = [0.0, 4e-5]\n'
                                                '\n[design]\nkind = "levels"\nlevels = 3\n'))
    assert parameter_fields(study.spec)["physics.air_drag"].unit == "kg/s"
    decks = [d["in.deck"] for _, d in render(study)]
    assert [("fix drag" in d) for d in decks] == [False, True, True]
    # The registry's experiment is untouched: another study knows no such key.
    assert "air_drag" not in EXPERIMENTS["repose"].physics and not EXPERIMENTS["repose"].switches


def test_a_study_effect_on_its_own_switch(tmp_path):
    path = study_with(tmp_path, extra=DECLARE + DIAGNOSIS + EFFECT)
    study = load_study(path)
    effect = library("repose", study.extra["effects"], str(path))["air_drag"]
    assert effect.parameters == {"physics.air_drag": (0.0, 4e-5)} and effect.off == {"physics.air_drag": 0.0}
    assert apply(study, effect).physics["air_drag"] == 0.0


def test_a_string_switch_takes_its_choices(tmp_path):
    block = '{% if switches.plate == "rough" %}\n# A rough plate.\n{% endif %}\n'
    own_template(tmp_path, block=block)
    text = small_study_text(name="plate").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    path = tmp_path / "plate.toml"
    declare = '\n[switches.plate]\ndefault = "smooth"\nchoices = ["smooth", "rough"]\n'
    path.write_text(with_physics(text, 'plate = "rough"\n') + declare)
    assert "# A rough plate." in deck(load_study(path))
    path.write_text(with_physics(text, 'plate = "polished"\n') + declare)
    with pytest.raises(DemcalError, match=r"\[physics\] plate: must be one of smooth, rough"):
        load_study(path)


def test_the_bending_deck_takes_an_own_switch(tmp_path):
    own_template(tmp_path, name="bending-own.lmp.j2", shipped="bending.lmp.j2", anchor="fix damp all viscous",
                 block="{% if switches.extra_damping > 0 %}\nfix extra all viscous {{ switches.extra_damping }}\n"
                       "{% endif %}\n")
    text = SHORT_BENDING.replace('experiment = "bending"', 'experiment = "bending"\ntemplate = "bending-own.lmp.j2"')
    assert text != SHORT_BENDING
    path = tmp_path / "bend.toml"
    path.write_text(text + "\n[switches.extra_damping]\ndefault = 0.0\nlow = 0.0\n\n[physics]\nextra_damping = 0.5\n")
    assert "fix extra all viscous 0.5" in deck(load_study(path))


@pytest.mark.parametrize(("extra", "template", "message"), [
    (DECLARE, None, r"the template .*repose.lmp.j2 never reads switches.air_drag \(in a Jinja expression of the "
                    r"file or of one it includes\), so the switch would change nothing; copy it beside the study, "
                    r"add the switch there and name the copy in \[study\] template"),
    # A misspelt declaration: the template reads a switch the study does not declare.
    (DECLARE.replace("air_drag", "air_dragg"), "repose-drag.lmp.j2",
     r"the template .*repose-drag.lmp.j2 reads switches.air_drag, which the study does not declare: add a "
     r"\[switches.air_drag\] section"),
    ("", "repose-drag.lmp.j2", r"reads switches.air_drag, which the study does not declare"),
    ("\n[switches.values]\ndefault = 0.0\n", "repose-drag.lmp.j2", "is a method of the mapping"),
    ("\n[switches.air_drag]\ndefault = 1.5\ninteger = true\n", "repose-drag.lmp.j2",
     "default: must be a whole number"),
    ("\n[switches.air_drag]\ndefault = 0\ninteger = 1\n", "repose-drag.lmp.j2", "integer: true or false"),
    (DECLARE, "missing.lmp.j2", r"\[study\] template: .*missing.lmp.j2 not found"),
    ("\n[switches.Air]\ndefault = 0.0\n", "repose-drag.lmp.j2", "a switch's name is lower-case letters"),
    ("\n[switches.cohesion]\ndefault = 0.0\n", "repose-drag.lmp.j2", "one of demcal's own"),
    ("\n[switches.air_drag]\nlow = 0.0\n", "repose-drag.lmp.j2", "give default = the value at which"),
    ('\n[switches.air_drag]\ndefault = "on"\n', "repose-drag.lmp.j2", "a string switch needs choices"),
    ('\n[switches.air_drag]\ndefault = "a b"\nchoices = ["a b"]\n', "repose-drag.lmp.j2",
     "is not a plain identifier"),
    ("\n[switches.air_drag]\ndefault = -1.0\nlow = 0.0\n", "repose-drag.lmp.j2", r"default: must be >= 0"),
    ("\n[switches.air_drag]\ndefault = 0.0\nlow = 1.0\nhigh = 0.5\n", "repose-drag.lmp.j2",
     "low must be below high"),
    ("\n[switches.air_drag]\ndefault = 0.0\nlimit = 1.0\n", "repose-drag.lmp.j2", "unknown key 'limit'"),
])
def test_a_bad_own_switch_is_refused_at_load(tmp_path, extra, template, message):
    with pytest.raises(DemcalError, match=message):
        load_study(study_with(tmp_path, extra=extra, template=template))


@pytest.mark.parametrize(("extra", "physics", "message"), [
    (DECLARE, "air_drag = 0.5\n", r"\[physics\] air_drag: must be <= 0.01 kg/s"),
])
def test_a_bad_value_of_an_own_switch_is_refused_at_load(tmp_path, extra, physics, message):
    with pytest.raises(DemcalError, match=message):
        load_study(study_with(tmp_path, extra=extra, physics=physics))


def test_an_undeclared_key_says_where_a_switch_is_declared(tmp_path):
    with pytest.raises(DemcalError, match=r"\[physics\]: unknown key 'air_drag' .*; a switch of a study's own "
                                          r"template is declared in \[switches.NAME\]"):
        load_study(study_with(tmp_path, extra="", template=None, physics="air_drag = 1e-5\n"))


def test_a_broken_own_template_is_refused_at_load_naming_its_line(tmp_path):
    path = study_with(tmp_path)
    own = tmp_path / "repose-drag.lmp.j2"
    own.write_text(own.read_text().replace("{% endif %}", "{% endiff %}", 1))
    with pytest.raises(DemcalError, match=r"template .*repose-drag.lmp.j2 line \d+: .*endiff"):
        load_study(path)
    own.write_bytes(b"\xff\xfe not text")
    with pytest.raises(DemcalError, match="not UTF-8 text"):
        load_study(path)


@pytest.mark.parametrize("block", ["{# TODO: switches.air_drag #}\n", "# set switches.air_drag here\n"])
def test_a_switch_named_in_a_comment_or_deck_text_only_reads_nothing(tmp_path, block):
    own_template(tmp_path, block=block)
    text = small_study_text(name="c").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "c.toml").write_text(text + DECLARE)
    with pytest.raises(DemcalError, match=r"never reads switches\.air_drag"):
        load_study(tmp_path / "c.toml")


def test_a_switch_read_by_get_or_by_key_counts_as_read(tmp_path):
    for block in ("{% if switches.get('air_drag', 0) > 0 %}\n# drag\n{% endif %}\n",
                  "{% if switches['air_drag'] > 0 %}\n# drag\n{% endif %}\n"):
        own_template(tmp_path, block=block)
        text = small_study_text(name="g").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
        (tmp_path / "g.toml").write_text(with_physics(text, "air_drag = 1e-5\n") + DECLARE)
        assert "# drag" in deck(load_study(tmp_path / "g.toml"))


def test_a_switch_read_in_an_included_file_counts_as_read(tmp_path):
    """A copy may keep its own lines in a file of their own: a switch read there is honoured, a file
    that includes itself is read once, and a missing one is named."""
    own_template(tmp_path, block='{% include "drag.j2" %}\n')
    (tmp_path / "drag.j2").write_text('{% if false %}{% include "drag.j2" %}{% endif %}\n'
                                      "{% if switches.air_drag > 0 %}\n# drag {{ switches.air_drag }}\n{% endif %}\n")
    text = small_study_text(name="inc").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "inc.toml").write_text(with_physics(text, "air_drag = 1e-5\n") + DECLARE)
    assert "# drag 1e-05" in deck(load_study(tmp_path / "inc.toml"))
    (tmp_path / "drag.j2").unlink()
    with pytest.raises(DemcalError, match=r"template drag.j2 not found in .* \(included by repose-drag.lmp.j2\)"):
        load_study(tmp_path / "inc.toml")


def test_an_optional_include_that_is_absent_reads_nothing(tmp_path):
    """`{% include ... ignore missing %}` renders nothing where the file is absent, so it is no error."""
    own_template(tmp_path, block='{% include "extra.j2" ignore missing %}\n'
                                 "{% if switches.air_drag > 0 %}\n# drag\n{% endif %}\n")
    text = small_study_text(name="opt").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "opt.toml").write_text(with_physics(text, "air_drag = 1e-5\n") + DECLARE)
    assert "# drag" in deck(load_study(tmp_path / "opt.toml"))


def test_the_runs_folder_keeps_the_own_template_and_what_it_includes(tmp_path):
    own_template(tmp_path, block='{% include "parts/drag.j2" %}\n')
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "drag.j2").write_text("{% if switches.air_drag > 0 %}\n# drag\n{% endif %}\n")
    text = small_study_text(name="kept").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "kept.toml").write_text(text + DECLARE)
    study = load_study(tmp_path / "kept.toml")
    run_study(study, Engine(binary="/bin/true", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)"),
              tmp_path / "runs", dry_run=True, stream=io.StringIO())
    kept = tmp_path / "runs" / "kept"
    assert (kept / "study.toml").read_text() == (tmp_path / "kept.toml").read_text()
    assert sorted(p.relative_to(kept / "template").as_posix() for p in (kept / "template").rglob("*.j2")) == \
        ["parts/drag.j2", "repose-drag.lmp.j2"]
    assert (kept / "template" / "parts" / "drag.j2").read_text() == (tmp_path / "parts" / "drag.j2").read_text()
    # The copy no longer includes the part: the runs folder no longer keeps it.
    own_template(tmp_path, block="{% if switches.air_drag > 0 %}\n# drag\n{% endif %}\n")
    run_study(load_study(tmp_path / "kept.toml"), Engine(binary="/bin/true", version="LIGGGHTS (Version "
              "LIGGGHTS-PUBLIC 3.8.0)"), tmp_path / "runs", dry_run=True, stream=io.StringIO())
    assert [p.name for p in (kept / "template").rglob("*") if p.is_file()] == ["repose-drag.lmp.j2"]


def test_an_integer_switch_renders_a_whole_number(tmp_path):
    block = "{% if switches.every > 0 %}\n# every {{ switches.every }} steps\n{% endif %}\n"
    own_template(tmp_path, block=block)
    text = small_study_text(name="i").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "i.toml").write_text(with_physics(text, "every = 3\n")
                                     + "\n[switches.every]\ndefault = 0\ninteger = true\nlow = 0\n")
    assert "# every 3 steps" in deck(load_study(tmp_path / "i.toml"))


def test_an_own_template_that_changes_the_plain_deck_is_noted_once(tmp_path, capsys):
    """The base model's runs are reused only where the switch leaves the deck as it was when off."""
    own_template(tmp_path, block="{% if switches.air_drag >= 0 %}\nfix drag all viscous {{ switches.air_drag }}\n"
                                 "{% endif %}\n")
    text = small_study_text(name="n").replace("seeds = [1]", 'seeds = [1]\ntemplate = "repose-drag.lmp.j2"', 1)
    (tmp_path / "n.toml").write_text(text + DECLARE)
    load_study(tmp_path / "n.toml")
    load_study(tmp_path / "n.toml")
    err = capsys.readouterr().err
    assert err.count("demcal: note:") == 1
    assert "with its switches at their defaults repose-drag.lmp.j2 renders another deck than demcal's " \
           "repose.lmp.j2 (line" in err and "fix drag all viscous 0.0" in err
    load_study(study_with(tmp_path))  # the drag block as documented: the plain deck, no note
    assert "demcal: note:" not in capsys.readouterr().err
    # A copy that differs only by a final blank line: said, not a traceback.
    own = tmp_path / "repose-drag.lmp.j2"
    own.write_text(own.read_text() + "\n")
    load_study(tmp_path / "study.toml")
    assert "against the end of the file" in capsys.readouterr().err


def test_demcal_template_writes_the_shipped_template_and_never_overwrites(tmp_path, capsys):
    out = tmp_path / "mine.lmp.j2"
    assert main(["template", "mixture", "--out", str(out)]) == 0
    assert out.read_text() == (template_dir() / "mixture.lmp.j2").read_text()
    out.write_text("my edits")
    assert main(["template", "mixture", "--out", str(out)]) == 2
    assert out.read_text() == "my edits"
    assert "exists: give a new file name" in capsys.readouterr().err
    assert main(["template", "repose", "--out", str(tmp_path / "no" / "t.j2")]) == 2
    assert not (tmp_path / "no").exists()


def test_the_report_lists_an_own_switch_that_only_later_runs_record(tmp_path):
    """A run made before the switch was declared has no such key in its params.json; the parameter table
    had taken its keys from the first run alone."""
    import json

    from demcal.report.data import gather

    study = load_study(study_with(tmp_path, extra=DECLARE + '\n[factors]\n"physics.air_drag" = [0.0, 4e-5]\n'
                                                '\n[design]\nkind = "levels"\nlevels = 3\n'))
    runs = tmp_path / "runs"
    assert main(["run", str(study.path), "--runs-dir", str(runs), "--dry-run"]) == 0
    base = runs / study.name
    first = next(p for p in base.glob("*/params.json") if json.loads(p.read_text())["point_index"] == 0)
    record = json.loads(first.read_text())
    del record["physics"]["air_drag"]
    first.write_text(json.dumps(record))
    table = gather(study, base).parameters
    row = table[table["name"] == "air_drag"]
    assert list(row["unit"]) == ["kg/s"] and "4e-05" in row["value"].iloc[0]


def test_an_effects_set_value_out_of_range_names_the_effect(tmp_path):
    setting = '\n[effects.air_drag]\nset = { "physics.air_drag" = 0.5 }\n'
    path = study_with(tmp_path, extra=DECLARE + DIAGNOSIS + setting)
    study = load_study(path)
    effect = library("repose", study.extra["effects"], str(path))["air_drag"]
    with pytest.raises(DemcalError, match=r"^effect air_drag set: .*\[physics\] air_drag: must be <= 0.01 kg/s"):
        apply(study, effect)
