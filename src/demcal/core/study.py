"""The study file: loading, validation and expansion into fully resolved cases.

A study is a TOML file (see docs/study-file.md). Loading checks every key against a schema and raises
one DemcalError naming the file, the section and the key, so nothing runs on a bad study. A loaded
`Study` holds plain validated values; `Study.cases()` crosses design points, condition series and
replicate seeds into `Case` objects, each of which determines one engine run completely.
All values are SI: m, s, kg, Pa, J/m3, N/m3.
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from demcal.core.cluster import ClusterResources
from demcal.core.design import DESIGN_FIELDS, check_design_keys, design_points
from demcal.core.schema import (
    CONTACT,
    MATERIAL,
    MAX_NAME_LENGTH,
    MAX_RUNS,
    MAX_SEEDS,
    NUMERICS,
    PHYSICS,
    STUDY,
    STUDY_NAME_RE,
    Field,
    check_range,
    check_section,
    parameter_fields,
    physics_fields,
    quote,
    read_toml,
    switch_field,
    table,
    tables,
)
from demcal.errors import DemcalError
from demcal.files import read_json_object


@dataclass(frozen=True)
class Case:
    """One fully resolved engine run: every value that determines its result, all scalars."""

    study: str
    experiment: str
    materials: dict[str, dict[str, float]]
    contacts: dict[str, dict[str, float]]
    physics: dict[str, Any]
    numerics: dict[str, float]
    conditions: dict[str, Any]
    seed: int
    replicate: int
    point: dict[str, float] = field(default_factory=dict)
    point_index: int = 0

    def contact(self, a: str, b: str) -> dict[str, float]:
        """Contact parameters of the material pair (a, b), in either order."""
        for key in (f"{a}-{b}", f"{b}-{a}"):
            if key in self.contacts:
                return self.contacts[key]
        raise DemcalError(f"study {self.study}: no [contacts.{a}-{b}] section")

    def record(self) -> dict[str, Any]:
        """JSON-ready description: what goes into params.json of the run directory."""
        return {
            "study": self.study, "experiment": self.experiment, "materials": self.materials,
            "contacts": self.contacts, "physics": self.physics, "numerics": self.numerics,
            "conditions": self.conditions, "seed": self.seed, "replicate": self.replicate,
            "point": self.point, "point_index": self.point_index,
        }


@dataclass
class Study:
    """A validated study file."""

    path: Path
    name: str
    experiment: str
    description: str
    materials: dict[str, dict[str, float]]
    contacts: dict[str, dict[str, float]]
    physics: dict[str, Any]
    numerics: dict[str, float]
    conditions: dict[str, Any]
    seeds: list[int]
    factors: dict[str, tuple[float, float]]
    design: dict[str, Any]
    measurements: Path | None
    targets: dict[str, float]
    cluster: ClusterResources = field(default_factory=ClusterResources)  # [cluster], for --backend slurm
    # The experiment, from the registry, or its copy for a study's own template or switches (`for_study`).
    spec: Any = field(default=None, repr=False, compare=False)
    # Design points held in memory (`with_points`) instead of the [design] section's; None: the section's.
    points: tuple[dict[str, float], ...] | None = field(default=None, repr=False)
    # Sections a later layer reads and validates (the diagnosis: [diagnosis], [effects.NAME]), as parsed.
    extra: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def condition_series(self) -> list[dict[str, Any]]:
        """Every combination of the conditions given as lists (one dict of scalars each)."""
        keys = [k for k, v in self.conditions.items() if isinstance(v, list)]
        base = {k: v for k, v in self.conditions.items() if not isinstance(v, list)}
        combos = itertools.product(*(self.conditions[k] for k in keys))
        return [{**base, **dict(zip(keys, combo, strict=True))} for combo in combos]

    @property
    def varied_conditions(self) -> list[str]:
        return [k for k, v in self.conditions.items() if isinstance(v, list)]

    @property
    def inert_varied(self) -> dict[str, str]:
        """The varied condition series that the experiment's deck does not respond to, with the reason
        (`Experiment.inert_series`): their levels repeat one test."""
        inert = self.spec.inert_series(self.conditions)
        return {name: inert[name] for name in self.varied_conditions if name in inert}

    def design_points(self) -> list[dict[str, float]]:
        """Factor values of each design point, in actual units ([{}] when the study has no factors)."""
        if self.points is not None:
            return [dict(p) for p in self.points]
        return design_points(self.design, self.factors, self.spec, self.path)

    def point_seeds(self, repeat: int) -> list[int]:
        """Seeds of the `repeat`-th repetition of a design point (0: its first occurrence, the study's
        seeds). A design that repeats a point (the centre points of a CCD) gets new seeds for every
        repetition, the next unused numbers above the study's seeds, so each repetition is a replicate
        run of its own rather than a copy of the first."""
        if repeat == 0:
            return list(self.seeds)
        first = max(self.seeds) + 1 + (repeat - 1) * len(self.seeds)
        return list(range(first, first + len(self.seeds)))

    def cases(self) -> list[Case]:
        """Design points x condition series x replicate seeds, in that nesting order; a repeated design
        point runs with seeds of its own (`point_seeds`)."""
        out = []
        seen: dict[tuple[tuple[str, float], ...], int] = {}
        for index, point in enumerate(self.design_points()):
            key = tuple(sorted(point.items()))
            repeat = seen.get(key, -1) + 1
            seen[key] = repeat
            seeds = self.point_seeds(repeat)
            for conditions in self.condition_series:
                for replicate, seed in enumerate(seeds, start=1):
                    out.append(self.case(point, conditions, seed, replicate, index))
        return out

    def with_points(self, points: Sequence[Mapping[str, float]], conditions: Mapping[str, Any] | None = None,
                    seeds: Sequence[int] | None = None) -> Study:
        """This study with the given design points in place of its [design] (each a dict of parameter
        path -> value in SI units), optionally one set of conditions (scalars, overriding the study's,
        so no condition series) and other seeds. Every value is checked by its field's schema and every
        run is resolved, so a bad point raises DemcalError before anything is rendered."""
        where = f"{self.path} (design point"
        if not points:
            raise DemcalError(f"{self.path}: no design points given")
        checked: list[dict[str, float]] = []
        for n, point in enumerate(points, start=1):
            row = {}
            for name, value in point.items():
                at = f"{where} {n}) {name}"
                row[name] = parameter_field(name, self.spec, self.conditions, at).check(value, at)
            checked.append(row)
        names = sorted({name for row in checked for name in row})
        if any(sorted(row) != names for row in checked):
            raise DemcalError(f"{self.path}: every design point must set the same factors ({', '.join(names)})")
        new_conditions = dict(self.conditions)
        if conditions is not None:
            for key, value in conditions.items():
                if key not in self.spec.conditions:
                    raise DemcalError(f"{self.path} [{self.experiment}] {key}: not a condition of this study")
                new_conditions[key] = self.spec.conditions[key].check_scalar(
                    value, f"{self.path} [{self.experiment}] {key}")
        new_seeds = list(self.seeds) if seeds is None else check_seeds(list(seeds), 1, f"{self.path} seeds")
        factors = {name: (min(r[name] for r in checked), max(r[name] for r in checked)) for name in names}
        study = dataclasses.replace(self, factors=factors, design={"kind": "points", "file": ""},
                                    conditions=new_conditions, seeds=new_seeds,
                                    points=tuple(checked))
        study.cases()
        return study

    def with_physics(self, physics: Mapping[str, Any]) -> Study:
        """This study with other [physics] values (a model with an effect switched on), checked by the
        [physics] schema and against what the experiment honours; every run is resolved."""
        study = dataclasses.replace(self, physics=check_physics(dict(physics), self.spec, str(self.path)))
        study.cases()
        return study

    def case(self, point: Mapping[str, float], conditions: Mapping[str, Any], seed: int,
             replicate: int = 1, point_index: int = 0) -> Case:
        """Resolve one run: apply a design point's factor values and check the result."""
        # Two levels of plain values: copying them by hand is ten times faster than deepcopy.
        values = {"materials": {k: dict(v) for k, v in self.materials.items()},
                  "contacts": {k: dict(v) for k, v in self.contacts.items()},
                  "physics": dict(self.physics), "numerics": dict(self.numerics),
                  "conditions": dict(conditions)}
        for name, value in point.items():
            _set_path(values, name, value)
        case = Case(study=self.name, experiment=self.experiment, seed=seed, replicate=replicate,
                    point=dict(point), point_index=point_index, **values)
        self.spec.check(case, str(self.path))
        return case


