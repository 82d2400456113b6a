"""Malformed and hostile inputs, each through the real command line, in-process.

Every case must end in exactly one line `demcal: error: ...` on stderr that names the bad field or
file, with exit code 2, no traceback, no warning, and nothing written (no runs folder, no output).
"""

from __future__ import annotations

import gzip
import os
import warnings
from pathlib import Path

import pytest
from tests.conftest import BENDING_STAGE, SHORT_BENDING, small_study_text

from demcal.cli import main

DIR = object()  # a directory where a file is expected

REPOSE = small_study_text()
BENDING = SHORT_BENDING + "\n"
BINARY = bytes(range(256)) * 8
NOT_UTF8 = "caf\xe9 = 1\n".encode("latin-1")


def swap(old: str, new: str, text: str = REPOSE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def drop(header: str, text: str = REPOSE) -> str:
    """The text without the section `header` and its keys."""
    start = text.index(header + "\n")
    end = text.find("\n[", start + 1)
    return text[:start] + (text[end + 1:] if end >= 0 else "")


NO_MATERIALS = drop("[materials.steel]", drop("[materials.stalk]"))
NO_CONTACTS = drop("[contacts.stalk-steel]", drop("[contacts.stalk-stalk]"))
R = "contacts.stalk-stalk.restitution"
TABLE_DESIGN = '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n[design]\nkind = "table"\n' \
               'file = "design.csv"\n'
SEGMENT_DESIGN = '\n[factors]\n"conditions.segments" = [50, 100]\n[design]\nkind = "table"\n' \
                 'file = "design.csv"\n'
RUN = ["run", "{t}/study.toml", "--dry-run", "--runs-dir", "{t}/runs"]


def study(id: str, text: str | bytes, *expect: str, files: dict | None = None, argv: list[str] = RUN,
          names: str = "study.toml"):
    """A case whose study file is `text`; the message must name the file `names` and `expect`."""
    return pytest.param({"study.toml": text, **(files or {})}, argv, (names, *expect), id=id)


def design(id: str, table: str | bytes | object, *expect: str, text: str = REPOSE + TABLE_DESIGN):
    """A study with a design table: the message must name the table's file."""
    return study(id, text, *expect, files={} if table is None else {"design.csv": table}, names="design.csv")


def case(id: str, files: dict, argv: list[str], *expect: str):
    return pytest.param(files, argv, expect, id=id)


STUDY_CASES = [
    # The study file itself.
    case("study-file-missing", {}, RUN, "study.toml", "not found"),
    case("study-file-name-with-newline", {}, ["run", "{t}/bad\nname.toml", "--dry-run", "--runs-dir", "{t}/runs"],
         "bad\\nname.toml", "not found"),
    study("study-file-directory", DIR, "directory"),
    study("study-file-not-utf8", NOT_UTF8, "UTF-8"),
    study("study-file-binary", BINARY, "UTF-8"),
    study("study-file-nul-bytes", REPOSE.replace("[physics]", "[physics]\x00"), "binary", "line 28"),
    study("study-file-not-toml", "[study\nname = 1\n", "not valid TOML"),
    study("study-file-empty", "", "missing section [study]"),
    study("study-file-duplicate-key", swap('name = "small"', 'name = "small"\nname = "other"'),
          "not valid TOML"),
    # [study]
    study("study-section-as-value", "study = 5\n" + drop("[study]"), "[study]", "table"),
    study("study-array-of-tables", swap("[study]", "[[study]]"), "[study]", "table"),
    study("name-missing", swap('name = "small"\n', ""), "missing value 'name'"),
    study("name-int", swap('name = "small"', "name = 5"), "[study] name"),
    study("name-empty", swap('name = "small"', 'name = ""'), "[study] name"),
    study("name-slash", swap('name = "small"', 'name = "a/b"'), "[study] name"),
    study("name-dotdot", swap('name = "small"', 'name = "../up"'), "[study] name"),
    study("name-hidden", swap('name = "small"', 'name = ".hidden"'), "[study] name"),
    study("name-trailing-newline", swap('name = "small"', 'name = "small\\n"'), "[study] name"),
    study("name-nul", swap('name = "small"', 'name = "sm\\u0000all"'), "[study] name"),
    study("name-unicode", swap('name = "small"', 'name = "stüdy"'), "[study] name"),
    study("name-300-chars", swap('name = "small"', f'name = "{"a" * 300}"'), "[study] name", "characters"),
    study("experiment-unknown", swap('experiment = "repose"', 'experiment = "shear"'), "experiment"),
    study("experiment-int", swap('experiment = "repose"', "experiment = 3"), "experiment"),
    study("study-unknown-key", swap('name = "small"', 'name = "small"\nnmae = "x"'), "unknown key 'nmae'"),
    study("description-number", swap('name = "small"', 'name = "small"\ndescription = 5'), "description"),
    study("replicates-nan", swap("seeds = [1]", "replicates = nan"), "replicates", "finite"),
    study("replicates-inf", swap("seeds = [1]", "replicates = inf"), "replicates", "finite"),
    study("replicates-zero", swap("seeds = [1]", "replicates = 0"), "replicates", ">= 1"),
    study("replicates-negative", swap("seeds = [1]", "replicates = -2"), "replicates"),
    study("replicates-bool", swap("seeds = [1]", "replicates = true"), "replicates", "number"),
    study("replicates-string", swap("seeds = [1]", 'replicates = "3"'), "replicates", "number"),
    study("replicates-fraction", swap("seeds = [1]", "replicates = 2.5"), "replicates", "whole"),
    study("replicates-huge", swap("seeds = [1]", "replicates = 1e9"), "replicates", "<= 1000"),
    study("seeds-and-replicates", swap("seeds = [1]", "seeds = [1, 2]\nreplicates = 3"), "seeds", "replicates"),
    study("seeds-empty", swap("seeds = [1]", "seeds = []"), "seeds"),
    study("seeds-string", swap("seeds = [1]", 'seeds = "1,2"'), "seeds"),
    study("seeds-nan", swap("seeds = [1]", "seeds = [1, nan]"), "seeds", "finite"),
    study("seeds-inf", swap("seeds = [1]", "seeds = [inf]"), "seeds", "finite"),
    study("seeds-negative", swap("seeds = [1]", "seeds = [-1]"), "seeds", ">= 0"),
    # Ten digits: the bound 1e6 had read "must be <= 1e+06 (got 1e+06)".
    # A key the kind does not read had been taken without a word.
    study("design-key-of-another-kind", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n'
          '[design]\nkind = "factorial"\nlevels = 3\n', "[design] levels", "kind = 'factorial' does not read it"),
    study("seeds-one-too-many", swap("seeds = [1]", "seeds = [1000001]"), "seeds", "<= 1000000 (got 1000001)"),
    study("series-level-twice", swap("segments = 100", "segments = [100, 100]"), "segments", "100 is listed twice"),
    study("cohesion-density-with-cohesion-off", swap("[physics]", "[physics]\ncohesion_energy_density = 5e4"),
          "[physics] cohesion_energy_density", "changes nothing while cohesion = \"off\""),
    study("lift-speed-in-mm-per-s", swap("lift_speed = 0.1", "lift_speed = 50"), "lift_speed",
          "<= 2 m/s (got 50 m/s); a speed in mm/s?"),
    study("seeds-duplicate", swap("seeds = [1]", "seeds = [1, 1]"), "seeds", "distinct"),
    study("seeds-fraction", swap("seeds = [1]", "seeds = [1.5]"), "seeds", "whole"),
    study("seeds-bool", swap("seeds = [1]", "seeds = [true]"), "seeds", "number"),
    study("seeds-nested", swap("seeds = [1]", "seeds = [[1]]"), "seeds", "number"),
    study("seeds-too-many", swap("seeds = [1]", f"seeds = {list(range(1001))}"), "seeds", "1000"),
    study("study-measurements-number", swap('name = "small"', 'name = "small"\nmeasurements = 5'), "measurements"),
    study("study-measurements-missing", swap('name = "small"', 'name = "small"\nmeasurements = "m.csv"'),
          "measurements", "not found"),
    study("study-measurements-directory", swap('name = "small"', 'name = "small"\nmeasurements = "m"'),
          "measurements", "not a file", files={"m": DIR}),
    # Sections given as plain values, unknown and misplaced sections.
    study("section-unknown", swap("[physics]", "[physic]"), "unknown section [physic]"),
    study("materials-as-value", "materials = 5\n" + NO_MATERIALS, "[materials]", "sections"),
    study("contacts-as-value", "contacts = 5\n" + NO_CONTACTS, "[contacts]", "sections"),
    study("factors-as-value", "factors = 5\n" + REPOSE, "[factors]", "table"),
    study("targets-as-value", "targets = 5\n" + REPOSE, "[targets]", "table"),
    study("physics-as-value", "physics = 5\n" + drop("[physics]"), "[physics]", "table"),
    study("numerics-as-string", 'numerics = "fast"\n' + drop("[numerics]"), "[numerics]", "table"),
    study("design-as-list", "design = [1, 2]\n" + REPOSE, "[design]", "table"),
    study("repose-as-value", "repose = 5\n" + drop("[repose]"), "[repose]", "table"),
    study("material-as-value", swap("[materials.steel]\n", "[materials]\nsteel = 5\n"), "[materials.steel]",
          "table"),
    study("contact-as-value", swap("[contacts.stalk-steel]\n", "[contacts]\nstalk-steel = 3\n"),
          "[contacts.stalk-steel]", "table"),
    study("bending-section-in-repose-study", REPOSE + "\n[bending]\nspan = 0.1\n", "[bending]"),
    # [materials.*]
    study("material-missing", drop("[materials.steel]"), "[materials.steel]"),
    study("material-unknown", REPOSE + "\n[materials.wood]\ndensity = 600.0\n", "[materials.wood]"),
    study("density-nan", swap("density = 1642.0", "density = nan"), "[materials.stalk] density", "finite"),
    study("density-inf", swap("density = 1642.0", "density = inf"), "density", "finite"),
    study("density-overflowing-literal", swap("density = 1642.0", "density = 1e400"), "density", "finite"),
    study("density-negative", swap("density = 1642.0", "density = -1.0"), "density", ">= 10 kg/m3 (got -1 kg/m3)"),
    study("density-zero", swap("density = 1642.0", "density = 0"), "density", ">= 10 kg/m3 (got 0 kg/m3)"),
    study("density-string", swap("density = 1642.0", 'density = "heavy"'), "density", "number"),
    study("density-bool", swap("density = 1642.0", "density = true"), "density", "number"),
    study("density-list", swap("density = 1642.0", "density = [1642.0, 1700.0]"), "density", "number"),
    study("density-inline-table", swap("density = 1642.0", "density = {value = 1642.0}"), "density", "number"),
    study("density-date", swap("density = 1642.0", "density = 1979-05-27"), "density", "number"),
    study("density-typo", swap("density = 1642.0", "densty = 1642.0"), "unknown key 'densty' (did you mean 'density'?"),
    study("pair-turned", swap("[contacts.stalk-steel]", "[contacts.steel-stalk]"),
          "missing section [contacts.stalk-steel] (the file has [contacts.steel-stalk], the same pair the other way"),
    # The seeds are checked apart from the schema, and had been missing from the keys it listed.
    study("seeds-typo", swap("seeds = [1]", "seed = [1]"), "unknown key 'seed' (did you mean 'seeds'? known: name, "),
    study("poisson-ratio-half", swap("poisson_ratio = 0.4", "poisson_ratio = 0.5"), "poisson_ratio", "< 0.5"),
    study("shear-modulus-huge", swap("shear_modulus = 5.52e6", "shear_modulus = 1e308"), "shear_modulus"),
    study("shear-modulus-long-integer", swap("shear_modulus = 5.52e6", "shear_modulus = 99999999999999999999999"),
          "shear_modulus", "out of range"),
    # [contacts.*]
    study("contact-missing", drop("[contacts.stalk-steel]"), "[contacts.stalk-steel]"),
    study("contact-unknown-pair", REPOSE + "\n[contacts.steel-steel]\nrestitution = 0.5\n", "steel-steel"),
    study("restitution-above-one", swap("restitution = 0.551", "restitution = 1.5"), "restitution", "<= 1"),
    study("restitution-nan", swap("restitution = 0.551", "restitution = nan"), "restitution", "finite"),
    study("static-friction-negative", swap("static_friction = 0.797", "static_friction = -0.1"),
          "static_friction", ">= 0"),
    # [physics]
    study("rolling-model-injection", swap('"epsd2"', '"epsd2\\nrun 1000"'), "rolling_friction_model"),
    study("rolling-model-unknown", swap('"epsd2"', '"epsd3"'), "rolling_friction_model"),
    study("cohesion-number", swap('rolling_friction_model = "epsd2"', 'cohesion = 1'), "cohesion"),
    study("cohesion-energy-negative", swap("[physics]", "[physics]\ncohesion_energy_density = -1.0"),
          "cohesion_energy_density", ">= 0"),
    study("physics-unknown-key", swap("[physics]", "[physics]\ngravity = 9.81"), "unknown key 'gravity'"),
    # [numerics], including values whose derived step counts overflow.
    study("timestep-fraction-too-big", swap("[numerics]", "[numerics]\ntimestep_fraction = 0.9"),
          "timestep_fraction", "<= 0.5"),
    study("max-fill-time-huge", swap("max_fill_time = 0.8", "max_fill_time = 1e308"), "max_fill_time"),
    study("max-settle-time-huge", swap("max_settle_time = 1.0", "max_settle_time = 1e300"), "max_settle_time"),
    study("min-phase-time-huge", swap("[numerics]", "[numerics]\nmin_phase_time = 1e300"), "min_phase_time"),
    study("check-interval-huge", swap("[numerics]", "[numerics]\ncheck_interval = 1e308"), "check_interval"),
    study("settle-velocity-huge", swap("settle_velocity = 0.02", "settle_velocity = 1e200"), "settle_velocity"),
    study("timeout-negative", swap("[numerics]", "[numerics]\ntimeout = -1.0"), "timeout", "> 0"),
    study("max-lost-fraction-two", swap("[numerics]", "[numerics]\nmax_lost_fraction = 2"),
          "max_lost_fraction", "<= 1"),
    # [repose]
    study("segments-nan", swap("segments = 100", "segments = nan"), "[repose] segments", "finite"),
    study("segments-inf", swap("segments = 100", "segments = inf"), "segments", "finite"),
    study("segments-negative", swap("segments = 100", "segments = -5"), "segments", ">= 0"),
    study("segments-fraction", swap("segments = 100", "segments = 10.5"), "segments", "whole"),
    study("segments-huge", swap("segments = 100", "segments = 1e12"), "segments", "<= 200000"),
    study("segments-string", swap("segments = 100", 'segments = "100"'), "segments", "number"),
    study("segments-empty-series", swap("segments = 100", "segments = []"), "segments", "empty list"),
    study("segments-series-with-nan", swap("segments = 100", "segments = [100, nan]"), "segments", "finite"),
    study("segments-nested-series", swap("segments = 100", "segments = [[100]]"), "segments", "number"),
    study("segments-and-fill-mass", swap("segments = 100", "segments = 100\nfill_mass = 0.1"),
          "segments or fill_mass"),
    study("fill-mass-huge", swap("segments = 100", "fill_mass = 1e308"), "fill_mass"),
    study("lift-speed-subnormal", swap("lift_speed = 0.1", "lift_speed = 1e-310"), "lift_speed"),
    study("lift-speed-zero", swap("lift_speed = 0.1", "lift_speed = 0"), "lift_speed", "> 0"),
    study("lift-speed-series-negative", swap("lift_speed = 0.1", "lift_speed = [0.1, -0.1]"), "lift_speed"),
    study("spheres-zero", swap("segments = 100", "segments = 100\nspheres_per_segment = 0"),
          "spheres_per_segment", ">= 1"),
    study("sphere-radius-tiny", swap("segments = 100", "segments = 100\nsphere_radius = 1e-300"),
          "sphere_radius"),
    study("cylinder-huge", swap("cylinder_inner_diameter = 0.05", "cylinder_inner_diameter = 1e200")
          .replace("plate_size = 0.3", "plate_size = 1e201"), "cylinder_inner_diameter"),
    study("cylinder-too-narrow", swap("cylinder_inner_diameter = 0.05", "cylinder_inner_diameter = 0.02"),
          "cylinder_inner_diameter", "narrower"),
    study("plate-too-small", swap("plate_size = 0.3", "plate_size = 0.06"), "plate_size"),
    study("tube-overfilled", swap("segments = 100", "segments = 5000"), "[repose]", "cylinder_height"),
    study("repose-unknown-key", swap("segments = 100", "segments = 100\nsegmnets = 3"), "unknown key 'segmnets'"),
    study("series-cross-product-huge",
          swap("lift_speed = 0.1", "lift_speed = " + str([0.1 + i * 1e-4 for i in range(400)]))
          .replace("plate_size = 0.3", "plate_size = " + str([0.3 + i * 1e-4 for i in range(400)])),
          "runs", "100000"),
    # [factors] and [design]
    study("factor-unknown", REPOSE + '\n[factors]\n"contacts.stalk-stalk.stickiness" = [0.1, 0.2]\n',
          "stickiness", "not a parameter"),
    study("factor-range-reversed", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.6, 0.4]\n',
          "restitution", "low must be below high"),
    study("factor-range-scalar", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = 0.5\n',
          "restitution", "[low, high]"),
    study("factor-range-nan", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, nan]\n',
          "restitution", "finite"),
    study("factor-of-a-series", swap("lift_speed = 0.1", "lift_speed = [0.1, 0.2]")
          + '\n[factors]\n"conditions.lift_speed" = [0.05, 0.2]\n', "lift_speed", "series"),
    study("factor-int-range-fraction", REPOSE + '\n[factors]\n"conditions.segments" = [50.5, 100]\n',
          "segments", "whole"),
    study("factors-without-design", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n',
          "[design]", "baseline"),
    study("design-kind-unknown", REPOSE + '\n[design]\nkind = "taguchi"\n', "[design] kind"),
    study("design-ccd-without-factors", REPOSE + '\n[design]\nkind = "ccd"\n', "[design] kind", "[factors]"),
    study("design-fractional-without-generators", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = '
          '[0.4, 0.6]\n"contacts.stalk-stalk.static_friction" = [0.6, 0.8]\n"contacts.stalk-steel.restitution" = '
          '[0.4, 0.6]\n[design]\nkind = "fractional"\n', "[design]", "generators"),
    study("design-ccd-axial-outside", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.8, 1.0]\n'
          '"contacts.stalk-stalk.static_friction" = [0.6, 0.8]\n[design]\nkind = "ccd"\n', "[design]",
          "point 6 of the ccd design", "must be <= 1"),
    study("design-unknown-key", REPOSE + '\n[design]\nkind = "baseline"\nrows = 3\n', "unknown key 'rows'"),
    study("design-table-without-file", REPOSE + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]'
          '\n[design]\nkind = "table"\n', "[design]", "file"),
    design("design-file-missing", None, "not found"),
    design("design-file-directory", DIR, "directory"),
    design("design-file-empty", "", "empty"),
    design("design-file-blank-lines", "\n\n", "empty"),
    design("design-file-not-utf8", R.encode() + b"\n0.5\xff\n", "UTF-8"),
    design("design-file-binary", BINARY),
    design("design-file-nul", R + "\n0.5\x00\n", "binary"),
    design("design-file-no-column", "restitution\n0.5\n", R),
    design("design-file-repeated-column", R + "," + R + "\n0.5,0.5\n", "appears twice"),
    design("design-file-header-only", R + "\n", "no rows"),
    design("design-file-not-a-number-line-4", R + "\n0.5\n\n abc\n", "line 4", R, "abc"),
    design("design-file-out-of-range", R + "\n0.5\n0.9\n", "line 3", "outside"),
    design("design-file-inf", R + "\ninf\n", "line 2", "finite"),
    design("design-file-nan", R + "\nnan\n", "line 2", "finite"),
    design("design-file-empty-cell", R + ",x\n0.5,1\n,2\n", "line 3", "not a number"),
    design("design-file-fractional-segments", "conditions.segments\n50\n45.5\n", "line 3", "segments", "whole",
           text=REPOSE + SEGMENT_DESIGN),
    design("design-file-ragged", R + "\n0.5\n0.5,1,2\n", "line 3"),
    # [targets]
    study("target-nan", REPOSE + "\n[targets]\nrepose_angle_deg = nan\n", "[targets] repose_angle_deg", "finite"),
    study("target-string", REPOSE + '\n[targets]\nrepose_angle_deg = "steep"\n', "repose_angle_deg", "number"),
    study("target-unknown-response", REPOSE + "\n[targets]\nangle = 39.0\n", "[targets]", "angle"),
    # `demcal status` reads the study the same way.
    study("status-segments-nan", swap("segments = 100", "segments = nan"), "segments",
          argv=["status", "{t}/study.toml", "--runs-dir", "{t}/runs"]),
    study("status-name-newline", swap('name = "small"', 'name = "small\\n"'), "name",
          argv=["status", "{t}/study.toml", "--runs-dir", "{t}/runs"]),
    # A bending study.
    study("bending-speed-subnormal", BENDING + "speed = 1e-310\n", "[bending]", "speed"),
    study("bending-ring-bracing-nan", BENDING + "ring_bracing = nan\n", "ring_bracing", "finite"),
    study("bending-ring-bracing-inf", BENDING + "ring_bracing = inf\n", "ring_bracing", "finite"),
    study("bending-gravity-bool", BENDING + "gravity = true\n", "gravity"),
    study("bending-length-huge", swap("length = 0.050", "length = 1e6", BENDING), "[bending]", "length"),
    study("bending-outer-diameter-huge", BENDING + "outer_diameter = 1.0\nwall_thickness = 0.5\n",
          "[bending]", "particles"),
    study("bending-span-longer-than-stalk", swap("span = 0.040", "span = 0.5", BENDING), "[bending]", "span"),
    study("bending-targets-as-value", "targets = 5\n" + BENDING, "[targets]", "table"),
]

