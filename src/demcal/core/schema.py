"""The schema of study and stage files: field types, the checks of a TOML table, the shared sections.

A `Field` describes one value (kind, default, bounds, unit, choices, whether a list is a condition
series); `check_section` validates a table against a dict of fields. A new kind of file (an
experiment's section, a stage file, a cluster section) needs only these. All values are SI.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import reprlib
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from demcal.errors import DemcalError
from demcal.files import read_text_file

# A study name becomes a folder name (runs/<name>/) and reaches the decks: match it whole (fullmatch; `$`
# alone would let a final newline through) and keep it well below the file-system limit of 255 bytes.
STUDY_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
MAX_NAME_LENGTH = 100
MAX_SEEDS = 1000
# Runs of one study at most: design points x condition series x seeds, checked before they are expanded.
MAX_RUNS = 100_000


def quote(value: Any) -> str:
    """repr() cut short, for values quoted in error messages: a message stays one readable line."""
    short = reprlib.Repr()
    short.maxstring = short.maxother = 60
    return short.repr(value)


@dataclass(frozen=True)
class Field:
    """Schema of one numeric or symbolic value.

    `low`/`high` bound the value; `low_open`/`high_open` make the bound strict. `choices` restricts a
    string to known identifiers (they reach deck templates, so nothing else may). `series` allows a
    list of values: a condition series the runner expands. `note` follows a positive value out of
    range in its error (the likely slip: a density in g/cm3).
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
    note: str = ""

    @property
    def required(self) -> bool:
        return self.default is None

    def check(self, value: Any, where: str) -> Any:
        """Return the value converted to its kind, or raise a DemcalError naming `where`."""
        if self.series and isinstance(value, list):
            if not value:
                raise DemcalError(f"{where}: an empty list is not a condition series")
            out = [self.check_scalar(v, where) for v in value]
            twice = next((v for i, v in enumerate(out) if v in out[:i]), None)
            if twice is not None:
                raise DemcalError(f"{where}: {quote(twice)} is listed twice; a condition series lists each level once")
            return out
        return self.check_scalar(value, where)

    def check_scalar(self, value: Any, where: str) -> Any:
        """`check` of one value: a list is never accepted here."""
        if self.kind is str:
            if self.choices and value not in self.choices:
                raise DemcalError(f"{where}: must be one of {', '.join(self.choices)} (got {quote(value)})")
            if not isinstance(value, str):
                raise DemcalError(f"{where}: must be a string (got {quote(value)})")
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DemcalError(f"{where}: must be a number{' in ' + self.unit if self.unit else ''} "
                              f"(got {quote(value)})")
        if isinstance(value, int) and abs(value) > 2**63:
            # TOML integers are 64-bit; a longer literal would overflow the float conversions below.
            raise DemcalError(f"{where}: {value} is out of range")
        if not math.isfinite(value):
            raise DemcalError(f"{where}: must be finite (got {quote(value)})")
        if self.kind is int:
            if float(value) != int(value):
                raise DemcalError(f"{where}: must be a whole number (got {quote(value)})")
            value = int(value)
        else:
            value = float(value)
        # The unit beside both numbers: a length in mm or a modulus in MPa reads as what it is.
        unit = f" {self.unit}" if self.unit and self.unit != "-" else ""
        note = f"; {self.note}" if self.note else ""
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            slip = note if value > 0 else ""  # a zero or a negative value is no unit slip
            raise DemcalError(f"{where}: must be {'>' if self.low_open else '>='} {self.low:.10g}{unit} "
                              f"(got {value:.10g}{unit}){slip}")
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            if not note and self.unit == "m" and (self.low is None or value / 1000 >= self.low) \
                    and value / 1000 <= self.high:
                note = f"; a length in mm? It is in m ({value / 1000:.10g} m)"
            # A value just past 1 (a restitution of 1.2) is a slip past the bound, not 1.2 %.
            elif not note and self.high == 1 and 2 <= value <= 100 and (self.low is None or value / 100 >= self.low):
                note = f"; a fraction in percent? It is a fraction ({value / 100:.10g})"
            # Ten digits: 1000001 against a bound of 1e6 must not read "(got 1e+06)".
            raise DemcalError(f"{where}: must be {'<' if self.high_open else '<='} {self.high:.10g}{unit} "
                              f"(got {value:.10g}{unit}){note}")
        return value


