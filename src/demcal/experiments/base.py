"""The interface every experiment implements, in the spirit of a file-based calculator:
`inputs` writes nothing but returns every input file of a run; `read_responses` reads its outputs.

The runner hashes the inputs (plus the engine version) into the run id, writes them into the run
directory, runs the engine there and then calls `read_responses`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import ClassVar

from demcal.study import Case, Field


class RunFailed(Exception):
    """A run finished but its output is unusable; `reason` says why, in one line."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class Experiment:
    """Base class: a simulated lab test.

    Subclasses set the class attributes and implement `inputs` and `read_responses`; `check` adds
    cross-field validation of a resolved case (raise DemcalError naming the key and the file).
    """

    name: ClassVar[str]
    materials: ClassVar[tuple[str, ...]]
    contact_pairs: ClassVar[tuple[str, ...]]
    conditions: ClassVar[dict[str, Field]]
    responses: ClassVar[dict[str, str]]  # response name -> unit and meaning, for CSV docs

    def check(self, case: Case, where: str) -> None:
        """Validate a resolved case beyond the per-key schema."""

    def inputs(self, case: Case) -> dict[str, str]:
        """Every input file of the run: relative path -> text. Must contain `in.deck`."""
        raise NotImplementedError

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        """Responses of a finished run; raise RunFailed when the output is unusable."""
        raise NotImplementedError

    def limit_failure(self, responses: Mapping[str, float], wall_time_s: float | None,
                      numerics: Mapping[str, float]) -> str | None:
        """Why a run breaks the limits of `numerics` (max_lost_fraction, timeout), from its recorded
        figures, or None. Applied when a run finishes and again whenever results are read, since
        limits are not part of the run's hash."""
        lost = responses.get("lost_fraction")
        if lost is not None and lost > numerics["max_lost_fraction"]:
            return (f"{100 * lost:.1f}% of the particles left the domain (limit "
                    f"{100 * numerics['max_lost_fraction']:.1f}%): enlarge the rig or check the contacts")
        if wall_time_s is not None and wall_time_s > numerics["timeout"]:
            return f"timeout: the run took {wall_time_s:.0f} s, over the limit of {numerics['timeout']:g} s"
        return None

    def plot(self, run_dir: Path, path: Path, title: str) -> None:
        """Write a PNG showing the run's result (heap profile, force curve); RunFailed if impossible."""
        raise RunFailed(f"experiment {self.name} has no plot")
