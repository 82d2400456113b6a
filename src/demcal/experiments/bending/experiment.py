"""Three-point bending of a bonded-particle stalk (the paper's stiffness test).

The stalk, its bonds, the rig, the timestep, the mass scaling and the damping come from
`demcal.experiments.bending.model`; this module maps a study case onto that model and reads the run's
force-deflection curve. See docs/bending.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from demcal.core.schema import Field
from demcal.core.study import Case, read_case
from demcal.errors import DemcalError
from demcal.experiments.base import Experiment, RunFailed, log_count, read_messages
from demcal.experiments.bending import force_curve
from demcal.experiments.bending.bond_stiffness import BondStiffness
from demcal.experiments.bending.model import CURVE_FILE, BendingModel, BendingRun, Contact, Material, Numerics
from demcal.experiments.bending.rig import RigGeometry
from demcal.experiments.bending.stalk import StalkGeometry
from demcal.files import read_json_object

RECORD_FILE = "bending.json"
# A stalk of more particles is not built (the default stalk has a few thousand).
MAX_PARTICLES = 1_000_000
# LIGGGHTS counts steps (run N, loop variables) in 32-bit integers.
MAX_COUNT = 2**31 - 1


class Bending(Experiment):
    name = "bending"
    template = "bending.lmp.j2"
    materials = ("stalk", "steel")
    contact_pairs = ("stalk-steel",)
    physics: tuple[str, ...] = ()  # the bonded stalk on its supports uses no [physics] switch
    series: ClassVar[dict[str, str]] = {"span": "support span", "speed": "loading speed"}
    deterministic: ClassVar[bool] = True  # the stalk, the supports and the loading hold no random element
    conditions: ClassVar[dict[str, Field]] = {
        # The test.
        "span": Field(default=0.150, low=0, low_open=True, unit="m", series=True,
                      doc="distance between the support axes"),
        "speed": Field(default=0.010, low=0, low_open=True, unit="m/s", series=True,
                       doc="indenter speed (after the smooth start)"),
        "target_deflection": Field(default=0.5e-3, low=0, low_open=True, unit="m", series=True,
                                   doc="midspan deflection at which the force is read"),
        "support_radius": Field(default=5e-3, low=0, low_open=True, unit="m", doc="radius of the supports"),
        "indenter_radius": Field(default=5e-3, low=0, low_open=True, unit="m", doc="radius of the indenter"),
        "failure_drop": Field(default=0.0, low=0, high=1, high_open=True,
                              doc="failure when the force falls by this fraction below its peak (0: off)"),
        # The stalk model.
        "outer_diameter": Field(default=4.45e-3, low=0, low_open=True, unit="m", series=True,
                                doc="stalk outer diameter"),
        "wall_thickness": Field(default=0.5e-3, low=0, low_open=True, unit="m", series=True,
                                doc="stalk wall thickness (>= outer radius: solid rod)"),
        "length": Field(default=0.250, low=0, low_open=True, unit="m", series=True, doc="stalk length"),
        "particle_radius": Field(default=0.5e-3, low=0, low_open=True, unit="m", series=True,
                                 doc="radius of the bonded particles"),
        "bond_radius": Field(default=0.5e-3, low=0, low_open=True, unit="m",
                             doc="bond radius R_b; the bond area is pi R_b^2"),
        "bond_normal_stiffness": Field(default=5e8, low=0, low_open=True, unit="N/m3", series=True,
                                       doc="bond normal stiffness per unit area (paper: N/m2)"),
        "bond_tangential_stiffness": Field(default=6.35e8, low=0, low_open=True, unit="N/m3", series=True,
                                           doc="bond tangential (shear) stiffness per unit area"),
        "ring_bracing": Field(int, default=2, low=1, high=50, series=True,
                              doc="bond each particle to its neighbours up to this order around a ring"),
        # Numerics of the quasi-static test (see demcal.experiments.bending.model).
        "bond_timestep_fraction": Field(default=0.4, low=0, high=0.5, low_open=True, series=True,
                                        doc="timestep as a fraction of the stability bound of bonds + contact"),
        "mass_scaling": Field(default=0.0, low=0, series=True,
                              doc="density scale factor; 0: automatic from quasi_static_periods"),
        "quasi_static_periods": Field(default=3.0, low=0, low_open=True, series=True,
                                      doc="first-mode periods until the target deflection (auto scaling)"),
        "damping_ratio": Field(default=0.3, low=0, high=1, high_open=True, series=True,
                               doc="damping ratio of the first bending mode (mass-proportional)"),
        "gravity": Field(str, "off", choices=("off", "on"), doc="gravity on the stalk"),
    }
    responses: ClassVar[dict[str, str]] = {
        "force_at_deflection_N": "indenter force where the midspan deflection reaches the target (N)",
        "slope_force_N": "slope of the linear part times the target deflection (N)",
        "slope_N_per_m": "slope of the linear part of the force-deflection curve (N/m)",
        "linear_r2": "R2 of the straight-line fit of the linear part",
        "peak_force_N": "largest force before failure (or within the test without failure) (N)",
        "peak_deflection_m": "midspan deflection at the peak force (m)",
        "failed": "1 if the failure criterion was met",
        "beam_force_N": "force at the target deflection of the equivalent beam, bending + shear (N)",
        "mass_scale": "density scale factor used",
        "quasi_static_periods": "first-mode periods of the scaled stalk until the target deflection",
        "timestep_s": "timestep (s)",
        "simulated_time_s": "simulated time (s)",
        "lost_fraction": "fraction of particles lost from the domain",
    }

    def inert_series(self, conditions: Mapping[str, Any]) -> dict[str, str]:
        # Automatic mass scaling sets the mass so that the target deflection takes `quasi_static_periods`
        # first-mode periods at any speed: every speed then runs one and the same test (measured: two
        # speeds, equal forces to 9 digits). With a fixed scaling the speed changes that count.
        if conditions["mass_scaling"] > 0:
            return {}
        return {"speed": "with automatic mass scaling (mass_scaling = 0) the deck scales the stalk's mass so that "
                         "every loading speed runs the same quasi-static test, so no response depends on the speed: "
                         "the stalk's bonds are elastic, and a rate dependence measured on real stalks lies outside "
                         "the model"}

    def check(self, case: Case, where: str) -> None:
        sec = f"{where} [bending]"
        c = case.conditions
        # Particles the stalk would have, at most: rings along it times the particles of a solid disc.
        rings = c["length"] / (2 * c["particle_radius"])
        across = c["outer_diameter"] / (2 * c["particle_radius"])
        per_ring = max(3.0, across * across)
        if not rings * per_ring <= MAX_PARTICLES:
            raise DemcalError(f"{sec}: a stalk of length {c['length']:g} m and outer_diameter "
                              f"{c['outer_diameter']:g} m in particles of particle_radius "
                              f"{c['particle_radius']:g} m has up to {rings * per_ring:.3g} particles, "
                              f"more than {MAX_PARTICLES}")
        model = self.model(case, where)
        try:
            with np.errstate(all="ignore"):
                run = model.build()
        except DemcalError as err:
            raise DemcalError(f"{sec}: {err}") from None
        except (OverflowError, ZeroDivisionError, ValueError):
            # Extreme but individually valid values (a speed of 1e-300 m/s, a stiffness of 1e300 N/m3)
            # make the derived mass scaling, timestep or step counts overflow.
            raise DemcalError(f"{sec}: the timestep and step counts cannot be derived from speed "
                              f"{c['speed']:g} m/s, target_deflection {c['target_deflection']:g} m, "
                              f"mass_scaling {c['mass_scaling']:g}, quasi_static_periods "
                              f"{c['quasi_static_periods']:g} and the stalk's stiffness; bring them into a "
                              "usable range") from None
        for name, value in run.record().items():
            if not math.isfinite(value):
                raise DemcalError(f"{sec}: the derived {name} is not finite ({value}); check speed, "
                                  "target_deflection, mass_scaling and the bond stiffness")
        for name in ("output_every", "check_every", "max_chunks"):
            if getattr(run, name) > MAX_COUNT:
                raise DemcalError(f"{sec}: the derived {name} ({getattr(run, name):.3g} steps) is more than "
                                  f"LIGGGHTS counts ({MAX_COUNT}); raise speed or lower target_deflection")

    def model(self, case: Case, where: str = "") -> BendingModel:
        """The bending model of a case; DemcalError naming the study file on an impossible set-up."""
        c = case.conditions
        stalk, steel = case.materials["stalk"], case.materials["steel"]
        contact = case.contact("stalk", "steel")
        try:
            return BendingModel(
                geometry=StalkGeometry(c["outer_diameter"], c["wall_thickness"], c["length"],
                                       c["particle_radius"], c["ring_bracing"]),
                rig=RigGeometry(span=c["span"], support_radius=c["support_radius"],
                                indenter_radius=c["indenter_radius"],
                                rod_length=max(10e-3, 2.5 * c["outer_diameter"])),
                stiffness=BondStiffness(c["bond_normal_stiffness"], c["bond_tangential_stiffness"],
                                        c["bond_radius"]),
                stalk_material=Material(stalk["density"], stalk["poisson_ratio"], stalk["shear_modulus"]),
                steel=Material(steel["density"], steel["poisson_ratio"], steel["shear_modulus"]),
                contact=Contact(contact["restitution"], contact["static_friction"]),
                speed=c["speed"], target_deflection=c["target_deflection"],
                numerics=Numerics(
                    timestep_fraction=c["bond_timestep_fraction"],
                    mass_scaling=c["mass_scaling"] if c["mass_scaling"] > 0 else "auto",
                    quasi_static_periods=c["quasi_static_periods"], damping_ratio=c["damping_ratio"],
                    gravity=c["gravity"] == "on"),
            )
        except DemcalError as err:
            raise DemcalError(f"{where} [bending]: {err}" if where else str(err)) from None

    def setup(self, case: Case) -> BendingRun:
        return self.model(case).build()

    def inputs(self, case: Case) -> dict[str, str]:
        run = self.setup(case)
        files = run.files()
        files["in.deck"] = self.render_deck(case, run.context())
        files[RECORD_FILE] = json.dumps(run.record(), indent=2, sort_keys=True) + "\n"
        return files

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        record = read_json_object(run_dir / RECORD_FILE, "bending record")
        messages = read_messages(run_dir)
        n0 = log_count(messages, "atoms at start")
        capped = any(m.startswith("time cap reached") for m in messages)
        end = [m for m in messages if m.startswith("deflection")]
        if not end:
            raise RunFailed("the log has no final 'demcal: deflection' line: the deck did not finish")
        words = end[-1].split()
        try:
            n1 = int(float(words[words.index("atoms") + 1]))
            sim_time = float(words[words.index("time") + 1])
        except (ValueError, IndexError):
            raise RunFailed(f"the log's final line is not the deck's: {end[-1]!r}") from None
        lost = (n0 - n1) / max(n0, 1)
        try:
            _t, defl, force = force_curve.read_curve(run_dir / CURVE_FILE)
            c = case.conditions
            drop = c["failure_drop"] if c["failure_drop"] > 0 else None
            r = force_curve.responses(defl, force, c["target_deflection"], failure_drop=drop)
            if drop is None:
                pk = float(force.max())
                r.update(peak_force=pk, peak_deflection=float(defl[int(force.argmax())]), failed=0.0)
        except force_curve.CurveError as err:
            hint = (" (the time cap ended the loading: the stalk slid off or crushed locally)"
                    if capped else "")
            raise RunFailed(f"force-deflection curve unusable: {err}{hint}") from None
        return {
            "force_at_deflection_N": r["force_at_deflection"],
            "slope_force_N": r["slope_force"],
            "slope_N_per_m": r["slope"],
            "linear_r2": r["linear_r2"],
            "peak_force_N": r["peak_force"],
            "peak_deflection_m": r["peak_deflection"],
            "failed": r["failed"],
            "beam_force_N": record["beam_force_at_target_N"],
            "mass_scale": record["mass_scale"],
            "quasi_static_periods": record["quasi_static_periods"],
            "timestep_s": record["timestep_s"],
            "simulated_time_s": sim_time,
            "lost_fraction": lost,
        }

    def plot(self, run_dir: Path, path: Path, title: str) -> None:
        from demcal.experiments.bending.plots import plot_force_curve

        try:
            _t, defl, force = force_curve.read_curve(run_dir / CURVE_FILE)
        except force_curve.CurveError as err:
            raise RunFailed(str(err)) from None
        target = read_case(run_dir / "params.json").conditions["target_deflection"]
        record = read_json_object(run_dir / RECORD_FILE, "bending record")
        plot_force_curve(defl, force, target, path, title=title,
                         beam_slope=record["beam_force_at_target_N"] / target)
