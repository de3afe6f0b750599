"""Ratios: parsing ``--ratio``, reducing it to integers, and one period of the schedule (Tijdeman's rule)."""

from __future__ import annotations

import functools
import math
import re
from fractions import Fraction

import numpy as np

from .errors import MixError

#: longest schedule period (sum of the integer ratio); ratios needing more are approximated (and reported).
MAX_PERIOD = 1_000_000
#: largest decimal exponent a --ratio part may carry (1e400 is fine; 1e999999999 would exhaust memory).
MAX_EXPONENT = 1000
_EXPONENT = re.compile(r"[eE]\s*([-+]?\d+)\s*$")


def parse_ratio(text: str, names) -> list:
    """``"10:10:1:1"`` (positional) or ``"openscene=10,nuscenes=10,..."`` (named) -> one Fraction per source.

    Parts are positive numbers written as integers, decimals (``1.5``, ``2.5e-3``, ``1e400``) or fractions
    (``3/2``), parsed exactly; exponents beyond +-1000 are refused. Named parts are matched to ``names`` (the
    manifests' ``source`` fields) case-insensitively; every source needs one. See :func:`integer_ratio` for how
    they become the integer schedule.
    """
    names = [str(n) for n in names]
    text = str(text).strip()
    if not text:
        raise MixError("--ratio is empty")

    def num(part, what):
        text = part.strip()
        m = _EXPONENT.search(text)
        if m and abs(int(m.group(1))) > MAX_EXPONENT:  # Fraction would build a number of that many digits
            raise MixError(f"--ratio part {what!r}: exponents beyond +-{MAX_EXPONENT} are not accepted")
        try:
            v = Fraction(text)
        except (ValueError, ZeroDivisionError):
            raise MixError(f"--ratio part {what!r} is not a number (integers, decimals such as 1.5 or 2e-3, "
                           f"or fractions such as 3/2)") from None
        if v == 0:
            raise MixError(f"--ratio part {what!r} is 0: leave that source out of the mix instead")
        if v < 0:
            raise MixError(f"--ratio part {what!r} is negative: weights are relative shares, each above 0 "
                           f"(e.g. 10:10:1:1)")
        return v

    if "=" not in text:
        parts = text.split(":")
        if len(parts) != len(names):
            raise MixError(f"--ratio {text!r} has {len(parts)} part(s) but {len(names)} manifest(s) were given")
        return [num(p, p) for p in parts]
    folded = [n.casefold() for n in names]
    dupes = sorted({n for n in folded if folded.count(n) > 1})
    if dupes:
        raise MixError(f"named --ratio is ambiguous: several manifests have source {dupes[0]!r}; "
                       f"use the positional form")
    out = [None] * len(names)
    for item in text.split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise MixError(f"--ratio part {item.strip()!r} is not NAME=WEIGHT (do not mix named and positional)")
        name, value = item.split("=", 1)
        key = name.strip().casefold()
        if key not in folded:
            raise MixError(f"--ratio names {name.strip()!r}, which is not a source here "
                           f"(sources: {', '.join(names)})")
        i = folded.index(key)
        if out[i] is not None:
            raise MixError(f"--ratio names {name.strip()!r} twice")
        out[i] = num(value, item.strip())
    missing = [n for n, v in zip(names, out) if v is None]
    if missing:
        raise MixError(f"--ratio gives no weight for {', '.join(missing)}")
    return out