MATERIAL = {
    # The lower bounds lie far below any granular material and far above the same value in g/cm3 or MPa.
    "density": Field(low=10, unit="kg/m3", doc="particle or wall density",
                     note="a density in g/cm3? 1 g/cm3 is 1000 kg/m3"),
    "poisson_ratio": Field(low=0, high=0.5, high_open=True, doc="Poisson's ratio"),
    "shear_modulus": Field(low=1e3, unit="Pa", doc="shear modulus G; E = 2 G (1 + nu)",
                           note="a modulus in MPa? 1 MPa is 1e6 Pa"),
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
    "wall_cohesion_energy_density": Field(default=0.0, low=0, unit="J/m3",
                                          doc="SJKR cohesion energy density between particles and steel walls"),
    "plate_friction_ratio": Field(default=1.0, low=0, high=10, low_open=True,
                                  doc="static friction on the base plate over that on the other steel walls"),
    "segment_length_spread": Field(default=0.0, low=0, high=0.9, high_open=True,
                                   doc="relative spread of segment lengths: thirds of the segments are "
                                       "(1 - s), 1 and (1 + s) times segment_length"),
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
    "template": Field(str, default="", doc="the study's own deck template, relative to the study file "
                                           "(default: the experiment's shipped one)"),
}


def nearest(name: Any, known: Iterable[str]) -> str | None:
    """The known name a misspelt `name` most likely meant (difflib's ratio 0.6 or more), else None."""
    near = difflib.get_close_matches(str(name), [k for k in known if k != name], n=1, cutoff=0.6)
    return near[0] if near else None


def did_you_mean(name: Any, known: Iterable[str]) -> str:
    """" (did you mean 'x'?)" for the known name `name` most likely meant, "" where none is near."""
    near = nearest(name, known)
    return f" (did you mean {near!r}?)" if near else ""


def check_section(raw: Any, schema: Mapping[str, Field], where: str, also: Sequence[str] = (),
                  hint: str = "") -> dict[str, Any]:
    """Validate one TOML table against a schema: unknown keys (the nearest known one suggested),
    missing values, ranges; defaults filled. `also`: keys the caller checks itself, known all the same;
    `hint`: said after an unknown key's error."""
    if not isinstance(raw, dict):
        raise DemcalError(f"{where}: must be a table of key = value")
    known = [*schema, *also]
    unknown = [k for k in raw if k not in known]
    if unknown:
        near = nearest(unknown[0], known)
        near_hint = f"did you mean {near!r}? " if near else ""
        if not known:
            raise DemcalError(f"{where}: unknown key {unknown[0]!r} (this section takes no keys)")
        raise DemcalError(f"{where}: unknown key {unknown[0]!r} ({near_hint}known: {', '.join(known)})"
                          + (f"; {hint}" if hint else ""))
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
    """Parse a TOML file; DemcalError naming the file when it is missing, unreadable or malformed."""
    try:
        return tomllib.loads(read_text_file(path, what))
    except tomllib.TOMLDecodeError as err:
        raise DemcalError(f"{path}: not valid TOML: {err}") from None


def table(raw: dict[str, Any], key: str, f: str) -> dict[str, Any]:
    """The top-level table `key` of a study ({} when absent); DemcalError when it is a plain value."""
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise DemcalError(f"{f} [{key}]: must be a table of key = value (got {quote(value)})")
    return value


def tables(raw: dict[str, Any], key: str, f: str) -> dict[str, Any]:
    """A table of named sections, such as [materials.stalk]; each must itself be a table."""
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise DemcalError(f"{f} [{key}]: must be sections [{key}.NAME], not a value (got {quote(value)})")
    for name, section in value.items():
        if not isinstance(section, dict):
            raise DemcalError(f"{f} [{key}.{name}]: must be a table of key = value (got {quote(section)})")
    return value


def check_range(field: Field, rng: Any, where: str) -> tuple[Any, Any]:
    """A factor's `[low, high]`, each value checked by its field, low below high."""
    if not (isinstance(rng, list) and len(rng) == 2):
        raise DemcalError(f"{where}: give the range as [low, high]")
    low, high = (field.check(v, where) for v in rng)
    if not low < high:
        raise DemcalError(f"{where}: low must be below high (got [{low:g}, {high:g}])")
    return low, high