# Sections a study may carry for later layers; they validate them (core does not know their schema).
EXTRA_SECTIONS = ("diagnosis", "effects")


def _set_path(values: dict[str, Any], dotted: str, value: float) -> None:
    section, _, rest = dotted.partition(".")
    if section == "conditions":
        values["conditions"][rest] = value
        return
    if section in ("materials", "contacts"):
        name, _, key = rest.partition(".")
        values[section][name][key] = value
        return
    values[section][rest] = value


def not_scenarios(raw: Mapping[str, Any], f: str) -> None:
    """Refuse a scenario file (docs/scenarios.md) given where a study or stage file belongs: every section
    of one says what its diagnosis should `expect`."""
    if "study" in raw or not raw:
        return
    if all(isinstance(v, dict) and "expect" in v for v in raw.values()):
        raise DemcalError(f"{f}: a scenario file (each section says what its diagnosis should expect), not a "
                          f"study or stage file: check it with `demcal scenarios check {f}`, or give one of"
                          " its studies")


def load_study(path: str | Path, experiments: Mapping[str, Any]) -> Study:
    """Read and validate a study TOML file against the experiments of a registry (by name); raise
    DemcalError (exit code 2) on the first problem. `demcal.experiments.load_study` passes the
    registry of the built-in experiments."""
    path = Path(path)
    return parse_study(read_toml(path), path, experiments)