MEAS = "experiment,lift_speed,replicate,response,value\n"
COMPARE = ["compare", "{t}/study.toml", "--measurements", "{t}/m.csv", "--runs-dir", "{t}/runs"]


def meas(id: str, text: str | bytes | object, *expect: str):
    return pytest.param({"study.toml": REPOSE, "m.csv": text}, COMPARE, ("m.csv", *expect), id=id)


MEASUREMENT_CASES = [
    case("measurements-file-missing", {"study.toml": REPOSE}, COMPARE, "m.csv", "not found"),
    # The study's own measurements are read before a run is spent (they had waited for `compare`).
    case("run-with-bad-study-measurements",
         {"study.toml": swap('experiment = "repose"', 'experiment = "repose"\nmeasurements = "m.csv"'),
          "m.csv": MEAS + "repose,0.1,1,repose_angle_deg,abc\n"}, RUN, "m.csv", "line 2", "value"),
    meas("measurements-directory", DIR, "directory"),
    meas("measurements-empty", "", "empty"),
    meas("measurements-blank-lines-only", "\n\n\n", "empty"),
    meas("measurements-header-only", MEAS, "no rows"),
    meas("measurements-not-utf8", MEAS.encode() + b"repose,0.1,1,repose_angle_deg,39\xb0\n", "UTF-8"),
    meas("measurements-binary", BINARY),
    meas("measurements-nul", MEAS + "repose,0.1,1,repose_angle_deg,39\x00\n", "binary"),
    meas("measurements-ragged-row", MEAS + "repose,0.1,1,repose_angle_deg,39,40\n",
         "line 2 has 6 cells where the header has 5"),
    meas("measurements-semicolons", MEAS.replace(",", ";") + "repose;0,1;1;repose_angle_deg;39,5\n",
         "line 1", "separates its header by ';'", "decimal-comma locale"),
    # It had read "missing column 'experiment'".
    meas("measurements-tabs", MEAS.replace(",", "\t") + "repose\t0.1\t1\trepose_angle_deg\t39\n",
         "line 1", "separates its header by tabs"),
    meas("measurements-missing-column", "experiment,replicate,value\nrepose,1,3\n", "'response'"),
    meas("measurements-unknown-column", "experiment,speed,replicate,response,value\nrepose,1,1,repose_angle_deg,3\n",
         "'speed'"),
    meas("measurements-unknown-response", MEAS + "repose,0.1,1,angle,39\n", "'angle'"),
    meas("measurements-empty-response", MEAS + "repose,0.1,1,,39\n", "line 2", "response"),
    meas("measurements-no-rows-for-experiment", MEAS + "bending,0.1,1,repose_angle_deg,39\n", "'repose'"),
    meas("measurements-value-inf", MEAS + "repose,0.1,1,repose_angle_deg,inf\n", "line 2", "value"),
    meas("measurements-value-minus-inf", MEAS + "repose,0.1,1,repose_angle_deg,-inf\n", "line 2", "value"),
    meas("measurements-value-nan", MEAS + "repose,0.1,1,repose_angle_deg,nan\n", "line 2", "value"),
    meas("measurements-value-empty", MEAS + "repose,0.1,1,repose_angle_deg,\n", "is blank", "value"),
    meas("measurements-value-text-on-line-4",
         MEAS + "bending,0.1,1,repose_angle_deg,1\n\nrepose,0.1,1,repose_angle_deg,steep\n", "line 4", "value"),
    meas("measurements-condition-text", MEAS + "repose,fast,1,repose_angle_deg,39\n", "line 2", "lift_speed"),
    meas("measurements-condition-inf", MEAS + "repose,inf,1,repose_angle_deg,39\n", "line 2", "lift_speed"),
    meas("measurements-replicate-text", MEAS + "repose,0.1,first,repose_angle_deg,39\n", "line 2", "replicate"),
    meas("measurements-replicate-fraction", MEAS + "repose,0.1,1.5,repose_angle_deg,39\n", "line 2", "replicate"),
    meas("measurements-duplicate-rows",
         MEAS + "repose,0.1,1,repose_angle_deg,39\nrepose,0.1,2,repose_angle_deg,38\n"
         "repose,0.1,1,repose_angle_deg,39\n", "lines 2 and 4"),
    case("measurements-study-has-none", {"study.toml": REPOSE},
         ["compare", "{t}/study.toml", "--runs-dir", "{t}/runs"], "study.toml", "measurements"),
]