# A study's own switch reaches its deck template as `switches.NAME`: a plain identifier.
SWITCH_NAME_RE = re.compile(r"[a-z][a-z0-9_]*")
SWITCH = {
    "unit": Field(str, "", doc="the value's SI unit, for tables and axes"),
    "low": Field(default=math.nan, doc="lowest value the deck accepts"),
    "high": Field(default=math.nan, doc="highest value the deck accepts"),
    "doc": Field(str, "", doc="what the switch does in the deck"),
}


def switch_field(name: str, raw: Any, where: str) -> Field:
    """The field of a `[switches.NAME]` section: a `[physics]` key that the study's own deck template
    reads (as `switches.NAME`) beyond demcal's. `default` is the value at which the template renders
    the plain deck: a number (with optional `low`, `high`, `unit`, and `integer = true` for a whole
    number), or a string with its `choices`."""
    if not SWITCH_NAME_RE.fullmatch(name):
        raise DemcalError(f"{where}: a switch's name is lower-case letters, digits and '_', starting with a "
                          f"letter (got {quote(name)}); the template reads it as switches.NAME")
    if name in PHYSICS:
        raise DemcalError(f"{where}: {name} is one of demcal's own [physics] keys (docs/study-file.md); "
                          "give your switch another name")
    if name in dir(dict):
        # Jinja reads an attribute before a key: switches.values would be the dict's method, not the value.
        raise DemcalError(f"{where}: {name} is a method of the mapping the template reads switches from, so "
                          f"switches.{name} would not be the value; give your switch another name")
    if not isinstance(raw, dict) or "default" not in raw:
        raise DemcalError(f"{where}: give default = the value at which the template renders the plain deck")
    default = raw["default"]
    if isinstance(default, str):
        choices = raw.get("choices")
        if not (isinstance(choices, list) and choices and all(isinstance(c, str) for c in choices)):
            raise DemcalError(f"{where}: a string switch needs choices = [\"...\", ...], the values its "
                              "template knows")
        spec = check_section({k: v for k, v in raw.items() if k not in ("default", "choices")},
                             {"doc": SWITCH["doc"]}, where)
        field = Field(str, default, choices=tuple(choices), doc=spec["doc"])
    else:
        integer = raw.get("integer", False)
        if not isinstance(integer, bool):
            raise DemcalError(f"{where} integer: true or false (got {quote(integer)})")
        spec = check_section({k: v for k, v in raw.items() if k not in ("default", "integer")}, SWITCH, where)
        low, high = (None if math.isnan(spec[k]) else spec[k] for k in ("low", "high"))
        if low is not None and high is not None and not low < high:
            raise DemcalError(f"{where}: low must be below high (got {low:g}, {high:g})")
        # A whole number only where asked for: `default = 0` is also how a float switch is written.
        field = Field(int if integer else float, low=low, high=high, unit=spec["unit"], doc=spec["doc"])
    return dataclasses.replace(field, default=field.check(default, f"{where} default"))


def physics_fields(experiment: Any) -> dict[str, Field]:
    """The `[physics]` schema of a study of `experiment`: demcal's keys and the study's own switches
    (`Experiment.switches`, from its `[switches]` sections)."""
    return {**PHYSICS, **getattr(experiment, "switches", {})}


def parameter_fields(experiment: Any) -> dict[str, Field]:
    """Schema of every value a factor may vary, by dotted path (e.g. contacts.stalk-stalk.restitution)."""
    out: dict[str, Field] = {}
    for mat in experiment.materials:
        out.update({f"materials.{mat}.{k}": f for k, f in MATERIAL.items()})
    for pair in experiment.contact_pairs:
        out.update({f"contacts.{pair}.{k}": f for k, f in CONTACT.items()})
    out.update({f"physics.{k}": f for k, f in physics_fields(experiment).items() if f.kind is not str})
    out.update({f"conditions.{k}": f for k, f in experiment.conditions.items() if f.kind is not str})
    return out


def parameter_units(experiment: Any) -> dict[str, str]:
    """The SI unit of every parameter path of `parameter_fields` ("-" where it has none), for the
    tables, axes and files that name a parameter by its path."""
    return {path: f.unit or "-" for path, f in parameter_fields(experiment).items()}