def parse_study(raw: dict[str, Any], path: Path, experiments: Mapping[str, Any]) -> Study:
    """Validate the parsed TOML of a study (see load_study)."""
    f = str(path)
    known = {"study", "materials", "contacts", "physics", "switches", "numerics", "factors", "design", "targets",
             "cluster", *EXTRA_SECTIONS, *experiments}
    if "stage" in raw and "study" not in raw:
        raise DemcalError(f"{f}: a stage file (it has [stage]), not a study: run it with `demcal stage {f}`")
    not_scenarios(raw, f)
    unknown = [k for k in raw if k not in known]
    if unknown:
        if not isinstance(raw[unknown[0]], dict):
            raise DemcalError(f"{f}: {unknown[0]} = ... stands outside any section: every key belongs to one "
                              f"(sections: {', '.join(sorted(known))})")
        raise DemcalError(f"{f}: unknown section [{unknown[0]}] (known: {', '.join(sorted(known))})")
    if "study" not in raw:
        raise DemcalError(f"{f}: missing section [study]")
    head = check_section(raw["study"], STUDY, f"{f} [study]", also=["seeds"])
    if not STUDY_NAME_RE.fullmatch(head["name"]):
        raise DemcalError(f"{f} [study] name: use letters, digits, '_', '-', '.', starting with a letter or "
                          f"digit (got {quote(head['name'])})")
    if len(head["name"]) > MAX_NAME_LENGTH:
        raise DemcalError(f"{f} [study] name: at most {MAX_NAME_LENGTH} characters (got "
                          f"{len(head['name'])})")
    if head["experiment"] not in experiments:
        raise DemcalError(f"{f} [study] experiment: must be one of {', '.join(experiments)} "
                          f"(got {quote(head['experiment'])})")
    experiment = experiments[head["experiment"]]
    if "seeds" in raw["study"] and "replicates" in raw["study"]:
        raise DemcalError(f"{f} [study] seeds: give seeds or replicates, not both (replicates = N means "
                          "seeds 1..N)")
    seeds = check_seeds(raw["study"].get("seeds"), head["replicates"], f"{f} [study] seeds")

    mats_raw = tables(raw, "materials", f)
    materials = {}
    for name in experiment.materials:
        if name not in mats_raw:
            raise DemcalError(f"{f}: missing section [materials.{name}] "
                              f"(experiment {experiment.name} uses {', '.join(experiment.materials)})")
        materials[name] = check_section(mats_raw[name], MATERIAL, f"{f} [materials.{name}]")
    extra_mats = [m for m in mats_raw if m not in experiment.materials]
    if extra_mats:
        raise DemcalError(f"{f}: unknown material [materials.{extra_mats[0]}] "
                          f"(experiment {experiment.name} uses {', '.join(experiment.materials)})")

    cont_raw = tables(raw, "contacts", f)
    contacts = {}
    for pair in experiment.contact_pairs:
        if pair not in cont_raw:
            turned = "-".join(reversed(pair.split("-")))
            also = (f" (the file has [contacts.{turned}], the same pair the other way round: name it "
                    f"[contacts.{pair}])" if turned in cont_raw else "")
            raise DemcalError(f"{f}: missing section [contacts.{pair}]{also}")
        contacts[pair] = check_section(cont_raw[pair], CONTACT, f"{f} [contacts.{pair}]")
    extra_pairs = [p for p in cont_raw if p not in experiment.contact_pairs]
    if extra_pairs:
        raise DemcalError(f"{f}: unknown contact pair [contacts.{extra_pairs[0]}] "
                          f"(known: {', '.join(experiment.contact_pairs)})")

    switches = {name: switch_field(name, section, f"{f} [switches.{name}]")
                for name, section in tables(raw, "switches", f).items()}
    template = _beside(path, head, "template")
    if template is not None or switches:
        experiment = experiment.for_study(template, switches, f)
    physics = check_physics(raw.get("physics", {}), experiment, f)
    numerics = check_section(raw.get("numerics", {}), NUMERICS, f"{f} [numerics]")
    conditions = check_section(raw.get(experiment.name, {}), experiment.conditions,
                                f"{f} [{experiment.name}]")
    for other in experiments:
        if other != experiment.name and other in raw:
            raise DemcalError(f"{f}: section [{other}] does not belong to experiment {experiment.name}")

    factors = {name: varied_range(name, rng, experiment, conditions, f"{f} [factors] {name}")
               for name, rng in table(raw, "factors", f).items()}

    design = check_section(raw.get("design", {}), DESIGN_FIELDS, f"{f} [design]")
    check_design_keys(raw.get("design", {}), design, f"{f} [design]")
    targets = {}
    for key, value in table(raw, "targets", f).items():
        if key not in experiment.responses:
            raise DemcalError(f"{f} [targets]: {key!r} is not a response of experiment {experiment.name} "
                              f"(responses: {', '.join(experiment.responses)})")
        targets[key] = experiment.check_response(key, value, f"{f} [targets] {key}")
    # Sections that are there are read: an empty [diagnosis], or [effects.*] without one, had been
    # passed over in silence (a plain comparison ran instead).
    if "diagnosis" in raw and not table(raw, "diagnosis", f):
        raise DemcalError(f"{f} [diagnosis]: an empty section; give at least parameters = {{ \"path\" = [low, high] }} "
                          "(docs/diagnosis.md), or drop it for a plain comparison")
    if "effects" in raw and "diagnosis" not in raw:
        raise DemcalError(f"{f} [effects.{next(iter(tables(raw, 'effects', f)), '')}]: effects serve a [diagnosis] "
                          "section, which the file has not; add one (docs/diagnosis.md) or drop them")
    measurements = _beside(path, head, "measurements")

    study = Study(path=path, name=head["name"], experiment=experiment.name,
                  description=head["description"], materials=materials, contacts=contacts,
                  physics=physics, numerics=numerics, conditions=conditions, seeds=seeds,
                  factors=factors, design=design, measurements=measurements, targets=targets,
                  cluster=ClusterResources.from_section(table(raw, "cluster", f), f"{f} [cluster]"),
                  spec=experiment,
                  extra={"diagnosis": table(raw, "diagnosis", f), "effects": tables(raw, "effects", f)})
    # Count the runs before expanding them (crossed lists grow fast), then resolve every run, so a bad
    # combination (e.g. one cylinder of a series narrower than a segment) is reported before anything runs.
    series = math.prod(len(v) for v in conditions.values() if isinstance(v, list))
    _check_run_count(series * len(seeds), f"{f}: the condition series x {len(seeds)} seed(s)")
    points = len(study.design_points())
    _check_run_count(points * series * len(seeds),
                     f"{f}: {points} design point(s) x {series} condition(s) x {len(seeds)} seed(s)")
    study.cases()
    return study


