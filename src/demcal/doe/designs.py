"""Standard designs built on pyDOE3, returned in Design-Expert standard order.

Every design is a DataFrame with ``std_order`` (1-based standard order), ``run_order`` (a random
permutation from ``seed``; None stands for 0, so that the same design is the same table every time),
``point_type``, the actual value of each factor under its own name and the coded value under
``<name>_coded``.

pyDOE3 conventions (checked in tests/test_doe_designs.py):

* ``ff2n``/``fracfact`` vary the *first* column slowest; we re-sort to Yates order (first factor
  fastest), which is what Design-Expert and the textbooks call standard order.
* ``bbdesign`` lists the factor pairs (1,2), (1,3), ..., and inside each pair varies the second factor
  fastest; we re-sort each pair block so the first factor of the pair varies fastest.
* ``ccdesign(center=(cf, ca))`` puts ``cf`` centre points after the factorial block and ``ca`` after
  the axial block; axial points come in the order -a, +a for factor 1, then factor 2, ...
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyDOE3

from demcal.doe.factors import NAME_PATTERN, Factor, check_unique
from demcal.errors import DemcalError

CODED_SUFFIX = "_coded"
# Largest design built: its size is checked before any array is allocated (2^40 rows would not fit).
MAX_RUNS = 100_000
MAX_CELLS = 10_000_000


def check_size(kind: str, runs: int, k: int) -> None:
    """DemcalError when a design of ``runs`` rows and ``k`` factors is larger than demcal builds."""
    if runs > MAX_RUNS or runs * k > MAX_CELLS:
        raise DemcalError(f"a {kind} design of {k} factors has {runs} runs; demcal builds at most {MAX_RUNS} "
                          f"runs and {MAX_CELLS} cells: use fewer factors, levels or centre points")


def coded_name(name: str) -> str:
    """Column name of a factor's coded values."""
    return f"{name}{CODED_SUFFIX}"


def _frame(coded: np.ndarray, factors: list[Factor], point_type: list[str], seed: int | None,
           blocks: list[int] | None = None) -> pd.DataFrame:
    n = coded.shape[0]
    rng = np.random.default_rng(0 if seed is None else seed)  # a stage run again writes the same tables
    out = pd.DataFrame({"std_order": np.arange(1, n + 1), "run_order": rng.permutation(n) + 1})
    if blocks is not None:
        out["block"] = blocks
    out["point_type"] = point_type
    for j, f in enumerate(factors):
        out[f.name] = _tidy(f.to_actual(coded[:, j]))
    for j, f in enumerate(factors):
        out[coded_name(f.name)] = _tidy(coded[:, j])
    return out


def _tidy(values: np.ndarray) -> np.ndarray:
    """Round to 12 significant digits so 0.5 - 0.2 prints as 0.3."""
    return np.array([float(f"{v:.12g}") for v in np.asarray(values, dtype=float)])


def _yates_sort(coded: np.ndarray) -> np.ndarray:
    """Rows of a two-level array sorted so the first column varies fastest."""
    order = np.lexsort([coded[:, j] for j in range(coded.shape[1])])
    return coded[order]


def _center_rows(k: int, n: int) -> np.ndarray:
    if n < 0:
        raise DemcalError(f"number of centre points must be >= 0, got {n}")
    return np.zeros((n, k))


def full_factorial(factors: list[Factor], center: int = 0, replicates: int = 1,
                   seed: int | None = None) -> pd.DataFrame:
    """Two-level full factorial 2^k (Yates order), replicated, plus ``center`` centre points."""
    check_unique(factors)
    if replicates < 1:
        raise DemcalError(f"replicates must be >= 1, got {replicates}")
    check_size("full factorial", 2 ** len(factors) * replicates + max(center, 0), len(factors))
    base = _yates_sort(pyDOE3.ff2n(len(factors)))
    coded = np.vstack([base] * replicates + [_center_rows(len(factors), center)])
    kinds = ["factorial"] * (len(base) * replicates) + ["center"] * center
    return _frame(coded, factors, kinds, seed)


