"""Registry of the simulated lab tests, by the name a study's [study] experiment uses, and the loader
of study files that checks a study against its experiment."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from demcal.core import study as _study
from demcal.engine import deck
from demcal.experiments.base import Experiment
from demcal.experiments.bending.experiment import Bending
from demcal.experiments.mixture.experiment import Mixture
from demcal.experiments.repose.experiment import Repose

EXPERIMENTS: dict[str, Experiment] = {
    e.name: e for e in (Repose(), Bending(), Mixture())
}


# The own templates already compared with the shipped ones (`_note_plain_deck`): by file, its change
# time and the study, so that a process loading one study many times compares it once.
_COMPARED: set[tuple[str, int, str]] = set()


def load_study(path: str | Path, warn: Callable[[str], None] | None = None) -> _study.Study:
    """Read and validate a study file against the built-in experiments (see `demcal.core.study`). A
    study with its own deck template is compared with the shipped one once (`_note_plain_deck`); what
    differs goes to `warn` (default: a note on stderr)."""
    study = _study.load_study(path, EXPERIMENTS)
    if study.spec.template_folder is not None:
        _note_plain_deck(study, warn or (lambda text: print(f"demcal: note: {text}", file=sys.stderr)))
    return study


def _note_plain_deck(study: _study.Study, warn: Callable[[str], None]) -> None:
    """Say where the study's own template, with its switches at their defaults, renders another deck
    than the shipped one at any of its conditions: no run of the shipped template is then reused (a run
    id is the hash of the inputs)."""
    folder = study.spec.template_folder
    files = deck.template_files(study.spec.template, folder)
    key = (str(folder / study.spec.template), tuple((folder / f).stat().st_mtime_ns for f in files), str(study.path))
    if key in _COMPARED:
        return
    _COMPARED.add(key)
    shipped = EXPERIMENTS[study.experiment]
    point = study.design_points()[0]
    for conditions in study.condition_series:
        where = study.spec.plain_deck_difference(study.case(point, conditions, study.seeds[0]), shipped)
        if where:
            warn(f"{study.path} [study] template: with its switches at their defaults {study.spec.template} "
                 f"renders another deck than demcal's {shipped.template} ({where}), so no run of the shipped "
                 "template is reused; a switch that is off should leave the deck as it was (docs/effects.md)")
            return
