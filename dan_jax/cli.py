"""Argument types and the parser of the example and benchmark scripts (impure boundary).

Every flag of a script is parsed by one of these ``type=`` callables, so a bad value is
refused while the command line is read, before anything is built or compiled, with one
line naming the flag and exit status 2 (argparse's usage error)::

    $ python examples/online_learning.py --arms 0
    online_learning.py: error: argument --arms: must be an integer >= 1, got '0'

Each type carries ``invalid``: sample bad values (for the command-line tests, which feed
them to every flag). Samples in braces (``"{missing}"``, ``"{file}"``, ...) name kinds of
path the tests create; see ``tests/test_cli.py``.

Bounds are sanity bounds, not tuning advice: they refuse what cannot be meant (a
negative count, NaN, a robot time that overflows the step counter), not what is unusual.

Nothing here is jitted; nothing in the library imports it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

#: most arms one script may batch (counts beyond it are typos, not populations)
MAX_ARMS = 1 << 20
#: [s] most robot time of one run: 10^6 s is 1.25e8 steps of 8 ms, within int32 step counters
MAX_SECONDS = 1e6
#: largest seed (``seed + offset`` stays a valid 32-bit seed)
MAX_SEED = 2**31 - 2**16
#: most steps or repetitions any integer count may ask for
MAX_COUNT = 2**31 - 1


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are ONE line (no usage block), exit 2.

    Errors raised after parsing (flags that conflict) go through :meth:`error` too, so
    they look the same.
    """

    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kw)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())}\n")


class ArgType:
    """An argparse ``type=``: ``parse(text) -> value`` or raise ``ValueError(reason)``.

    ``describe`` says what a valid value is ("an integer >= 1"); ``invalid`` are sample
    bad inputs; ``valid`` a sample good one (both for tests).
    """

    def __init__(self, parse: Callable[[str], Any], describe: str, invalid: Sequence[str], valid: str):
        self.parse, self.describe, self.invalid, self.valid = parse, describe, tuple(invalid), valid
        self.__name__ = describe  # argparse names the type in some messages

    def __call__(self, text: str):
        try:
            return self.parse(text)
        except (ValueError, TypeError, OverflowError, OSError) as e:
            why = str(e)
            raise argparse.ArgumentTypeError(f"must be {self.describe}, got {text!r}" + (f" ({why})" if why else ""))

    def __repr__(self):
        return f"ArgType({self.describe!r})"


def _int(text: str) -> int:
    s = text.strip()
    if not s or not s.lstrip("+-").isdigit():
        raise ValueError("")
    return int(s)