STAGE = ["stage", "{t}/stage.toml", "--dry-run", "--runs-dir", "{t}/runs"]
STAGE_STUDY = BENDING + "\n[targets]\nslope_force_N = 0.02\n"


def stage(id: str, text: str | bytes | object, *expect: str, study_text: str = STAGE_STUDY,
          name: str = "stage.toml"):
    return pytest.param({"stage.toml": text, "short.toml": study_text}, STAGE, (name, *expect), id=id)


HEAD = '[stage]\nstudy = "short.toml"\n'
GOOD = HEAD + BENDING_STAGE  # the shipped bond-stiffness stage, on the short test stalk


def bracket(id: str, options: str, *expect: str):
    return stage(id, GOOD + "\n[bracket]\n" + options, "[bracket]", *expect)


STAGE_CASES = [
    case("stage-file-missing", {}, STAGE, "stage.toml", "not found"),
    stage("stage-file-directory", DIR, "directory"),
    stage("stage-file-binary", BINARY, "UTF-8"),
    stage("stage-no-section", 'study = "short.toml"\n', "[stage]"),
    stage("stage-as-value", "stage = 5\n", "[stage]"),
    stage("stage-extra-section", GOOD + "[more]\nx = 1\n", "[more]"),
    stage("stage-unknown-key", GOOD.replace(HEAD, HEAD + "wobble = 1\n"), "unknown key 'wobble'"),
    stage("stage-study-missing", GOOD.replace('"short.toml"', '"nope.toml"'), "nope.toml", name="nope.toml"),
    stage("stage-study-number", GOOD.replace('"short.toml"', "5"), "study"),
    bracket("stage-max-extensions-nan", "max_extensions = nan\n", "max_extensions", "finite"),
    bracket("stage-refine-levels-inf", "refine_levels = inf\n", "refine_levels", "finite"),
    bracket("stage-max-refinements-huge", "max_refinements = 1e30\n", "max_refinements"),
    bracket("stage-overshoot-nan", "extension_overshoot = nan\n", "extension_overshoot", "finite"),
    bracket("stage-levels-one", "levels = 1\n", "levels", ">= 2"),
    bracket("stage-levels-fraction", "levels = 2.5\n", "levels", "whole"),
    bracket("stage-levels-string", 'levels = "many"\n', "levels"),
    bracket("stage-levels-list", "levels = [1e8, 3e8]\n", "levels"),
    stage("stage-ccd-center-fraction", GOOD.replace("center = 5", "center = 2.5"), "center",
          "whole"),
    stage("stage-response-unknown", GOOD.replace('"slope_force_N"', '"peak_force"'), "'peak_force' is not a response"),
    stage("stage-bracket-and-screen", GOOD.replace('["bracket", ', '["screen", "bracket", '), "does not go with"),
    stage("stage-study-is-repose", GOOD, "slope_force_N", "repose", study_text=REPOSE),
    stage("stage-study-without-target", GOOD, "[targets] slope_force_N", study_text=BENDING),
    stage("stage-study-bad-value", GOOD, "ring_bracing", name="short.toml",
          study_text=STAGE_STUDY.replace("length = 0.050", "length = 0.050\nring_bracing = nan")),
]

