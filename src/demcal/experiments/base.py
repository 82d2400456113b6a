"""The interface every experiment implements, in the spirit of a file-based calculator:
`inputs` writes nothing but returns every input file of a run; `read_responses` reads its outputs.

The runner hashes the inputs (plus the engine version) into the run id, writes them into the run
directory, runs the engine there and then calls `read_responses`.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar

from demcal.core.schema import Field, quote
from demcal.core.study import Case
from demcal.engine import deck
from demcal.errors import DemcalError

# A thermo line of LIGGGHTS: the step count first, then numbers (decks print `thermo_style custom step ...`).
THERMO_LINE = re.compile(rb"^[ \t]*(\d+)(?:[ \t]+[-+0-9.eEnaif]+){2,}[ \t\r]*$", re.MULTILINE)


class RunFailed(Exception):
    """A run finished but its output is unusable; `reason` says why, in one line."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# A message line the decks print (`print "demcal: ..."`): the figures a run reports besides its dumps.
LOG_LINE = re.compile(r"^demcal: (.+)$", re.MULTILINE)


def read_messages(run_dir: Path) -> list[str]:
    """The deck's own `demcal: ...` lines of a run's log; RunFailed when there is no log to read."""
    try:
        return LOG_LINE.findall((run_dir / "log.liggghts").read_text(errors="replace"))
    except OSError as err:
        raise RunFailed(f"the engine's log cannot be read: {err.strerror or err}") from None


def log_value(messages: list[str], key: str) -> float:
    """The number at the end of the deck's `demcal: <key> <number>` line."""
    for m in messages:
        if m.startswith(key):
            try:
                return float(m.split()[-1])
            except ValueError:
                raise RunFailed(f"the log's 'demcal: {key}' line ends in no number: {m!r}") from None
    raise RunFailed(f"the log has no 'demcal: {key}' line: the deck did not reach that point")


def log_count(messages: list[str], key: str) -> int:
    """`log_value` of a count."""
    return int(log_value(messages, key))