def _beside(path: Path, head: Mapping[str, Any], key: str) -> Path | None:
    """The file a `[study]` key names, relative to the study file `path`; None where the key is empty."""
    if not head[key]:
        return None
    named = path.parent / head[key]
    if not named.is_file():
        raise DemcalError(f"{path} [study] {key}: {named} {'is not a file' if named.is_dir() else 'not found'}")
    return named


def varied_range(name: str, rng: Any, experiment: Any, conditions: Mapping[str, Any], where: str) -> tuple[Any, Any]:
    """The checked `[low, high]` of a parameter path a design, a stage or a diagnosis varies: a parameter
    of the experiment (the nearest paths suggested), one its deck uses (a `[physics]` key it does not
    honour would change nothing), not a condition series of the study (`conditions`), each value within
    its field's limits and low below high. `where` names the file, section and key."""
    return check_range(parameter_field(name, experiment, conditions, where), rng, where)


def parameter_field(name: str, experiment: Any, conditions: Mapping[str, Any], where: str) -> Field:
    """The field of a parameter path that a design, a stage, a diagnosis or a design point sets (see
    `varied_range`); DemcalError naming `where` when the path is none the experiment's deck uses."""
    params = parameter_fields(experiment)
    if name not in params:
        near = difflib.get_close_matches(name, list(params), n=3, cutoff=0.6)
        raise DemcalError(f"{where}: not a parameter of experiment {experiment.name} ("
                          + (f"did you mean {' or '.join(near)}?" if near else
                             f"e.g. {', '.join(list(params)[:4])}; docs/study-file.md lists them") + ")")
    if name.startswith("physics.") and name[8:] not in getattr(experiment, "physics", ()):
        raise DemcalError(f"{where}: experiment {experiment.name} does not use [physics] {name[8:]}, so "
                          "varying it would change nothing; drop it")
    if name.startswith("conditions.") and isinstance(conditions.get(name[11:]), list):
        raise DemcalError(f"{where}: already a condition series in [{experiment.name}]")
    return params[name]