GOOD_DUMP = ("ITEM: TIMESTEP\n100\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS pp pp fm\n-0.1 0.1\n-0.1 0.1\n"
             "0 0.2\nITEM: ATOMS id type x y z radius \n1 1 0 0 0.002 0.002 \n2 1 0.01 0 0.002 0.002 \n")
MEASURE = ["measure", "repose", "{t}/heap.dump"]


def dump(id: str, data: str | bytes | object, *expect: str, name: str = "heap.dump"):
    argv = [*MEASURE[:2], "{t}/" + name]
    return pytest.param({name: data}, argv, (name, *expect), id=id)


DUMP_CASES = [
    case("dump-missing", {}, MEASURE, "heap.dump", "not found"),
    dump("dump-directory", DIR, "not a file"),
    dump("dump-empty", "", "empty"),
    dump("dump-binary", BINARY, "not a LIGGGHTS dump"),
    dump("dump-non-ascii", GOOD_DUMP.replace("100", "1\xe90"), "not a text dump"),
    dump("dump-not-a-dump", "x y z\n1 2 3\n", "ITEM"),
    dump("dump-truncated-atoms", GOOD_DUMP.replace("ATOMS\n2", "ATOMS\n3"), "truncated"),
    dump("dump-cut-mid-line", GOOD_DUMP[:-8], "truncated"),
    dump("dump-cut-in-header", GOOD_DUMP[:40], "truncated"),
    dump("dump-no-radius-column", GOOD_DUMP.replace(" radius \n", " \n"), "radius"),
    dump("dump-no-columns", GOOD_DUMP.replace("ITEM: ATOMS id type x y z radius ", "ITEM: ATOMS"), "ATOMS"),
    dump("dump-nan-coordinate", GOOD_DUMP.replace("0.01 0 0.002", "nan 0 0.002"), "NaN", "'x'"),
    dump("dump-text-coordinate", GOOD_DUMP.replace("0.01 0 0.002", "abc 0 0.002"), "'x'"),
    dump("dump-negative-atom-count", GOOD_DUMP.replace("ATOMS\n2", "ATOMS\n-2"), "NUMBER OF ATOMS"),
    dump("dump-bad-box", GOOD_DUMP.replace("-0.1 0.1\n-0.1", "-0.1\n-0.1"), "box bounds"),
    dump("dump-gz-not-gzip", GOOD_DUMP, "gzip", name="heap.dump.gz"),
    dump("dump-gz-empty", gzip.compress(b""), "empty", name="heap.dump.gz"),
]

