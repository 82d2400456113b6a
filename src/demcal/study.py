"""The study file: loading, validation and expansion into fully resolved cases.

A study is a TOML file (see docs/study-file.md). Loading checks every key against a schema and raises
one DemcalError naming the file, the section and the key, so nothing runs on a bad study. A loaded
`Study` holds plain validated values; `Study.cases()` crosses design points, condition series and
replicate seeds into `Case` objects, each of which determines one engine run completely.
All values are SI: m, s, kg, Pa, J/m3, N/m3.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from demcal.errors import DemcalError

STUDY_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# More engine runs than any calibration needs (the paper's largest stage is a few hundred); a study
# above it is almost surely a typo, and expanding it would exhaust memory before anything runs.
MAX_RUNS = 100_000


@dataclass(frozen=True)
class Field:
    """Schema of one numeric or symbolic value.

    `low`/`high` bound the value; `low_open`/`high_open` make the bound strict. `choices` restricts a
    string to known identifiers (they reach deck templates, so nothing else may). `series` allows a
    list of values: a condition series the runner expands.
    """

    kind: type = float
    default: Any = None
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    unit: str = ""
    doc: str = ""
    series: bool = False

    @property
    def required(self) -> bool:
        return self.default is None

    def check(self, value: Any, where: str) -> Any:
        """Return the value converted to its kind, or raise a DemcalError naming `where`."""
        if self.series and isinstance(value, list):
            if not value:
                raise DemcalError(f"{where}: an empty list is not a condition series")
            return [self.check(v, where) for v in value]
        if self.kind is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise DemcalError(f"{where}: must be one of {', '.join(self.choices)} (got {value!r})")
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DemcalError(f"{where}: must be a number{' in ' + self.unit if self.unit else ''} "
                              f"(got {value!r})")
        if self.kind is int:
            if float(value) != int(value):
                raise DemcalError(f"{where}: must be a whole number (got {value!r})")
            value = int(value)
        else:
            value = float(value)
        if not math.isfinite(value):
            raise DemcalError(f"{where}: must be finite (got {value!r})")
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            raise DemcalError(f"{where}: must be {'>' if self.low_open else '>='} {self.low:g} "
                              f"(got {value:g})")
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            raise DemcalError(f"{where}: must be {'<' if self.high_open else '<='} {self.high:g} "
                              f"(got {value:g})")
        return value


MATERIAL = {
    "density": Field(low=0, low_open=True, unit="kg/m3", doc="particle or wall density"),
    "poisson_ratio": Field(low=0, high=0.5, high_open=True, doc="Poisson's ratio"),
    "shear_modulus": Field(low=0, low_open=True, unit="Pa", doc="shear modulus G; E = 2 G (1 + nu)"),
}
CONTACT = {
    "restitution": Field(low=0, high=1, low_open=True, doc="coefficient of restitution, in (0, 1]"),
    "static_friction": Field(low=0, doc="coefficient of static (sliding) friction"),
    "rolling_friction": Field(low=0, default=0.0, doc="coefficient of rolling friction"),
}
PHYSICS = {
    "rolling_friction_model": Field(str, "epsd2", choices=("off", "cdt", "epsd2"),
                                    doc="LIGGGHTS rolling-friction model"),
    "cohesion": Field(str, "off", choices=("off", "sjkr"), doc="cohesion model"),
    "cohesion_energy_density": Field(default=0.0, low=0, unit="J/m3",
                                     doc="SJKR cohesion energy density between like particles"),
}
NUMERICS = {
    "timestep_fraction": Field(default=0.35, low=0, high=0.5, low_open=True,
                               doc="timestep as a fraction of the Rayleigh time"),
    "settle_velocity": Field(default=0.01, low=0, low_open=True, unit="m/s",
                             doc="RMS clump speed below which the bulk counts as at rest"),
    "check_interval": Field(default=0.01, low=0, low_open=True, unit="s",
                            doc="simulated time between settle checks"),
    "min_phase_time": Field(default=0.1, low=0, unit="s", doc="shortest fill or settle phase"),
    "pour_fraction": Field(default=0.06, low=0, high=0.3, low_open=True,
                           doc="solid fraction of the pouring slab filled by each wave (repose)"),
    "max_fill_time": Field(default=2.0, low=0, low_open=True, unit="s", doc="cap on the fill phase"),
    "max_settle_time": Field(default=3.0, low=0, low_open=True, unit="s", doc="cap on the settle phase"),
    "timeout": Field(default=3600.0, low=0, low_open=True, unit="s", doc="wall-clock limit per run"),
    "max_lost_fraction": Field(default=0.02, low=0, high=1,
                               doc="fraction of particles lost from the domain above which a run fails"),
}
STUDY = {
    "name": Field(str, doc="study name: runs go to runs/<name>/"),
    "experiment": Field(str, doc="experiment to run"),
    "description": Field(str, default=""),
    "replicates": Field(int, default=1, low=1, high=1000, doc="replicate seeds 1..N if seeds is not given"),
    "measurements": Field(str, default="", doc="measurements CSV, relative to the study file"),
}


def _experiments() -> Mapping[str, Any]:
    # Imported late: experiments import this module for Field and Case.
    from demcal.experiments import EXPERIMENTS

    return EXPERIMENTS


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
    cluster: Any = None  # demcal.slurm.ClusterResources of the [cluster] section (used by --backend slurm)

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

    def design_points(self) -> list[dict[str, float]]:
        """Factor values of each design point, in actual units ([{}] when the study has no factors)."""
        from demcal.design import design_points

        return design_points(self)

    def cases(self) -> list[Case]:
        """Design points x condition series x replicate seeds, in that nesting order."""
        points = self.design_points()
        series = math.prod(len(v) for v in self.conditions.values() if isinstance(v, list))
        total = len(points) * series * len(self.seeds)
        if total > MAX_RUNS:
            raise DemcalError(f"{self.path}: {total} runs ({len(points)} design points x {series} "
                              f"conditions x {len(self.seeds)} seeds) is more than {MAX_RUNS}; "
                              "shorten the series or the seeds")
        out = []
        for index, point in enumerate(points):
            for conditions in self.condition_series:
                for replicate, seed in enumerate(self.seeds, start=1):
                    out.append(self.case(point, conditions, seed, replicate, index))
        return out

    def case(self, point: Mapping[str, float], conditions: Mapping[str, Any], seed: int,
             replicate: int = 1, point_index: int = 0) -> Case:
        """Resolve one run: apply a design point's factor values and check the result."""
        # Two levels of plain values: copying them by hand is ten times faster than deepcopy.
        values = {"materials": {k: dict(v) for k, v in self.materials.items()},
                  "contacts": {k: dict(v) for k, v in self.contacts.items()},
                  "physics": dict(self.physics), "numerics": dict(self.numerics),
                  "conditions": dict(conditions)}
        for name, value in point.items():
            _set_path(values, name, value, self.path)
        case = Case(study=self.name, experiment=self.experiment, seed=seed, replicate=replicate,
                    point=dict(point), point_index=point_index, **values)
        _experiments()[self.experiment].check(case, str(self.path))
        return case