def _fmt(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _bounds(lo, hi) -> str:
    if lo is not None and hi is not None:
        return f"in [{_fmt(lo)}, {_fmt(hi)}]"
    if lo is not None:
        return f">= {_fmt(lo)}"
    return f"<= {_fmt(hi)}" if hi is not None else ""


def integer(lo: int | None = None, hi: int | None = MAX_COUNT) -> ArgType:
    """A whole number in ``[lo, hi]`` ("1.5", "nan", "1e3" are refused: counts are exact)."""

    def parse(text):
        v = _int(text)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ValueError("")
        return v

    bad = ["abc", "1.5", "nan", ""]
    if lo is not None:
        bad.append(str(lo - 1))
    if hi is not None:
        bad.append(str(10 * hi + 1))
    desc = "an integer" + (" " + _bounds(lo, hi) if _bounds(lo, hi) else "")
    return ArgType(parse, desc, bad, str(lo if lo is not None else 0))


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, inf: bool = False) -> ArgType:
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); ``+inf`` too if ``inf``."""

    def parse(text):
        v = float(text)
        if math.isnan(v) or (math.isinf(v) and not (inf and v > 0)):
            raise ValueError("")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise ValueError("")
        if hi is not None and v > hi and not (inf and math.isinf(v)):
            raise ValueError("")
        return v

    bad = ["abc", "nan", "-inf", ""] + ([] if inf else ["inf"])
    if lo is not None:
        bad += [f"{lo:g}"] if lo_open else []
        bad += [f"{lo - 1:g}"]
    if hi is not None and not inf:
        bad.append(f"{max(hi * 10, hi + 1):g}")
    if lo_open and lo is not None:
        rng = f"> {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
    else:
        rng = _bounds(lo, hi)
    desc = ("a finite number" if not inf else "a number") + (" " + rng if rng else "") + (" or inf" if inf else "")
    good = lo + 1 if lo is not None else 1.0
    return ArgType(parse, desc, bad, f"{min(good, hi) if hi is not None else good:g}")


def positive(hi: float | None = None, inf: bool = False) -> ArgType:
    """A finite number > 0 (at most ``hi``)."""
    return real(0.0, hi, lo_open=True, inf=inf)


def nonnegative(hi: float | None = None) -> ArgType:
    """A finite number >= 0 (at most ``hi``)."""
    return real(0.0, hi)


def count(lo: int = 1, hi: int = MAX_COUNT) -> ArgType:
    """A count ``>= lo`` (1 by default)."""
    return integer(lo, hi)


arms = integer(1, MAX_ARMS)
seconds = positive(MAX_SECONDS)
seed = integer(0, MAX_SEED)


def choice(*options: str) -> ArgType:
    """One of ``options`` (like ``choices=``, but with the one-line message and samples)."""

    def parse(text):
        if text not in options:
            raise ValueError("")
        return text

    return ArgType(parse, f"one of {', '.join(options)}", ["bogus", ""], options[0])


# --- paths ------------------------------------------------------------------------------------------


def _readable_file(text: str) -> Path:
    p = Path(text)
    if not text:
        raise ValueError("empty path")
    if not p.exists():
        raise ValueError("no such file")
    if not p.is_file():
        raise ValueError("not a regular file")
    with open(p, "rb") as f:  # readable at all (permissions, a broken mount)
        f.read(1)
    return p


def existing_file() -> ArgType:
    """A readable regular file."""
    return ArgType(lambda t: str(_readable_file(t)), "a readable file", ["{missing}", "{dir}", ""], "{file}")


def json_file(key: str | None = None) -> ArgType:
    """A readable JSON file (holding a top-level ``key`` if given)."""

    def parse(text):
        p = _readable_file(text)
        try:
            obj = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"not JSON: {e}") from None
        if key is not None and (not isinstance(obj, dict) or key not in obj):
            raise ValueError(f"no {key!r} entry")
        return p

    what = "a JSON file" + (f" with a {key!r} entry" if key else "")
    return ArgType(
        parse,
        what,
        ["{missing}", "{dir}", "{notjson}"] + (["{json}"] if key else []),
        "{json_" + key + "}" if key else "{json}",
    )


def directory(containing: str | None = None) -> ArgType:
    """An existing directory (holding the file ``containing`` if given)."""

    def parse(text):
        p = Path(text)
        if not text or not p.is_dir():
            raise ValueError("no such directory" if not p.exists() else "not a directory")
        if containing and not (p / containing).is_file():
            raise ValueError(f"no {containing} in it")
        return p

    what = "a directory" + (f" holding {containing}" if containing else "")
    return ArgType(
        parse,
        what,
        ["{missing}", "{file}", ""] + (["{dir}"] if containing else []),
        "{dir_" + re.sub(r"\W", "_", containing) + "}" if containing else "{dir}",
    )


def checkpoint_dir() -> ArgType:
    """A folder of saved checkpoints (``dan_jax.checkpoint``: at least one ``step_*``)."""

    def parse(text):
        p = Path(text)
        if not text or not p.is_dir():
            raise ValueError("no such directory" if not p.exists() else "not a directory")
        if not any(c.is_dir() and re.fullmatch(r"step_\d+", c.name) for c in p.iterdir()):
            raise ValueError("no step_* checkpoint in it")
        return str(p)

    return ArgType(parse, "a checkpoint folder", ["{missing}", "{file}", "{dir}", ""], "{checkpoint}")


def out_dir() -> ArgType:
    """A folder to write into: absent (created later) or a writable directory, never a file."""

    def parse(text):
        p = Path(text)
        if not text:
            raise ValueError("empty path")
        if p.exists() and not p.is_dir():
            raise ValueError("exists and is not a directory")
        parent = next((q for q in [p, *p.parents] if q.exists()), Path("."))
        if not parent.is_dir():
            raise ValueError(f"{parent} is not a directory")
        if not os.access(parent, os.W_OK):
            raise ValueError(f"{parent} is not writable")
        return str(p)

    return ArgType(parse, "a folder to write into", ["{file}", "{file}/sub", ""], "{new}")


def out_file(new: bool = False) -> ArgType:
    """A file to write: not a directory, its folder writable (and, if ``new``, not there yet)."""

    def parse(text):
        p = Path(text)
        if not text:
            raise ValueError("empty path")
        if p.is_dir():
            raise ValueError("is a directory")
        if new and p.exists():
            raise ValueError("exists; not overwriting it")
        parent = next((q for q in p.parents if q.exists()), Path("."))
        if not parent.is_dir():
            raise ValueError(f"{parent} is not a directory")
        if not os.access(parent, os.W_OK):
            raise ValueError(f"{parent} is not writable")
        return str(p)

    bad = ["{dir}", "{file}/x.json", ""] + (["{file}"] if new else [])
    return ArgType(parse, "a new file to write" if new else "a file to write", bad, "{new}.json")


# --- chunked durations ------------------------------------------------------------------------------


def steps(seconds: float, dt: float) -> int:
    """Whole control steps of ``seconds`` (nearest; at least one)."""
    return max(1, round(seconds / dt))


def fit_chunk(step_counts: Sequence[int], default: int, minimum: int = 50, multiple_of: int = 1) -> int | None:
    """The largest chunk ``<= default`` (a multiple of ``multiple_of``) dividing every count,
    if one is ``>= min(minimum, counts)``.

    >>> fit_chunk([7500, 2500, 5000, 1875], 250)   # --seconds 60: 20 s snapshots, 15 s evaluation
    125
    >>> fit_chunk([1009], 250) is None             # a prime count: only tiny chunks divide it
    True
    """
    g = 0
    for n in step_counts:
        g = math.gcd(g, int(n))
    floor = min(minimum, g)
    for c in range(min(default, g), max(floor, 1) - 1, -1):
        if g % c == 0 and c % multiple_of == 0:
            return c
    return None


@dataclasses.dataclass(frozen=True)
class Durations:
    """Chunked run lengths: every one a whole number of ``chunk`` control steps.

    Attributes:
      chunk: control steps per compiled call.
      seconds: [s] the learning run.
      snapshots: [s] times the learned networks are saved at (within ``[0, seconds]``).
      eval_seconds: [s] evaluation run (None: the script has none).
      rounded: what was rounded to fit, for the user ("" if nothing).
    """

    chunk: int
    seconds: float
    snapshots: tuple[float, ...]
    eval_seconds: float | None
    rounded: str

    def describe(self, dt: float) -> str:
        snaps = "/".join(f"{t:g}" for t in self.snapshots)
        parts = [f"learn {self.seconds:g} s"] + ([f"snapshots at {snaps} s"] if len(self.snapshots) > 1 else [])
        if self.eval_seconds is not None:
            parts.append(f"evaluate {self.eval_seconds:g} s")
        parts.append(f"chunk {self.chunk} steps ({self.chunk * dt:g} s)")
        return "durations: " + ", ".join(parts) + (f" [{self.rounded}]" if self.rounded else "")


def _whole(s: float, dt: float) -> bool:
    return abs(s / dt - round(s / dt)) < 1e-6


def fit_durations(
    seconds: float,
    dt: float,
    *,
    chunk: int | None = None,
    eval_seconds: float | None = None,
    eval_fraction: float | None = None,
    snapshot_fractions: Sequence[float] = (),
    learn: bool = True,
    default_chunk: int = 250,
    multiple_of: tuple[str, int] | None = None,
) -> Durations:
    """Fit a script's run lengths to whole chunks of control steps (pure).

    The runner steps whole chunks (one compiled call each), so the learning run, each
    snapshot time and the evaluation must be whole chunks. What the user typed is kept
    exactly when it can be; what was derived follows it:

    * ``chunk`` given (the user typed ``--chunk``): ``seconds`` (if ``learn``) and an
      explicit ``eval_seconds`` must be whole chunks, else ``ValueError`` naming the flag;
      derived snapshot times and the default evaluation (``eval_fraction * seconds``)
      are rounded to the nearest whole chunk (at least one).
    * ``multiple_of = (flag, k)``: the chunk must be a multiple of ``k`` (e.g. the
      learner's ``--update-every``): a typed ``chunk`` that is not is refused, a fitted one
      is chosen among multiples of ``k``.
    * no ``chunk``: the largest chunk ``<= default_chunk`` (and >= 50 steps) that divides
      every length, derived ones included; else one that divides what the user typed
      (derived lengths rounded to it); else ``default_chunk``, with every length rounded
      to whole chunks.

    >>> d = fit_durations(60.0, 0.008, eval_fraction=0.25, snapshot_fractions=(0, 1/3, 2/3, 1))
    >>> d.chunk, d.snapshots, d.eval_seconds
    (125, (0.0, 20.0, 40.0, 60.0), 15.0)
    >>> fit_durations(30.0, 0.008, eval_fraction=0.25).eval_seconds   # 7.5 s -> 4 chunks of 2 s
    8.0
    """
    n_s = steps(seconds, dt)
    n_e = None if eval_seconds is None else steps(eval_seconds, dt)
    typed = {"--seconds": (seconds, n_s)} if learn else {}
    if eval_seconds is not None:
        typed["--eval-seconds"] = (eval_seconds, n_e)
    derived = [f * n_s for f in snapshot_fractions if learn]
    if eval_seconds is None and eval_fraction is not None:
        derived.append(eval_fraction * n_s)
    notes = []
    flag_k, k = multiple_of or ("", 1)
    if chunk is not None and chunk % k:
        raise ValueError(f"--chunk {chunk} is not a multiple of {flag_k} {k}")
    if chunk is not None:
        for flag, (s, n) in typed.items():
            if not _whole(s, dt) or n % chunk:
                raise ValueError(
                    f"{flag} {s:g} s is {s / dt:g} control steps of {dt * 1e3:g} ms, not a multiple "
                    f"of --chunk {chunk} ({chunk * dt:g} s): use a multiple of {chunk * dt:g} s "
                    "or leave --chunk out"
                )
        c = chunk
    else:
        for flag, (s, n) in typed.items():
            if not _whole(s, dt):
                notes.append(f"{flag} {s:g} s rounded to {n * dt:g} s (whole {dt * 1e3:g} ms steps)")
        counts = [n for _, n in typed.values()]
        exact = all(abs(x - round(x)) < 1e-6 for x in derived)
        c = fit_chunk(counts + [round(x) for x in derived], default_chunk, multiple_of=k) if exact and counts else None
        if c is None and counts:
            c = fit_chunk(counts, default_chunk, multiple_of=k)
        if c is None:
            c = max(k, min(default_chunk, max(counts, default=default_chunk)) // k * k)
            for flag, (s, n) in typed.items():
                m = max(1, round(n / c)) * c
                if m != n:
                    notes.append(f"{flag} {s:g} s rounded to {m * dt:g} s (whole chunks)")
                if flag == "--seconds":
                    n_s = m
                else:
                    n_e = m
    snaps = sorted({min(n_s, max(0, round(f * n_s / c) * c)) for f in snapshot_fractions}) if learn else []
    if learn and any(abs(f * n_s - s) > 1e-6 for f, s in zip(sorted(snapshot_fractions), snaps)):
        notes.append("snapshot times rounded to whole chunks")
    if eval_seconds is None and eval_fraction is not None:
        n_e = max(c, round(eval_fraction * n_s / c) * c)
        if abs(n_e - eval_fraction * n_s) > 1e-6:
            notes.append(f"default evaluation {eval_fraction * n_s * dt:g} s rounded to whole chunks")
    return Durations(
        chunk=c,
        seconds=n_s * dt,
        snapshots=tuple(m * dt for m in snaps),
        eval_seconds=None if n_e is None else n_e * dt,
        rounded="; ".join(notes),
    )


def typed(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> set[str]:
    """The ``dest`` of every option the user typed in ``argv`` (None: ``sys.argv[1:]``).

    Tells a value typed on purpose from a default, even one equal to the default, so a
    derived value (a fitted chunk, an auto-scaled threshold) never overrides what the
    user asked for.
    """
    saved = [(a, a.default, a.required) for a in p._actions]
    try:
        for a in p._actions:
            a.default, a.required = argparse.SUPPRESS, False
        ns, _ = p.parse_known_args(argv)
    finally:
        for a, d, r in saved:
            a.default, a.required = d, r
    return set(vars(ns))


def driver_flags(p: argparse.ArgumentParser) -> None:
    """The flags of a script that runs :func:`dan_jax.driver.run` on a (replayed) robot.

    ``--prewarm-ms`` [ms] (``driver.run(prewarm_s=...)``, 0: off) and ``--realtime-priority``
    (``driver.run(realtime_priority=...)``, default: the normal scheduling policy), defined
    once so that every such script reads them alike.
    """
    p.add_argument(
        "--prewarm-ms",
        type=nonnegative(7.0),
        default=1.0,
        help="[ms] driver.run(prewarm_s=...): a throw-away step this long before each measurement (0: off)",
    )
    p.add_argument(
        "--realtime-priority",
        type=count(1, 99),
        default=None,
        help="driver.run(realtime_priority=...): the driver's thread under SCHED_FIFO at this priority "
        "(Linux; root or CAP_SYS_NICE; default: the normal policy)",
    )