def integer_ratio(fracs, max_period=None):
    """Positive Fractions -> (integer ratio reduced by its gcd, exact: bool).

    When the exact integer ratio's sum exceeds ``max_period`` it is approximated by a largest-remainder
    apportionment of ``max_period`` (every source keeps at least 1); ``exact`` is then False.
    """
    max_period = MAX_PERIOD if max_period is None else int(max_period)
    fracs = [Fraction(f) for f in fracs]
    if not fracs or any(f <= 0 for f in fracs):
        raise MixError("ratio parts must be positive")
    if len(fracs) > max_period:
        raise MixError(f"more than {max_period} sources")
    den = math.lcm(*(f.denominator for f in fracs))
    ints = [int(f * den) for f in fracs]
    g = math.gcd(*ints)
    ints = [v // g for v in ints]
    if sum(ints) <= max_period:
        return ints, True
    total = sum(fracs)
    ideal = [f / total * max_period for f in fracs]
    out = [max(1, math.floor(x)) for x in ideal]
    left = max_period - sum(out)
    # hand the remaining units to the largest remainders (ties: earlier source); take back from the largest
    # parts if the floors of 1 overshot
    order = sorted(range(len(out)), key=lambda i: (-(ideal[i] - math.floor(ideal[i])), i))
    i = 0
    while left > 0:
        out[order[i % len(order)]] += 1
        left -= 1
        i += 1
    while left < 0:  # take back from the parts above 1 that gained most over their ideal share
        j = max((i for i in range(len(out)) if out[i] > 1), key=lambda i: (out[i] - ideal[i], -i))
        out[j] -= 1
        left += 1
    g = math.gcd(*out)
    return [v // g for v in out], False


@functools.lru_cache(maxsize=32)
def _period_cached(ratio: tuple) -> np.ndarray:
    labels = _tijdeman(ratio)
    _check_period(ratio, labels)
    labels.setflags(write=False)
    return labels


def build_period(ratio) -> np.ndarray:
    """One period (length ``sum(ratio)``) of source labels, by Tijdeman's chairman-assignment rule.

    At step n (1-based) the candidates are the sources whose deficit ``w_s n - c_s`` is at least ``1/(2k-2)``;
    of those the one with the earliest deadline ``(c_s + 1 - 1/(2k-2)) / w_s`` wins (ties: lower index). All
    arithmetic is exact (integers). The result is verified: ``|c_s(n) - w_s n| < 1`` for every n of the period.
    """
    ratio = tuple(int(r) for r in ratio)
    if not ratio or any(r <= 0 for r in ratio):
        raise MixError("ratio parts must be positive integers")
    if sum(ratio) > MAX_PERIOD:
        raise MixError(f"ratio period {sum(ratio)} exceeds {MAX_PERIOD}")
    return _period_cached(ratio)


def _tijdeman(ratio: tuple) -> np.ndarray:
    k, R = len(ratio), sum(ratio)
    dtype = np.int8 if k < 128 else (np.int16 if k < 32768 else np.int32)
    if k == 1:
        return np.zeros(R, dtype)
    D = 2 * k - 2
    counts = [0] * k
    out = np.empty(R, dtype)
    rng = range(k)
    for n in range(1, R + 1):
        best, bnum, brat = -1, 0, 1
        for s in rng:
            r = ratio[s]
            c = counts[s]
            # deficit r/R*n - c >= 1/D  <=>  D*(r*n - c*R) >= R
            if D * (r * n - c * R) >= R:
                num = (c + 1) * D - 1  # deadline (c + 1 - 1/D) * R / r, up to the common factor R/D
                if best < 0 or num * brat < bnum * r:
                    best, bnum, brat = s, num, r
        if best < 0:  # impossible: the deficits sum to 1, so the largest is >= 1/k >= 1/D
            raise MixError(f"internal error: no source eligible at step {n} of ratio {ratio}")
        out[n - 1] = best
        counts[best] += 1
    return out


def _check_period(ratio: tuple, labels: np.ndarray) -> None:
    R = sum(ratio)
    n = np.arange(1, R + 1, dtype=np.int64)
    for s, r in enumerate(ratio):
        c = np.cumsum(labels == s, dtype=np.int64)
        dev = np.abs(c * R - r * n)  # = R * |c_s(n) - w_s n|
        if dev.max(initial=0) >= R or c[-1] != r:
            raise MixError(f"internal error: the schedule for ratio {ratio} breaks the prefix bound for source "
                           f"{s} (max deviation {dev.max() / R:.3f})")