TWO = "x1,x2,y\n-1,-1,10\n1,-1,14\n-1,1,11\n1,1,17\n0,0,13\n0,0,12.5\n0,0,13.2\n"
CONSTANT = "x1,x2,y\n-1,-1,3\n1,-1,3\n-1,1,3\n1,1,3\n0,0,3\n0,0,3\n"
FIT = ["--factors", "x1,x2", "--response", "y"]
ANALYZE = ["doe", "analyze", "{t}/d.csv", *FIT, "--model", "linear", "--out", "{t}/out"]
EFFECTS = ["doe", "effects", "{t}/d.csv", *FIT, "--out", "{t}/out"]
STEEPEST = ["doe", "steepest", "{t}/d.csv", *FIT, "--out", "{t}/out.csv"]
DESIGN = ["doe", "design", "factorial", "--factors", "x1=0:1,x2=0:1", "--out", "{t}/out.csv"]
CCD = ["doe", "design", "ccd", "--factors", "x1=0:1,x2=0:1", "--out", "{t}/out.csv"]


def doe(id: str, argv: list[str], *expect: str, data: str | bytes | object = TWO):
    return pytest.param({"d.csv": data}, argv, expect, id=id)


def factors(spec: str) -> list[str]:
    return ["doe", "design", "factorial", "--factors", spec, "--out", "{t}/out.csv"]