def parameter_fields(experiment: Any) -> dict[str, Field]:
    """Schema of every value a factor may vary, by dotted path (e.g. contacts.stalk-stalk.restitution)."""
    out: dict[str, Field] = {}
    for mat in experiment.materials:
        out.update({f"materials.{mat}.{k}": f for k, f in MATERIAL.items()})
    for pair in experiment.contact_pairs:
        out.update({f"contacts.{pair}.{k}": f for k, f in CONTACT.items()})
    out["physics.cohesion_energy_density"] = PHYSICS["cohesion_energy_density"]
    out.update({f"conditions.{k}": f for k, f in experiment.conditions.items() if f.kind is not str})
    return out


def _set_path(values: dict[str, Any], dotted: str, value: float, path: Path) -> None:
    section, _, rest = dotted.partition(".")
    if section == "conditions":
        values["conditions"][rest] = value
        return
    if section in ("materials", "contacts"):
        name, _, key = rest.partition(".")
        values[section][name][key] = value
        return
    values[section][rest] = value


def check_section(raw: Any, schema: Mapping[str, Field], where: str,
                  extra: Callable[[str], bool] | None = None) -> dict[str, Any]:
    """Validate one TOML table against a schema: unknown keys, missing values, ranges; defaults filled."""
    if not isinstance(raw, dict):
        raise DemcalError(f"{where}: must be a table of key = value")
    unknown = [k for k in raw if k not in schema and not (extra and extra(k))]
    if unknown:
        raise DemcalError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(schema)})")
    out = {}
    for key, spec in schema.items():
        if key in raw:
            out[key] = spec.check(raw[key], f"{where} {key}")
        elif spec.required:
            raise DemcalError(f"{where}: missing value {key!r}{' (' + spec.doc + ')' if spec.doc else ''}")
        else:
            out[key] = spec.default
    return out


def read_toml(path: Path, what: str = "study file") -> dict[str, Any]:
    """Parse a TOML file; DemcalError naming the file when it is missing or malformed."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise DemcalError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as err:
        raise DemcalError(f"{path}: not valid TOML: {err}") from None


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; raise DemcalError (exit code 2) on the first problem."""
    path = Path(path)
    return parse_study(read_toml(path), path)