def check_physics(raw: Any, experiment: Any, f: str) -> dict[str, Any]:
    """The checked [physics] table of a study file `f` (or of a model with an effect switched on): every
    key by its field (demcal's and the study's own switches, `physics_fields`), defaults filled, and no
    switch the experiment does not use set to other than its default, since it would silently change
    nothing."""
    physics = check_section(raw, physics_fields(experiment), f"{f} [physics]",
                            hint="a switch of a study's own template is declared in [switches.NAME] "
                                 "(docs/study-file.md)")
    honoured = getattr(experiment, "physics", ())
    for key, value in physics.items():
        if key not in honoured and value != PHYSICS[key].default:  # a study's own switches are honoured
            uses = f"uses only {', '.join(honoured)}" if honoured else "uses no [physics] key"
            raise DemcalError(f"{f} [physics] {key}: experiment {experiment.name} does not use this switch "
                              f"({uses}), so {quote(value)} would change nothing; remove the key")
    return physics


def _check_run_count(runs: int, what: str) -> None:
    if runs > MAX_RUNS:
        raise DemcalError(f"{what} make {runs} runs, more than the {MAX_RUNS} a study may have; split it")


def check_seeds(raw: Any, replicates: int, where: str) -> list[int]:
    """The checked seeds of a study or a stage: distinct whole numbers in [0, 1e6], at most MAX_SEEDS;
    1..replicates where none are given (`raw` None)."""
    if raw is None:
        return list(range(1, replicates + 1))
    if not isinstance(raw, list) or not raw:
        raise DemcalError(f"{where}: give a non-empty list of whole numbers")
    if len(raw) > MAX_SEEDS:
        raise DemcalError(f"{where}: at most {MAX_SEEDS} seeds (got {len(raw)})")
    seeds = [Field(int, low=0, high=10**6).check(s, where) for s in raw]
    if len(set(seeds)) != len(seeds):
        raise DemcalError(f"{where}: seeds must be distinct (got {seeds})")
    return seeds


def read_record(path: Path) -> dict[str, Any]:
    """A JSON object a run folder holds (params.json, engine.txt); DemcalError naming the file."""
    if not path.exists():
        raise DemcalError(f"{path}: not found; is {path.parent} a prepared run folder?")
    return read_json_object(path, "run record")


def read_case(path: Path) -> Case:
    """The resolved case a run recorded (its params.json); DemcalError naming the file if unusable."""
    data = read_record(path)
    names = [f.name for f in dataclasses.fields(Case)]
    required = [f.name for f in dataclasses.fields(Case)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [k for k in required if k not in data]
    unknown = [k for k in data if k not in names]
    if missing or unknown:
        why = "; ".join(([f"missing {', '.join(missing)}"] if missing else [])
                        + ([f"unknown key(s) {', '.join(unknown)}"] if unknown else []))
        raise DemcalError(f"{path}: not a run description ({why}); the runner writes it when it prepares a run")
    return Case(**data)