MANY = ",".join(f"x{i}" for i in range(1, 41))
DOE_CASES = [
    doe("doe-factors-empty", factors(""), "--factors"),
    doe("doe-factors-no-range", factors("x1=0.3"), "x1", "low:high"),
    doe("doe-factors-text-range", factors("x1=a:b"), "x1", "not a number"),
    doe("doe-factors-nan-range", factors("x1=nan:1"), "x1", "finite"),
    doe("doe-factors-reversed", factors("x1=1:0"), "x1", "smaller"),
    doe("doe-factors-duplicate", factors("x1,x1"), "x1", "more than once"),
    doe("doe-factors-bad-name", factors("1x"), "1x"),
    doe("doe-factors-empty-entry", factors("x1,,x2"), "empty entry"),
    doe("doe-design-40-factors", factors(MANY), "runs", "100000"),
    doe("doe-design-center-negative", [*DESIGN, "--center", "-1"], "--center", ">= 0"),
    doe("doe-design-center-nan", [*DESIGN, "--center", "nan"], "--center", "integer"),
    doe("doe-design-center-huge", [*DESIGN, "--center", "1000000000000"], "--center"),
    doe("doe-design-seed-negative", [*DESIGN, "--seed", "-1"], "--seed", ">= 0"),
    doe("doe-design-seed-text", [*DESIGN, "--seed", "abc"], "--seed", "integer"),
    doe("doe-design-levels-one", ["doe", "design", "levels", "--factors", "x1=0:1", "--levels", "1",
                                  "--out", "{t}/out.csv"], "--levels", ">= 2"),
    doe("doe-design-levels-huge", ["doe", "design", "levels", "--factors", "x1=0:1", "--levels", "10000000000",
                                   "--out", "{t}/out.csv"], "--levels"),
    doe("doe-design-levels-fraction", ["doe", "design", "levels", "--factors", "x1=0:1", "--levels", "2.5",
                                       "--out", "{t}/out.csv"], "--levels", "integer"),
    doe("doe-ccd-alpha-nan", [*CCD, "--alpha", "nan"], "alpha", "finite"),
    doe("doe-ccd-alpha-inf", [*CCD, "--alpha", "inf"], "alpha", "finite"),
    doe("doe-ccd-alpha-negative", [*CCD, "--alpha", "-1"], "alpha", "positive"),
    doe("doe-ccd-alpha-zero", [*CCD, "--alpha", "0"], "alpha", "positive"),
    doe("doe-ccd-alpha-word", [*CCD, "--alpha", "steep"], "alpha"),
    doe("doe-ccd-one-factor", ["doe", "design", "ccd", "--factors", "x1=0:1", "--out", "{t}/out.csv"],
        "two factors"),
    doe("doe-bbd-two-factors", ["doe", "design", "bbd", "--factors", "x1=0:1,x2=0:1", "--out", "{t}/out.csv"],
        "three factors"),
    doe("doe-generators-on-factorial", [*DESIGN, "--generators", "x2=x1*x1"], "--generators"),
    doe("doe-fractional-without-generators",
        ["doe", "design", "fractional", "--factors", "x1,x2,x3", "--out", "{t}/out.csv"], "--generators"),
    doe("doe-fractional-bad-generator",
        ["doe", "design", "fractional", "--factors", "x1,x2,x3", "--generators", "x3=x1*x9",
         "--out", "{t}/out.csv"], "x9"),
    doe("doe-fractional-huge", ["doe", "design", "fractional", "--factors", ",".join(f"x{i}" for i in range(1, 22)),
                                "--generators", "x21=x1*x2", "--out", "{t}/out.csv"], "runs", "100000"),
    doe("doe-fractional-27-base-factors", ["doe", "design", "fractional", "--factors", MANY,
                                           "--generators", "x40=x1*x2", "--out", "{t}/out.csv"], "26 base factors"),
    doe("doe-design-out-directory", [*DESIGN[:-1], "{t}"], "--out", "directory"),
    doe("doe-analyze-constant-response", ANALYZE, "'y'", "same value", data=CONSTANT),
    doe("doe-analyze-data-missing", ["doe", "analyze", "{t}/nope.csv", *FIT, "--out", "{t}/out"], "nope.csv"),
    doe("doe-analyze-data-directory", ANALYZE, "d.csv", "directory", data=DIR),
    doe("doe-analyze-data-empty", ANALYZE, "d.csv", data=""),
    doe("doe-analyze-data-binary", ANALYZE, "d.csv", data=BINARY),
    doe("doe-analyze-data-not-utf8", ANALYZE, "d.csv", data=TWO.encode() + b"0,0,1\xe9\n"),
    doe("doe-analyze-data-nul", ANALYZE, "d.csv", data=TWO + "0,0,1\x00\n"),
    doe("doe-analyze-no-response", [*ANALYZE[:6], "z", *ANALYZE[7:]], "'z'"),
    doe("doe-analyze-text-cell", ANALYZE, "'y'", "line 9", data=TWO + "0,0,high\n"),
    doe("doe-analyze-inf-cell", ANALYZE, "'y'", "infinite", data=TWO + "0,0,inf\n"),
    doe("doe-analyze-reduce-two", [*ANALYZE, "--reduce", "2"], "--reduce"),
    doe("doe-analyze-reduce-nan", [*ANALYZE, "--reduce", "nan"], "--reduce"),
    doe("doe-analyze-target-nan", [*ANALYZE, "--target", "nan"], "--target", "finite"),
    doe("doe-analyze-target-inf", [*ANALYZE, "--target", "inf"], "--target", "finite"),
    doe("doe-analyze-seed-negative", [*ANALYZE, "--target", "12", "--seed", "-3"], "--seed", ">= 0"),
    doe("doe-analyze-model-unknown", [*ANALYZE[:7], "--model", "cubic", "--out", "{t}/out"], "cubic"),
    doe("doe-analyze-out-is-a-file", [*ANALYZE[:-1], "{t}/d.csv"], "--out"),
    doe("doe-effects-constant-response", EFFECTS, "'y'", "same value", data=CONSTANT),
    doe("doe-effects-max-order-negative", [*EFFECTS, "--max-order", "-1"], "--max-order", ">= 1"),
    doe("doe-effects-max-order-zero", [*EFFECTS, "--max-order", "0"], "--max-order", ">= 1"),
    doe("doe-effects-max-order-text", [*EFFECTS, "--max-order", "all"], "--max-order", "integer"),
    doe("doe-effects-not-two-level", EFFECTS, "two-level", data=TWO + "0.5,0,12\n"),
    doe("doe-steepest-constant-response", STEEPEST, "'y'", "same value", data=CONSTANT),
    doe("doe-steepest-steps-negative", [*STEEPEST, "--steps", "-3"], "--steps", ">= 1"),
    doe("doe-steepest-steps-zero", [*STEEPEST, "--steps", "0"], "--steps", ">= 1"),
    doe("doe-steepest-steps-huge", [*STEEPEST, "--steps", "1000000000"], "--steps"),
    doe("doe-steepest-step-nan", [*STEEPEST, "--base", "x1", "--step", "nan"], "--step", "finite"),
    doe("doe-steepest-step-without-base", [*STEEPEST, "--step", "0.1"], "--base"),
    doe("doe-steepest-base-unknown", [*STEEPEST, "--base", "x9", "--step", "0.1"], "x9"),
    doe("doe-steepest-distances-nan", [*STEEPEST, "--distances", "0,nan"], "--distances", "finite"),
    doe("doe-steepest-distances-text", [*STEEPEST, "--distances", "0,far"], "--distances"),
    doe("doe-steepest-distances-empty-entry", [*STEEPEST, "--distances", "0,,1"], "--distances"),
    doe("doe-steepest-out-directory", [*STEEPEST[:-1], "{t}"], "--out", "directory"),
]