def parse_study(raw: dict[str, Any], path: Path) -> Study:
    """Validate the parsed TOML of a study (see load_study)."""
    experiments = _experiments()
    f = str(path)
    known = {"study", "materials", "contacts", "physics", "numerics", "factors", "design", "targets", "cluster",
             *experiments}
    unknown = [k for k in raw if k not in known]
    if unknown:
        raise DemcalError(f"{f}: unknown section [{unknown[0]}] (known: {', '.join(sorted(known))})")
    if "study" not in raw:
        raise DemcalError(f"{f}: missing section [study]")
    head = check_section(raw["study"], STUDY, f"{f} [study]", extra=lambda k: k == "seeds")
    if not STUDY_NAME_RE.match(head["name"]):
        raise DemcalError(f"{f} [study] name: use letters, digits, '_', '-', '.' (got {head['name']!r})")
    if head["experiment"] not in experiments:
        raise DemcalError(f"{f} [study] experiment: must be one of {', '.join(experiments)} "
                          f"(got {head['experiment']!r})")
    experiment = experiments[head["experiment"]]
    seeds = _check_seeds(raw["study"].get("seeds"), head["replicates"], f"{f} [study] seeds")

    mats_raw = raw.get("materials", {})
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

    cont_raw = raw.get("contacts", {})
    contacts = {}
    for pair in experiment.contact_pairs:
        if pair not in cont_raw:
            raise DemcalError(f"{f}: missing section [contacts.{pair}]")
        contacts[pair] = check_section(cont_raw[pair], CONTACT, f"{f} [contacts.{pair}]")
    extra_pairs = [p for p in cont_raw if p not in experiment.contact_pairs]
    if extra_pairs:
        raise DemcalError(f"{f}: unknown contact pair [contacts.{extra_pairs[0]}] "
                          f"(known: {', '.join(experiment.contact_pairs)})")

    physics = check_section(raw.get("physics", {}), PHYSICS, f"{f} [physics]")
    numerics = check_section(raw.get("numerics", {}), NUMERICS, f"{f} [numerics]")
    conditions = check_section(raw.get(experiment.name, {}), experiment.conditions,
                                f"{f} [{experiment.name}]")
    for other in experiments:
        if other != experiment.name and other in raw:
            raise DemcalError(f"{f}: section [{other}] does not belong to experiment {experiment.name}")

    params = parameter_fields(experiment)
    factors = {}
    for name, rng in raw.get("factors", {}).items():
        where = f"{f} [factors] {name}"
        if name not in params:
            raise DemcalError(f"{where}: not a parameter of this study (e.g. {', '.join(list(params)[:4])})")
        if not (isinstance(rng, list) and len(rng) == 2):
            raise DemcalError(f"{where}: give the range as [low, high]")
        low, high = (params[name].check(v, where) for v in rng)
        if not low < high:
            raise DemcalError(f"{where}: low must be below high (got [{low:g}, {high:g}])")
        if name.startswith("conditions.") and isinstance(conditions.get(name[11:]), list):
            raise DemcalError(f"{where}: already a condition series in [{experiment.name}]")
        factors[name] = (low, high)

    from demcal.design import DESIGN_FIELDS

    design = check_section(raw.get("design", {}), DESIGN_FIELDS, f"{f} [design]")
    targets_raw = raw.get("targets", {})
    targets = {k: Field(doc="measured target").check(v, f"{f} [targets] {k}")
               for k, v in targets_raw.items()} if isinstance(targets_raw, dict) else {}
    measurements = (path.parent / head["measurements"]) if head["measurements"] else None
    if measurements is not None and not measurements.is_file():
        raise DemcalError(f"{f} [study] measurements: file {measurements} not found")

    study = Study(path=path, name=head["name"], experiment=experiment.name,
                  description=head["description"], materials=materials, contacts=contacts,
                  physics=physics, numerics=numerics, conditions=conditions, seeds=seeds,
                  factors=factors, design=design, measurements=measurements, targets=targets,
                  cluster=_cluster(raw.get("cluster"), f"{f} [cluster]"))
    # Resolve every run now, so a bad combination (e.g. one cylinder of a series narrower than a
    # segment) is reported before anything runs.
    study.cases()
    return study


def _cluster(raw: Any, where: str) -> Any:
    # Imported late: the Slurm module builds its schema from this module's Field.
    from demcal.slurm import ClusterResources

    return ClusterResources.from_section(raw, where)


def _check_seeds(raw: Any, replicates: int, where: str) -> list[int]:
    if raw is None:
        return list(range(1, replicates + 1))
    if not isinstance(raw, list) or not raw:
        raise DemcalError(f"{where}: give a non-empty list of whole numbers")
    seeds = [Field(int, low=0, high=10**6).check(s, where) for s in raw]
    if len(set(seeds)) != len(seeds):
        raise DemcalError(f"{where}: seeds must be distinct (got {seeds})")
    return seeds


def rayleigh_time(radius: float, density: float, shear_modulus: float, poisson_ratio: float) -> float:
    """Rayleigh wave time of a sphere (s): pi r sqrt(rho / G) / (0.1631 nu + 0.8766)."""
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def youngs_modulus(material: Mapping[str, float]) -> float:
    """Young's modulus (Pa) of an isotropic material from its shear modulus and Poisson's ratio."""
    return 2.0 * material["shear_modulus"] * (1.0 + material["poisson_ratio"])

