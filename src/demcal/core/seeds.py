"""Random seeds for LIGGGHTS, which wants a distinct prime above 10000 for every template,
distribution and insertion (a clash aborts the run)."""

from __future__ import annotations

from functools import lru_cache


def _is_prime(n: int) -> bool:
    if n < 2 or n % 2 == 0:
        return n == 2
    f = 3
    while f * f <= n:
        if n % f == 0:
            return False
        f += 2
    return True


@lru_cache(maxsize=4096)
def _prime_seeds(seed: int, count: int) -> tuple[int, ...]:
    start = 10007 + 1009 * count * seed
    out: list[int] = []
    n = start
    while len(out) < count:
        if _is_prime(n):
            out.append(n)
        n += 1
    return tuple(out)


def prime_seeds(seed: int, count: int) -> list[int]:
    """`count` distinct primes derived from a study seed; different seeds give disjoint sets."""
    # Cached: every condition of a study reuses its replicates' seeds.
    return list(_prime_seeds(seed, count))