def last_thermo_step(log: Path, tail_bytes: int = 16384) -> int | None:
    """The step of the last thermo line in the tail of a LIGGGHTS log, or None."""
    try:
        with open(log, "rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - tail_bytes))
            steps = THERMO_LINE.findall(fh.read())
    except OSError:
        return None
    return int(steps[-1]) if steps else None


class Experiment:
    """Base class: a simulated lab test.

    Subclasses set the class attributes and implement `inputs` and `read_responses`; `check` adds
    cross-field validation of a resolved case (raise DemcalError naming the key and the file).
    """

    name: ClassVar[str]
    template: str  # the deck template: a file of the templates folder, or of `template_folder` (a study's own)
    materials: ClassVar[tuple[str, ...]]
    contact_pairs: ClassVar[tuple[str, ...]]
    conditions: ClassVar[dict[str, Field]]
    responses: ClassVar[dict[str, str]]  # response name -> unit and meaning, for CSV docs
    # The [physics] keys the experiment's inputs use; a study may set no other key to a value other
    # than its default, since the switch would change nothing.
    physics: tuple[str, ...] = ()
    # A study's own [physics] switches ([switches.NAME] sections) and their fields: its template reads
    # them as `switches.NAME`. Empty on the registry's experiments; `for_study` makes a study's copy.
    switches: Mapping[str, Field] = MappingProxyType({})
    template_folder: Path | None = None  # a study's own template's folder (`for_study`); None: demcal's
    # Responses a run may leave unmeasured (None) without failing, with a flag response saying so.
    optional_responses: ClassVar[tuple[str, ...]] = ()
    # Condition series worth measuring to trace a misfit to its cause: name -> what it varies.
    series: ClassVar[dict[str, str]] = {}
    # Whether the deck has no random element: every seed gives the same run, so the simulation
    # noise is zero rather than unknown where no replicates estimate it.
    deterministic: ClassVar[bool] = False

    def check(self, case: Case, where: str) -> None:
        """Validate a resolved case beyond the per-key schema."""

    def response_limits(self, response: str) -> tuple[float, float] | None:
        """The physical range of a response, from the unit its name ends in: an angle (`_deg`) lies in
        [0, 90] deg; a length (`_m`) in [0, 10] m, since no lab rig measures more and a length in mm
        mostly lies above it; a force (`_N`), a stiffness (`_N_per_m`) or a time (`_s`) is a magnitude
        >= 0; a fraction (a name with `fraction` in it) lies in [0, 1]. None where the name says
        nothing. A measurement outside its range is an input error (a sign convention, a unit), not a
        misfit."""
        if response.endswith("_deg"):
            return 0.0, 90.0
        if response.endswith(("_N", "_N_per_m", "_s")):  # before `_m`, which `_N_per_m` also ends in
            return 0.0, math.inf
        if response.endswith("_m"):
            return 0.0, 10.0
        if "fraction" in response.split("_"):
            return 0.0, 1.0
        return None

    def check_response(self, response: str, value: Any, where: str) -> float:
        """A measured, target or reference value of a response (a number), checked against its
        physical range (`response_limits`): a target angle of 95 deg or a negative force would spend a
        whole stage on a value no run can give, and a measurement outside its range (a sign convention,
        a unit) would read as a misfit. (A length in mm below 10, e.g. a 5 mm heap, still passes.)"""
        value = Field().check_scalar(value, where)
        bounds = self.response_limits(response)
        if bounds is not None and not bounds[0] <= value <= bounds[1]:
            low, high = bounds
            extent = f"[{low:g}, {high:g}]" if math.isfinite(high) else f"[{low:g}, inf)"
            raise DemcalError(f"{where}: {response} = {value:g} is outside its physical range {extent}: "
                              "check the sign convention and the unit its name gives")
        return value

    def condition_words(self, values: Mapping[str, Any]) -> str:
        """"cylinder_inner_diameter = 0.055 m, segments = 80": condition values in words, each with the
        unit of its field (`conditions`) where it has one."""
        def unit(name: str) -> str:
            u = self.conditions[name].unit if name in self.conditions else ""
            return "" if u in ("", "-") else f" {u}"
        return ", ".join(f"{k} = {float(v):g}{unit(k)}" for k, v in values.items())

    def inert_series(self, conditions: Mapping[str, Any]) -> dict[str, str]:
        """The condition series (of `series`) whose levels cannot change the responses under these
        conditions (a study's resolved `[<experiment>]` values), each with the reason in words. A series
        the deck does not respond to tests nothing in the model: the diagnosis never asks for it, and
        says so where the measurements vary it."""
        return {}

    def series_for(self, conditions: Mapping[str, Any]) -> dict[str, str]:
        """The condition series worth suggesting to a study with these conditions (name -> what it
        varies): `series` without the inert ones (`inert_series`) and without any the study could
        vary only by rewriting another key it sets."""
        inert = self.inert_series(conditions)
        return {name: what for name, what in self.series.items() if name not in inert}

    def for_study(self, template: Path | None, switches: Mapping[str, Field], where: str) -> Experiment:
        """This experiment for a study that brings its own deck template (`template`, a copy of the
        shipped one) or declares its own `[physics]` switches (`core.schema.switch_field`): these are
        honoured like demcal's own, and handed to the template as `switches.NAME`. DemcalError where
        the template never reads one (a misspelt or forgotten switch would change nothing) or a
        string choice could not reach a deck. `where` names the study file."""
        study_spec = copy.copy(self)
        if template is not None:
            study_spec.template, study_spec.template_folder = template.name, template.parent
        path = (study_spec.template_folder or deck.template_dir()) / study_spec.template
        read = deck.keys_read(study_spec.template, "switches", study_spec.template_folder)
        undeclared = sorted(read - set(switches))
        if undeclared:
            raise DemcalError(f"{where}: the template {path} reads switches.{undeclared[0]}, which the study does "
                              f"not declare: add a [switches.{undeclared[0]}] section (docs/study-file.md)")
        for name, spec in switches.items():
            if name not in read:
                own = ("" if template is not None else
                       "; copy it beside the study, add the switch there and name the copy in [study] template")
                raise DemcalError(f"{where} [switches.{name}]: the template {path} never reads switches.{name} "
                                  f"(in a Jinja expression of the file or of one it includes), so the switch "
                                  f"would change nothing{own} (docs/effects.md)")
            for choice in spec.choices:
                deck.check_context(choice, f"{where} [switches.{name}] choice")
        study_spec.switches = dict(switches)
        study_spec.physics = (*self.physics, *switches)
        return study_spec

    def plain_deck_difference(self, case: Case, shipped: Experiment) -> str | None:
        """Where this experiment's own template, with the study's switches at their defaults, renders
        another deck for `case` than the shipped template (`shipped`, the registry's experiment):
        "line N: '...' against '...'"; None where the two decks are the same text."""
        plain = dataclasses.replace(case, physics={**case.physics, **{k: f.default for k, f in self.switches.items()}})
        own, ref = self.inputs(plain)["in.deck"], shipped.inputs(plain)["in.deck"]
        if own == ref:
            return None
        pairs = itertools.zip_longest(own.split("\n"), ref.split("\n"))
        line, (mine, theirs) = next((n, p) for n, p in enumerate(pairs, start=1) if p[0] != p[1])
        mine, theirs = ("the end of the file" if text is None else quote(text) for text in (mine, theirs))
        return f"line {line}: {mine} against {theirs}"

    def render_deck(self, case: Case, context: Mapping[str, Any]) -> str:
        """The run's `in.deck`: the template rendered with `context` and the study's own switches
        (`switches`, their values in `case.physics`)."""
        return deck.render(self.template, {**context, "switches": {k: case.physics[k] for k in self.switches}},
                           self.template_folder)

    def inputs(self, case: Case) -> dict[str, str]:
        """Every input file of the run: relative path -> text. Must contain `in.deck`."""
        raise NotImplementedError

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        """Responses of a finished run; raise RunFailed when the output is unusable."""
        raise NotImplementedError

    def limit_failure(self, responses: Mapping[str, float], wall_time_s: float | None,
                      numerics: Mapping[str, float]) -> str | None:
        """Why a run breaks the limits of `numerics` (max_lost_fraction, timeout, and the phases' time
        caps where a run records `settled`), from its recorded figures, or None. Applied when a run
        finishes and again whenever results are read, since limits are not part of the run's hash."""
        if responses.get("settled") == 0:
            # Measured mid-slump, or lifted while the pour still fell: not the test, though it reads like one.
            return ("the particles had not come to rest when a phase reached its time cap: raise "
                    "max_fill_time or max_settle_time in [numerics]")
        lost = responses.get("lost_fraction")
        if lost is not None and lost > numerics["max_lost_fraction"]:
            return (f"{100 * lost:.1f}% of the particles left the domain (limit "
                    f"{100 * numerics['max_lost_fraction']:.1f}%): enlarge the rig or check the contacts")
        if wall_time_s is not None and wall_time_s > numerics["timeout"]:
            return f"timeout: the run took {wall_time_s:.0f} s, over the limit of {numerics['timeout']:g} s"
        return None

    def progress(self, run_dir: Path, case: Case) -> str:
        """A few words on how far a running run has got, from its log (for the progress line):
        by default the engine's last thermo step."""
        step = last_thermo_step(run_dir / "log.liggghts")
        return f"step {step}" if step is not None else "starting"

    def plot(self, run_dir: Path, path: Path, title: str) -> None:
        """Write a PNG showing the run's result (heap profile, force curve); RunFailed if impossible."""
        raise RunFailed(f"experiment {self.name} has no plot")

    def condition_figures(self, runs: Sequence[tuple[int, str, Path]], out: Path, slug: str, title: str,
                          target: Mapping[str, float]) -> tuple[list[tuple[Path, str]], list[str]]:
        """The PNG figures of one condition's finished runs (seed, run id, run folder) written into
        `out` (file names start with `slug`), with their captions, and a line for each run that could
        not be drawn. `target` holds the measured means of the condition's responses. By default one
        `plot` per run; an experiment with a figure over all its seeds overrides this."""
        figures, problems = [], []
        for seed, run_id, run_dir in runs:
            png = out / f"{self.name}-{slug}-seed{seed}.png"
            try:
                self.plot(run_dir, png, title=f"{title}, seed {seed}")
            except (RunFailed, DemcalError) as err:
                problems.append(f"seed {seed} (run {run_id}): {getattr(err, 'reason', err)}")
                continue
            figures.append((png, f"{title}, seed {seed} (run {run_id})"))
        return figures, problems