CASES = STUDY_CASES + MEASUREMENT_CASES + STAGE_CASES + DUMP_CASES + DOE_CASES


def _write(root: Path, files: dict) -> None:
    for name, content in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if content is DIR:
            path.mkdir()
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_bytes(content.encode())


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_the_corpus_is_large_and_its_ids_unique():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 90


@pytest.mark.parametrize(("files", "argv", "expect"), CASES)
def test_bad_input_gives_one_error_line_and_exit_2(request, tmp_path, capsys, files, argv, expect):
    if argv[0] in ("run", "status", "stage"):
        request.getfixturevalue("engine")  # these commands look the binary up (they never run it)
    _write(tmp_path, files)
    before = _tree(tmp_path)
    args = [a.format(t=tmp_path) for a in argv]
    cwd = os.getcwd()
    os.chdir(tmp_path)  # nothing may be written anywhere, not even relative to the working directory
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = main(args)
    finally:
        os.chdir(cwd)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("demcal: error: "), err
    assert "Traceback" not in err
    message = lines[0]
    missing = [e for e in expect if e not in message]
    assert not missing, f"{message!r} does not name {missing}"
    shown = [w for w in caught if not issubclass(w.category, DeprecationWarning | PendingDeprecationWarning)]
    assert not shown, [str(w.message) for w in shown]
    assert _tree(tmp_path) == before


