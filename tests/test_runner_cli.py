"""The run commands as a researcher meets them: help texts, JSON output, the runs folder found from
any working directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from demcal.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def _leaves(parser, path=()):
    """Every runnable command as (path, parser): `run`, `doe design`, `measure repose`, ..."""
    if parser._subparsers is None:
        yield path, parser
        return
    for name, sub in parser._subparsers._group_actions[0].choices.items():
        yield from _leaves(sub, (*path, name))


LEAVES = dict(_leaves(build_parser()))


@pytest.mark.parametrize("path", list(LEAVES), ids=[" ".join(p) for p in LEAVES])
def test_every_command_says_what_it_reads_writes_and_shows_an_example(path):
    sub = LEAVES[path]
    text = sub.format_help()
    assert "Reads" in text and ("example:" in text or "examples:" in text) and f"demcal {' '.join(path)} " in text, text
    for action in sub._actions:
        if action.dest != "help":
            assert action.help, f"{' '.join(path)} {action.dest} has no help text"


def test_status_json_is_one_object_and_the_same_from_any_directory(engine, tmp_path):
    project = tmp_path / "project"
    (project / "studies").mkdir(parents=True)
    (project / "pyproject.toml").write_text("")
    from tests.conftest import small_study_text

    study = project / "studies" / "s.toml"
    study.write_text(small_study_text(name="anywhere", seeds="[1, 2]"))
    cmd = [sys.executable, "-m", "demcal.cli", "status", str(study), "--json"]
    outputs = []
    for cwd in (project, tmp_path, project / "studies"):
        out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=True).stdout
        outputs.append(json.loads(out))
    assert outputs[0] == outputs[1] == outputs[2]
    assert outputs[0]["runs_dir"] == str(project / "runs" / "anywhere")
    assert outputs[0]["exists"] is False and outputs[0]["counts"] == {"pending": 2}
    text = subprocess.run(cmd[:-1], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert "no runs folder at" in text and "nothing has run yet" in text


def test_status_without_liggghts_plans_with_the_build_the_folders_record(engine, write_study, tmp_path, capsys,
                                                                        monkeypatch):
    """A cluster's login node need not have LIGGGHTS: `demcal status` had stopped there, though run ids
    need only the build's version, which every prepared folder records."""
    study, runs = write_study(seeds="[1, 2]"), tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    here = json.loads(capsys.readouterr().out)
    monkeypatch.setenv("DEMCAL_LIGGGHTS", "no-liggghts-on-this-node")
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["runs"] == here["runs"] and "planned with the build" in captured.err
    # Where no folder records a build there is nothing to plan with: the engine's own error.
    assert main(["status", str(study), "--runs-dir", str(tmp_path / "elsewhere")]) == 2
    assert "no-liggghts-on-this-node" in capsys.readouterr().err


def test_compare_json(write_study, tmp_path, capsys):
    study = write_study()
    base = tmp_path / "runs" / "small"
    base.mkdir(parents=True)
    (base / "results.csv").write_text("run_id,status,point_index,replicate,seed,repose_angle_deg\n"
                                      "a,done,0,1,1,20.0\nb,done,0,2,2,22.0\n")
    measured = tmp_path / "m.csv"
    measured.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39.08\n")
    capsys.readouterr()
    assert main(["compare", str(study), "--runs-dir", str(tmp_path / "runs"), "--measurements", str(measured),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    row = out["comparison"][0]
    assert row["sim_mean"] == pytest.approx(21.0) and row["meas_mean"] == pytest.approx(39.08)
    assert row["meas_se"] is None  # one measured value has no standard error
    assert out["written"].endswith("comparison.csv")


def test_readme_command_table_matches_the_help_texts():
    """Every command is in the README's table, with its own one-line help, and every option the
    table shows exists."""
    import re

    table = {}
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Commands"):text.index("## Documentation")]
    for usage, summary in re.findall(r"^\| `(demcal [^`]+)` \| (.+?) \|$", section, re.MULTILINE):
        table[usage.split()[1]] = (usage, summary)
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    assert sorted(table) == sorted(commands)
    for name, sub in commands.items():
        usage, summary = table[name]
        help_line = next(a.help for a in parser._subparsers._group_actions[0]._choices_actions if a.dest == name)
        assert summary == help_line, name
        options = {o for a in sub._actions for o in a.option_strings}
        nested = sub._subparsers._group_actions[0].choices if sub._subparsers else {}
        for nested_name, nested_parser in nested.items():
            options |= {o for a in nested_parser._actions for o in a.option_strings}
            if name == "doe":
                assert nested_name in usage
        shown = set(re.findall(r"--[a-z][a-z-]*", usage))
        assert shown <= options, f"{name}: {shown - options} not an option"


def test_commands_and_options_named_in_the_docs_exist():
    import re

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices

    def options_of(sub) -> set[str]:
        out = {o for a in sub._actions for o in a.option_strings}
        if sub._subparsers:
            for nested in sub._subparsers._group_actions[0].choices.values():
                out |= options_of(nested)
        return out

    wrong = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = page.read_text()
        # Command lines in code: fenced blocks and `inline code`.
        code = re.findall(r"```.*?```", text, re.DOTALL) + re.findall(r"`([^`\n]+)`", text)
        for snippet in code:
            for match in re.finditer(r"(?:^|[\s(])demcal ([a-z][a-z-]*)([^\n|;#]*)", snippet, re.MULTILINE):
                name, rest = match.group(1), match.group(2)
                if name not in commands:
                    wrong.append(f"{page.name}: demcal {name}")
                    continue
                for option in re.findall(r"(?<![\w-])--[a-z][a-z-]+", rest):
                    if option not in options_of(commands[name]):
                        wrong.append(f"{page.name}: demcal {name} {option}")
    assert not wrong, wrong


def test_run_says_when_a_series_will_give_one_result_at_every_level(engine, tmp_path):
    from tests.conftest import SHORT_BENDING

    study = tmp_path / "speeds.toml"
    study.write_text(SHORT_BENDING + "\nspeed = [0.01, 0.02]\n")
    cmd = [sys.executable, "-m", "demcal.cli", "run", str(study), "--dry-run", "--runs-dir", str(tmp_path / "runs")]
    err = subprocess.run(cmd, capture_output=True, text=True, check=True).stderr
    assert "note: the series in speed will give one result at every level: with automatic mass scaling" in err
    study.write_text(SHORT_BENDING + "\nspeed = [0.01, 0.02]\nmass_scaling = 20.0\n")
    assert "note:" not in subprocess.run(cmd, capture_output=True, text=True, check=True).stderr


def test_an_unknown_option_is_named_by_the_command_that_was_given(capsys):
    # It had said "demcal: unrecognized arguments: --retry-faild (see demcal --help)".

    for argv, command in ((["run", "studies/demo.toml", "--retry-faild"], "demcal run"),
                          (["doe", "design", "bbd", "--factors", "x1=0:1", "--out", "d.csv", "--bogus"],
                           "demcal doe design")):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert err == f"demcal: error: {command}: unrecognized arguments: {argv[-1]} (see {command} --help)\n"