# ---------------------------------------------------------------------------------------------
# Fractional factorials: generators, defining relation, aliases and resolution.

@dataclass(frozen=True)
class Generator:
    """``factor = sign * product(word)``, e.g. x5 = x1*x2*x3."""

    factor: str
    word: tuple[str, ...]
    sign: int = 1

    def __str__(self) -> str:
        return f"{self.factor}={'-' if self.sign < 0 else ''}{'*'.join(self.word)}"


_GEN = re.compile(rf"^\s*({NAME_PATTERN})\s*=\s*([+-]?)\s*(.+?)\s*$")


def parse_generators(spec: str | list[str], factors: list[Factor]) -> list[Generator]:
    """Parse ``"x5=x1*x2*x3,x6=-x2*x3*x4"``; every name must be a factor, generated factors must not
    appear in any word, and each word needs at least two base factors."""
    items = [s for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    if not items:
        raise DemcalError("the generators are empty: give e.g. x5=x1*x2*x3")
    names = {f.name for f in factors}
    gens: list[Generator] = []
    for item in items:
        m = _GEN.fullmatch(item)
        if not m:
            raise DemcalError(f"generator {item.strip()!r} must look like x5=x1*x2*x3")
        target, sign, rhs = m.group(1), m.group(2), m.group(3)
        word = tuple(w.strip() for w in re.split(r"[*:]", rhs))
        if "" in word:  # 'x4=x1*x2*' or 'x4=x1**x2'
            raise DemcalError(f"generator {item.strip()!r} must look like x5=x1*x2*x3")
        unknown = [w for w in (target, *word) if w not in names]
        if unknown:
            raise DemcalError(
                f"generator {item.strip()!r} names unknown factor(s) {', '.join(unknown)}; "
                f"factors are {', '.join(f.name for f in factors)}"
            )
        if len(set(word)) != len(word) or len(word) < 2:
            raise DemcalError(f"generator {item.strip()!r}: the word needs two or more distinct factors")
        gens.append(Generator(target, word, -1 if sign == "-" else 1))
    generated = [g.factor for g in gens]
    if len(set(generated)) != len(generated):
        raise DemcalError("a factor is generated more than once in the generators")
    for g in gens:
        bad = [w for w in g.word if w in generated]
        if bad:
            raise DemcalError(f"generator {g}: word uses generated factor(s) {', '.join(bad)}")
    # Two generators of one word (in any order, of either sign) alias their factors with each other: the
    # design's resolution is II and no main effect of theirs can be told apart. (Every other product of
    # generator words keeps three or more letters.)
    seen: dict[frozenset[str], Generator] = {}
    for g in gens:
        other = seen.setdefault(frozenset(g.word), g)
        if other is not g:
            raise DemcalError(f"generators {other} and {g} use one word: {other.factor} and {g.factor} would be "
                              "aliased with each other (resolution II, no main effect of theirs to tell apart); "
                              "give each generated factor a word of its own")
    return gens


def _word_name(word: frozenset[str], order: list[str]) -> str:
    return "".join(n if i == 0 else f"*{n}" for i, n in enumerate(sorted(word, key=order.index)))


@dataclass
class AliasStructure:
    """Defining relation, resolution and alias chains of a regular fractional factorial."""

    defining_relation: list[str]
    resolution: int | None
    aliases: dict[str, list[str]] = field(default_factory=dict)


def alias_structure(factors: list[Factor] | list[str], generators: list[Generator],
                    max_alias_order: int = 3) -> AliasStructure:
    """Defining relation (all products of the generator words), resolution (shortest word length)
    and, for each main effect and two-factor interaction, its aliases up to ``max_alias_order``."""
    order = [f.name if isinstance(f, Factor) else f for f in factors]
    words: list[tuple[frozenset[str], int]] = []
    basic = [(frozenset((g.factor, *g.word)), g.sign) for g in generators]
    for r in range(1, len(basic) + 1):
        for combo in itertools.combinations(basic, r):
            w: frozenset[str] = frozenset()
            s = 1
            for ww, ss in combo:
                w = w ^ ww
                s *= ss
            words.append((w, s))
    words.sort(key=lambda ws: (len(ws[0]), [order.index(n) for n in sorted(ws[0], key=order.index)]))
    relation = [("-" if s < 0 else "") + _word_name(w, order) for w, s in words]
    resolution = min((len(w) for w, _ in words), default=None)
    aliases: dict[str, list[str]] = {}
    effects_ = [frozenset([n]) for n in order] + [frozenset(p) for p in itertools.combinations(order, 2)]
    for eff in effects_:
        chain = []
        for w, s in words:
            a = eff ^ w
            if 0 < len(a) <= max_alias_order:
                chain.append((len(a), ("-" if s < 0 else "") + _word_name(a, order)))
        chain.sort(key=lambda t: t[0])
        aliases[_word_name(eff, order)] = [c for _, c in chain]
    return AliasStructure(relation, resolution, aliases)


def fractional_factorial(factors: list[Factor], generators: str | list[str] | list[Generator],
                         center: int = 0, seed: int | None = None) -> pd.DataFrame:
    """Regular 2^(k-p) design from named generators, in Yates order of the base factors.

    The alias structure is attached as ``df.attrs["alias"]`` (an :class:`AliasStructure`).
    """
    check_unique(factors)
    gens = (generators if generators and isinstance(generators[0], Generator)
            else parse_generators(generators, factors))  # type: ignore[arg-type]
    generated = {g.factor: g for g in gens}
    base = [f for f in factors if f.name not in generated]
    if len(base) < 2:
        raise DemcalError("a fractional factorial needs at least two base (non-generated) factors")
    if len(base) > 26:
        raise DemcalError("at most 26 base factors are supported")
    check_size("fractional factorial", 2 ** len(base) + max(center, 0), len(factors))
    letter = {f.name: chr(ord("a") + i) for i, f in enumerate(base)}
    tokens = []
    for f in factors:
        if f.name in generated:
            g = generated[f.name]
            tokens.append(("-" if g.sign < 0 else "") + "".join(letter[w] for w in g.word))
        else:
            tokens.append(letter[f.name])
    coded = pyDOE3.fracfact(" ".join(tokens))
    base_idx = [i for i, f in enumerate(factors) if f.name not in generated]
    order = np.lexsort([coded[:, j] for j in base_idx])
    coded = np.vstack([coded[order], _center_rows(len(factors), center)])
    kinds = ["factorial"] * len(order) + ["center"] * center
    out = _frame(coded, factors, kinds, seed)
    out.attrs["alias"] = alias_structure(factors, gens)
    out.attrs["generators"] = [str(g) for g in gens]
    return out


def plackett_burman(factors: list[Factor], center: int = 0, seed: int | None = None) -> pd.DataFrame:
    """Plackett-Burman screening design (pyDOE3 ``pbdesign``; runs a multiple of 4)."""
    check_unique(factors)
    check_size("Plackett-Burman", 4 * (len(factors) // 4 + 1) + max(center, 0), len(factors))
    coded = pyDOE3.pbdesign(len(factors))
    n = coded.shape[0]
    coded = np.vstack([coded, _center_rows(len(factors), center)])
    return _frame(coded, factors, ["factorial"] * n + ["center"] * center, seed)


def ccd_alpha(k: int, alpha: str | float, n_factorial: int | None = None) -> float:
    """Axial distance: ``rotatable`` (nF^(1/4)), ``face`` (1), ``spherical`` (sqrt k) or a number."""
    nf = 2**k if n_factorial is None else n_factorial
    if isinstance(alpha, int | float):
        if not (math.isfinite(alpha) and alpha > 0):
            raise DemcalError(f"alpha must be a positive finite number, got {alpha}")
        return float(alpha)
    key = str(alpha).strip().lower()
    table = {"rotatable": nf**0.25, "r": nf**0.25, "face": 1.0, "faced": 1.0, "face-centered": 1.0,
             "face-centred": 1.0, "spherical": float(np.sqrt(k))}
    if key in table:
        return table[key]
    try:
        return ccd_alpha(k, float(key))
    except ValueError:
        raise DemcalError(
            f"alpha {alpha!r} is not rotatable, face, spherical or a number"
        ) from None


def central_composite(factors: list[Factor], alpha: str | float = "rotatable",
                      center: int | tuple[int, int] = 5, blocks: bool = False,
                      seed: int | None = None) -> pd.DataFrame:
    """Central composite design: 2^k factorial (Yates order), 2k axial points at distance ``alpha``
    (coded), and centre points.

    ``center`` is the number of centre points (all after the axial points), or a pair
    ``(after factorial, after axial)``. With ``blocks=True`` the factorial part and its centre points
    form block 1 and the axial part and its centre points block 2.
    """
    check_unique(factors)
    k = len(factors)
    if k < 2:
        raise DemcalError("a central composite design needs at least two factors")
    check_size("central composite", 2**k + 2 * k, k)
    a = ccd_alpha(k, alpha)
    cf, ca = (0, center) if isinstance(center, int) else center
    if cf < 0 or ca < 0:
        raise DemcalError("number of centre points must be >= 0")
    check_size("central composite", 2**k + 2 * k + cf + ca, k)
    if blocks and isinstance(center, int):
        cf, ca = center // 2, center - center // 2
    raw = pyDOE3.ccdesign(k, center=(cf, ca), alpha="rotatable", face="ccc")
    nf = 2**k
    fact = _yates_sort(raw[:nf])
    axial = raw[nf + cf: nf + cf + 2 * k]
    axial = axial / np.abs(axial).max() * a
    coded = np.vstack([fact, _center_rows(k, cf), axial, _center_rows(k, ca)])
    kinds = ["factorial"] * nf + ["center"] * cf + ["axial"] * (2 * k) + ["center"] * ca
    blk = [1] * (nf + cf) + [2] * (2 * k + ca) if blocks else None
    out = _frame(coded, factors, kinds, seed, blk)
    out.attrs["alpha"] = a
    return out


def box_behnken(factors: list[Factor], center: int = 5, seed: int | None = None) -> pd.DataFrame:
    """Box-Behnken design (pyDOE3 ``bbdesign``) with ``center`` centre points at the end; inside each
    pair block the first factor of the pair varies fastest (Design-Expert order)."""
    check_unique(factors)
    k = len(factors)
    if k < 3:
        raise DemcalError("a Box-Behnken design needs at least three factors")
    if center < 0:
        raise DemcalError("number of centre points must be >= 0")
    check_size("Box-Behnken", 2 * k * (k - 1) + center, k)
    raw = pyDOE3.bbdesign(k, center=1)
    edge = raw[np.any(raw != 0, axis=1)]
    blocks: list[np.ndarray] = []
    i = 0
    while i < len(edge):
        nz = tuple(np.flatnonzero(edge[i]))
        j = i
        while j < len(edge) and tuple(np.flatnonzero(edge[j])) == nz:
            j += 1
        blk = edge[i:j]
        blocks.append(blk[np.lexsort([blk[:, c] for c in nz])])
        i = j
    coded = np.vstack([*blocks, _center_rows(k, center)])
    kinds = ["edge"] * len(edge) + ["center"] * center
    return _frame(coded, factors, kinds, seed)


def levels_series(factors: list[Factor], levels: int | list[float], decreasing: list[str] | None = None,
                  seed: int | None = None) -> pd.DataFrame:
    """One-factor "levels" series used for screening and for the paper's climbing tests (Tables 3, 4,
    10): all factors move together from low to high (or high to low for names in ``decreasing``) in
    ``levels`` equal steps, or through the given coded levels."""
    check_unique(factors)
    if isinstance(levels, int):
        if levels < 2:
            raise DemcalError(f"a levels series needs at least 2 levels, got {levels}")
        check_size("levels", levels, len(factors))
        steps = np.linspace(-1.0, 1.0, levels)
    else:
        steps = np.asarray(levels, dtype=float)
        if steps.size < 2:
            raise DemcalError("a levels series needs at least 2 levels")
    dec = set(decreasing or [])
    unknown = dec - {f.name for f in factors}
    if unknown:
        raise DemcalError(f"decreasing names unknown factor(s): {', '.join(sorted(unknown))}")
    coded = np.column_stack([-steps if f.name in dec else steps for f in factors])
    return _frame(coded, factors, ["level"] * len(steps), seed)


# The design kinds a study's [design], a stage's steps and `demcal doe design` name.
KINDS = ("factorial", "fractional", "pb", "ccd", "bbd", "levels")


def make_design(kind: str, factors: list[Factor], *, generators: str | list[str] | list[Generator] | None = None,
                center: int = 0, alpha: str | float = "rotatable", blocks: bool = False, levels: int = 5,
                seed: int | None = None) -> pd.DataFrame:
    """The design of one of `KINDS` over `factors` (standard order; `seed` randomises the run order):
    the one place that maps a kind's name and options to its design. `generators` only for
    `fractional`, which needs them; `alpha` and `blocks` for `ccd`; `levels` for `levels`."""
    if generators and kind != "fractional":
        raise DemcalError(f"only the fractional design takes generators (this is {kind})")
    if kind == "factorial":
        return full_factorial(factors, center=center, seed=seed)
    if kind == "fractional":
        if not generators:
            raise DemcalError("a fractional design needs generators, e.g. x5=x1*x2*x3")
        return fractional_factorial(factors, generators, center=center, seed=seed)
    if kind == "pb":
        return plackett_burman(factors, center=center, seed=seed)
    if kind == "ccd":
        return central_composite(factors, alpha=alpha, center=center, blocks=blocks, seed=seed)
    if kind == "bbd":
        return box_behnken(factors, center=center, seed=seed)
    if kind == "levels":
        return levels_series(factors, levels, seed=seed)
    raise DemcalError(f"unknown design kind {kind!r} (known: {', '.join(KINDS)})")


def identify_generators(data: pd.DataFrame, factors: list[Factor], base: list[str]) -> list[Generator]:
    """Recover the generators of a regular two-level fraction from its table: for every factor not in
    ``base``, the product of base factors (with sign) whose coded column equals the factor's column.

    Raises DemcalError when a column is not a +-1 product of the base columns.
    """
    names = [f.name for f in factors]
    unknown = [b for b in base if b not in names]
    if unknown:
        raise DemcalError(f"base factor(s) {', '.join(unknown)} are not among the factors")
    coded = {f.name: np.round(f.to_coded(data[f.name].to_numpy(dtype=float)), 9) for f in factors}
    gens = []
    for f in factors:
        if f.name in base:
            continue
        col = coded[f.name]
        hit = None
        for r in range(2, len(base) + 1):
            for word in itertools.combinations(base, r):
                prod = np.prod([coded[w] for w in word], axis=0)
                if np.array_equal(prod, col):
                    hit = Generator(f.name, word, 1)
                elif np.array_equal(-prod, col):
                    hit = Generator(f.name, word, -1)
                if hit:
                    break
            if hit:
                break
        if hit is None:
            raise DemcalError(f"column {f.name} is not a product of the base factors {', '.join(base)}")
        gens.append(hit)
    return gens