def test_a_measured_condition_without_a_simulated_run_is_named_in_a_warning(tmp_path, capsys):
    (tmp_path / "study.toml").write_text(REPOSE)
    (tmp_path / "m.csv").write_text(MEAS + "repose,0.1,1,repose_angle_deg,39\nrepose,0.2,1,repose_angle_deg,38\n"
                                    "repose,0.3,1,repose_angle_deg,37\nrepose,0.2,2,repose_angle_deg,36\n")
    results = tmp_path / "runs" / "small" / "results.csv"
    results.parent.mkdir(parents=True)
    results.write_text("run_id,status,point_index,replicate,seed,lift_speed,repose_angle_deg\n"
                       "a,done,0,1,1,0.1,33.0\nb,pending,0,1,1,0.3,\n")
    code = main(["compare", str(tmp_path / "study.toml"), "--measurements", str(tmp_path / "m.csv"),
                 "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err.splitlines()
    assert code == 0
    assert err == [
        f"demcal: warning: {tmp_path / 'm.csv'} lines 3, 5: no simulated repose_angle_deg at lift_speed=0.2 "
        "(no run of the study has this condition); its comparison row has no simulated values",
        f"demcal: warning: {tmp_path / 'm.csv'} line 4: no simulated repose_angle_deg at lift_speed=0.3 "
        "(none of its 1 run(s) there is done); its comparison row has no simulated values",
    ]
    table = (tmp_path / "runs" / "small" / "comparison.csv").read_text().splitlines()
    assert len(table) == 4  # header and one row per measured condition


def test_a_design_table_gives_whole_numbers_to_counts_and_skips_blank_lines(tmp_path):
    from demcal.experiments import load_study

    (tmp_path / "study.toml").write_text(REPOSE + SEGMENT_DESIGN)
    (tmp_path / "design.csv").write_text("conditions.segments,note\n50,a\n\n100.0,b\n")
    cases = load_study(tmp_path / "study.toml").cases()
    assert [c.conditions["segments"] for c in cases] == [50, 100]
    assert all(type(c.conditions["segments"]) is int for c in cases)


def test_an_out_folder_under_a_missing_folder_is_refused_by_every_command(tmp_path, capsys):
    # meshes and calibration-report had made the whole missing tree (a misspelt path), where the doe
    # commands refuse it.
    from demcal.cli import main

    assert main(["meshes", "studies/demo.toml", "--out", str(tmp_path / "no" / "such")]) == 2
    assert "no folder" in capsys.readouterr().err and not (tmp_path / "no").exists()
    assert main(["meshes", "studies/demo.toml", "--out", str(tmp_path / "made")]) == 0
    assert any((tmp_path / "made").iterdir())
