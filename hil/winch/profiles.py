"""Winch heave references, sampled once per base tick (1 ms, ``canlayer.timebase``).

Every profile is the vessel's HEAVE in metres (positive up, float64), sample ``k`` for tick ``k``
(``t = k ms``); a run of ``duration_s`` seconds has ``round(duration_s * 1000)`` samples. The
ECU converts it to motor revolutions through its drum diameter (``rev = heave_m / (pi * D)``,
D = 0.446 m: 1 m of heave is 0.7137 rev) and delays it by ``sp_delay_ms`` (0.2 s) to make its
set point; the plant sends it in ``WINCH_HEAVE.HeavePosition``. Values are kept inside that
signal's range, ``[HEAVE_MIN_M, HEAVE_MAX_M]`` = [-16, 15.9995] m (clipped: only a JONSWAP sea
of Hs close to 16 m ever reaches it).

The paper (seed proportional-valve-winch-heave-mpc.txt, section IV) used two records that are
not available to us (its frequency digits were lost in the text, the benchmark was digitized
from a figure of another paper). What is below is OUR choice, made to be like them, with the
numbers given so that anyone can rebuild them.

Start: every wave profile (``testcase``, ``benchmark``, ``jonswap``, ``sine``) is multiplied by
a cosine taper ``w(t) = (1 - cos(pi * t / TAPER_S)) / 2`` for ``t < TAPER_S`` = 5 s (1 after):
it starts at exactly 0 m with zero slope, so the ECU's INIT and the loop's start see no jump.
``step`` holds 0 m instead.

``testcase``
    The paper: "artificially generated to represent motions a vessel might experience while at
    sea", "prominent frequency modes at _ Hz, _ Hz and _ Hz" (digits lost). Ours: three modes
    ``sum A_i * sin(2*pi*f_i*t + phi_i)`` with f = 0.08, 0.125, 0.2 Hz (periods 12.5, 8, 5 s),
    A = 0.6, 0.3, 0.15 m, phi = 0, 1.1, 2.3 rad (fixed). The amplitudes are set so that the
    paper's PID loop, taken as linear (Kp = 8 V/rev, 1.8 rps/V, first-order speed loop with its
    corner at 24 rad/s, proportional part only), would leave a tracking error std of about
    2.1 cm (the paper measured 2.11 cm): ``|1/(1 + L(j*2*pi*f))| * A`` per mode with
    ``L(s) = 14.4 / (s * (s/24 + 1))`` gives 2.10 cm (a tick-by-tick simulation of that loop
    too). Heave std 0.49 m, peak 1.04 m; peak heave velocity 0.71 m/s (the bound
    ``sum 2*pi*f_i*A_i`` is 0.73 m/s), 0.51 rev/s at the motor.
``benchmark``
    The paper's benchmark was "digitized from Kuchler et al." (IEEE/ASME Trans. Mechatronics
    16(2), 2011), which we do not have. Ours is a benchmark-LIKE record, not theirs: the narrow-
    band irregular heave of a supply vessel, 30 components from a JONSWAP spectrum (below) of
    Hs = 1.75 m, Tp = 9 s, gamma = 3.3, at frequencies spread over [0.6/Tp, 2.0/Tp] (one per
    equal bin, uniformly jittered within it) with random phases, drawn with the FIXED internal
    seed ``BENCHMARK_SEED`` = 2011: the same record for every run seed. Amplitudes scaled so
    that the components' variance is (Hs/4)^2 (a finite record's differs: 4 * std over the
    first 600 s is 1.91 m, closely spaced components beat slowly). The linear P-loop estimate
    above gives 2.43 cm (the paper's PID: 2.4 cm). Peak heave 1.19 m and peak heave velocity
    0.97 m/s (0.69 rev/s) over the first 600 s (0.92 m/s in the first 100 s).
``jonswap``
    A random sea state: the JONSWAP spectrum (DNV-RP-C205 3.5.5, in Hz)
    ``S(f) = A_g * 5/16 * Hs^2 * fp^4 * f^-5 * exp(-5/4 * (fp/f)^4) * gamma^r``,
    ``r = exp(-(f - fp)^2 / (2 * sigma^2 * fp^2))``, ``sigma = 0.07`` (f <= fp) / 0.09,
    ``fp = 1/Tp``, ``gamma = 3.3``, ``A_g = 1 - 0.287 ln(gamma)``, with ``hs_m`` (default 2 m)
    and ``tp_s`` (default 9 s). ``JONSWAP_COMPONENTS`` = 200 components, one per equal bin of
    [0.4/Tp, 3.0/Tp] at a uniformly random frequency within its bin (so the record never
    repeats), amplitude ``sqrt(2 * S(f_i) * df)`` scaled so that the components' variance is
    (Hs/4)^2 (the band holds 99.2 % of the spectrum's; 4 * std of a 20-minute record is within
    3.5 % of Hs, seeds 0-9), random phase; the seed draws the
    frequencies and phases. The heave is the sea surface's vertical displacement taken as the
    vessel's heave: an ASSUMPTION that the vessel's heave RAO is 1 (a vessel much shorter than
    the waves). Hs = 2 m, Tp = 9 s: heave velocity std 0.43 m/s, peaks 1.3-1.5 m/s (about
    1 rev/s) over 10 minutes (seeds 0-4), more than the paper's records asked of its winch.
``step``
    0 m for ``t < STEP_AT_S`` = 5 s, then a plain (unsmoothed) step to ``STEP_M`` = 0.5 m (0.357
    rev at the motor).
``sine``
    ``w(t) * SINE_AMP_M * sin(2*pi * SINE_HZ * t)``, 1 m amplitude at 0.1 Hz (peak velocity
    0.63 m/s).

:func:`csv_setpoints` reads a user record (``t_s,heave_m``; see its docstring). All errors are
:class:`ProfileError` with a one-line message, printed to the user as ``error: <message>``.
"""

from __future__ import annotations

import math
import re
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from canlayer.timebase import TICK_S
from hil.setpoints import CHUNK_TICKS, Evaluator, Setpoints  # noqa: F401

__all__ = [
    "PROFILES",
    "CSV_HEADER",
    "ProfileError",
    "Setpoints",
    "Waves",
    "n_ticks",
    "jonswap_spectrum",
    "jonswap_waves",
    "profile_setpoints",
    "make_profile",
    "csv_setpoints",
]

PROFILES = ("testcase", "benchmark", "jonswap", "step", "sine")
CSV_HEADER = "t_s,heave_m"

# WINCH_HEAVE.HeavePosition (dbc/winch.dbc): 16-bit signed, Q11 m.
HEAVE_MIN_M = -16.0
HEAVE_MAX_M = 16.0 - 2.0**-11

TAPER_S = 5.0  # cosine ramp-in of every wave profile [s]

TESTCASE_HZ = (0.08, 0.125, 0.2)  # our choice (the paper's digits were lost)
TESTCASE_AMP_M = (0.6, 0.3, 0.15)  # the linear P-loop estimate gives ~2.1 cm (see docstring)
TESTCASE_PHASE_RAD = (0.0, 1.1, 2.3)

BENCHMARK_SEED = 2011  # fixed: the benchmark is one record whatever the run's seed
BENCHMARK_HS_M = 1.75
BENCHMARK_TP_S = 9.0
BENCHMARK_COMPONENTS = 30
BENCHMARK_BAND = (0.6, 2.0)  # x 1/Tp: narrow band

JONSWAP_GAMMA = 3.3  # peak enhancement (REFERENCE section 9)
JONSWAP_HS_M = 2.0
JONSWAP_TP_S = 9.0
JONSWAP_COMPONENTS = 200
JONSWAP_BAND = (0.4, 3.0)  # x 1/Tp
HS_RANGE_M = (0.0, 16.0)  # (exclusive, inclusive): the HeavePosition range
TP_RANGE_S = (1.0, 30.0)  # (exclusive, inclusive)

STEP_AT_S = 5.0
STEP_M = 0.5
SINE_AMP_M = 1.0
SINE_HZ = 0.1


class ProfileError(ValueError):
    """Invalid profile request or profile file (one-line, user-facing message)."""


def n_ticks(duration_s: float) -> int:
    """Ticks in a run of ``duration_s`` seconds, ``round(duration_s / 1 ms)``; ProfileError
    unless that is a finite number giving at least one tick."""
    try:
        d = float(duration_s)
    except (TypeError, ValueError):
        raise ProfileError(f"duration must be a number of seconds, got {duration_s!r}") from None
    if not math.isfinite(d):
        raise ProfileError(f"duration must be finite, got {duration_s!r}")
    n = round(d / TICK_S)
    if n < 1:
        raise ProfileError(f"duration must be at least 1 ms, got {duration_s!r} s")
    return n


# ------------------------------------------------------------------------------ waves


_BLOCK_TICKS = 64


@dataclass(frozen=True)
class Waves:
    """A sum of sines ``sum amp_m * sin(2*pi*freq_hz*t + phase_rad)`` [m]."""

    freq_hz: np.ndarray
    amp_m: np.ndarray
    phase_rad: np.ndarray

    def at_ticks(self, ks: np.ndarray) -> np.ndarray:
        """The sum at ticks ``ks`` (t = k ms). Tick ``k = 64*b + j`` is ``sin(A_b + B_j)`` per
        component, ``A_b`` the phase at the start of its 64-tick block, ``B_j`` the offset's:
        ``sin A_b cos B_j + cos A_b sin B_j`` summed over the components is two matrix
        products, one ``sin``/``cos`` per block and component instead of per tick (a 200-
        component sea costs a few ms per simulated minute). A tick's value depends on its index
        only, never on the chunk it is asked in."""
        ks = np.asarray(ks, dtype=np.int64)
        if ks.size == 0:
            return np.zeros(0)
        blocks, pos = np.unique(ks // _BLOCK_TICKS, return_inverse=True)
        w = 2.0 * np.pi * self.freq_hz  # [rad/s]
        a = np.outer(blocks * (_BLOCK_TICKS * TICK_S), w) + self.phase_rad  # (blocks, comps)
        b = np.outer(w, np.arange(_BLOCK_TICKS) * TICK_S)  # (comps, 64)
        amp = self.amp_m[:, None]
        # einsum, not BLAS: each value summed in the same order whatever the number of blocks
        grid = (np.einsum("bc,cj->bj", np.sin(a), amp * np.cos(b))
                + np.einsum("bc,cj->bj", np.cos(a), amp * np.sin(b)))
        return grid[pos.ravel(), ks % _BLOCK_TICKS]

    @property
    def std_m(self) -> float:
        """The long-record standard deviation, ``sqrt(sum amp^2 / 2)`` [m]."""
        return float(np.sqrt(np.sum(self.amp_m**2) / 2.0))


def jonswap_spectrum(f_hz: np.ndarray, hs_m: float, tp_s: float,
                     gamma: float = JONSWAP_GAMMA) -> np.ndarray:
    """JONSWAP variance density S(f) [m^2/Hz] (DNV-RP-C205 eq. 3.5.5 written in Hz)."""
    f = np.asarray(f_hz, dtype=np.float64)
    fp = 1.0 / tp_s
    sigma = np.where(f <= fp, 0.07, 0.09)
    r = np.exp(-((f - fp) ** 2) / (2.0 * sigma**2 * fp**2))
    a_gamma = 1.0 - 0.287 * math.log(gamma)
    return a_gamma * 5.0 / 16.0 * hs_m**2 * fp**4 * f**-5 * np.exp(-1.25 * (fp / f) ** 4) \
        * gamma**r


def jonswap_waves(hs_m: float, tp_s: float, components: int, band: tuple[float, float],
                  rng: np.random.Generator) -> Waves:
    """Random-phase components of a JONSWAP sea: one per equal bin of ``band`` (x 1/Tp) at a
    uniformly random frequency in its bin, amplitudes scaled so that ``4 * std = hs_m``."""
    lo_hz, hi_hz = band[0] / tp_s, band[1] / tp_s
    df_hz = (hi_hz - lo_hz) / components
    f = lo_hz + (np.arange(components) + rng.uniform(0.0, 1.0, components)) * df_hz
    amp = np.sqrt(2.0 * jonswap_spectrum(f, hs_m, tp_s) * df_hz)
    amp *= (hs_m / 4.0) / np.sqrt(np.sum(amp**2) / 2.0)
    return Waves(f, amp, rng.uniform(0.0, 2.0 * np.pi, components))


def taper(t_s: np.ndarray) -> np.ndarray:
    """The cosine ramp-in: 0 at t = 0 (zero slope), 1 from ``TAPER_S`` on."""
    return np.where(t_s < TAPER_S, 0.5 * (1.0 - np.cos(np.pi * np.minimum(t_s, TAPER_S)
                                                       / TAPER_S)), 1.0)


def _tapered(waves: Waves) -> Evaluator:
    def evaluate(ks: np.ndarray) -> np.ndarray:
        return np.clip(taper(ks * TICK_S) * waves.at_ticks(ks), HEAVE_MIN_M, HEAVE_MAX_M)

    return evaluate


def _testcase(seed: int, hs_m: float, tp_s: float) -> Evaluator:
    return _tapered(Waves(np.array(TESTCASE_HZ), np.array(TESTCASE_AMP_M),
                          np.array(TESTCASE_PHASE_RAD)))


def benchmark_waves() -> Waves:
    """The benchmark-like record's components (fixed seed: the same for every run)."""
    rng = np.random.default_rng(BENCHMARK_SEED)
    return jonswap_waves(BENCHMARK_HS_M, BENCHMARK_TP_S, BENCHMARK_COMPONENTS, BENCHMARK_BAND,
                         rng)


def _benchmark(seed: int, hs_m: float, tp_s: float) -> Evaluator:
    return _tapered(benchmark_waves())


def _jonswap(seed: int, hs_m: float, tp_s: float) -> Evaluator:
    rng = np.random.default_rng([seed, 0x5EED_0101])
    return _tapered(jonswap_waves(hs_m, tp_s, JONSWAP_COMPONENTS, JONSWAP_BAND, rng))


def _step(seed: int, hs_m: float, tp_s: float) -> Evaluator:
    at_tick = round(STEP_AT_S / TICK_S)
    return lambda ks: np.where(ks >= at_tick, STEP_M, 0.0)


def _sine(seed: int, hs_m: float, tp_s: float) -> Evaluator:
    return _tapered(Waves(np.array([SINE_HZ]), np.array([SINE_AMP_M]), np.array([0.0])))


_MAKERS: dict[str, Callable[[int, float, float], Evaluator]] = {
    "testcase": _testcase,
    "benchmark": _benchmark,
    "jonswap": _jonswap,
    "step": _step,
    "sine": _sine,
}


def _seed(seed: object) -> int:
    try:
        seed_i = int(seed)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise ProfileError(f"seed must be an integer, got {seed!r}") from None
    if seed_i < 0:
        raise ProfileError(f"seed must be >= 0, got {seed_i}")
    return seed_i


def _in_range(name: str, value: object, bounds: tuple[float, float], unit: str) -> float:
    """``value`` as a float in ``(lo, hi]``, else a one-line ProfileError."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ProfileError(f"{name} must be a number, got {value!r}") from None
    lo, hi = bounds
    if not (math.isfinite(x) and lo < x <= hi):
        raise ProfileError(f"{name} must be in ({lo:g}, {hi:g}] {unit}, got {value!r}")
    return x


def profile_setpoints(name: str, duration_s: float, seed: int = 0, hs_m: float | None = None,
                      tp_s: float | None = None) -> Setpoints:
    """The heave [m] of profile ``name`` (one of PROFILES), generated in chunks.

    ``seed`` only changes ``jonswap``; ``hs_m`` (significant height, default 2 m) and ``tp_s``
    (peak period, default 9 s) are the ``jonswap`` sea state and a ProfileError for the other
    profiles (they would be silently ignored). The same arguments always give the same record,
    and a longer run starts with the same samples.
    """
    if name not in _MAKERS:
        raise ProfileError(f"unknown profile {name!r} (choose from {', '.join(PROFILES)})")
    if name != "jonswap" and (hs_m is not None or tp_s is not None):
        raise ProfileError(f"hs/tp set the jonswap sea state; profile {name!r} takes none")
    n = n_ticks(duration_s)
    hs = _in_range("hs", JONSWAP_HS_M if hs_m is None else hs_m, HS_RANGE_M, "m")
    tp = _in_range("tp", JONSWAP_TP_S if tp_s is None else tp_s, TP_RANGE_S, "s")
    return Setpoints(_MAKERS[name](_seed(seed), hs, tp), n)


def make_profile(name: str, duration_s: float, seed: int = 0, hs_m: float | None = None,
                 tp_s: float | None = None) -> np.ndarray:
    """:func:`profile_setpoints` as one whole float64 array (tests, tools)."""
    return profile_setpoints(name, duration_s, seed, hs_m, tp_s).array()


# ------------------------------------------------------------------------------ CSV

CSV_MAX_BYTES = 16 << 20  # a record is points, not samples: 16 MiB is ~1M rows
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf(?:inity)?|nan)",
                     re.IGNORECASE)  # non-finite words parse, to be refused as not finite


def _read_text(path: Path) -> str:
    """The file's text, read bounded: a regular file of at most ``CSV_MAX_BYTES`` (so
    ``/dev/zero`` or a FIFO is refused, never read forever)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ProfileError(f"{path}: is a directory, not a CSV file")
    if not stat.S_ISREG(st.st_mode):
        raise ProfileError(f"{path}: not a regular file (a device, FIFO or socket)")
    if st.st_size > CSV_MAX_BYTES:
        raise ProfileError(f"{path}: {st.st_size} bytes, more than the {CSV_MAX_BYTES} allowed")
    try:
        with path.open("rb") as f:
            data = f.read(CSV_MAX_BYTES + 1)  # the file may have grown since the stat
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(data) > CSV_MAX_BYTES:
        raise ProfileError(f"{path}: more than the {CSV_MAX_BYTES} bytes allowed")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not a UTF-8 text file") from None


def _row(path: Path, lineno: int, line: str) -> tuple[float, float]:
    """One ``t_s,heave_m`` row as two finite floats (plain decimals: no ``1_0``, ``0x10``)."""
    fields = [f.strip() for f in line.split(",")]
    if len(fields) != 2:
        raise ProfileError(f"{path}:{lineno}: expected 2 fields, got {len(fields)}")
    parsed: list[float] = []
    for name, field in zip(("t_s", "heave_m"), fields, strict=True):
        if not _NUMBER.fullmatch(field):
            raise ProfileError(f"{path}:{lineno}: {name} is not a number: '{field}'")
        x = float(field)
        if not math.isfinite(x):
            raise ProfileError(f"{path}:{lineno}: {name} must be finite, got '{field}'")
        parsed.append(x)
    return parsed[0], parsed[1]


def _parse_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse and validate a ``t_s,heave_m`` file; returns (times [s], heave [m])."""
    lines = _read_text(path).splitlines()
    if not any(line.strip() for line in lines):
        raise ProfileError(f"{path}: empty file (expected header '{CSV_HEADER}')")
    header = lines[0].strip()
    if header.replace(" ", "") != CSV_HEADER:
        shown = header if len(header) <= 60 else header[:57] + "..."
        raise ProfileError(f"{path}:1: header must be '{CSV_HEADER}', got '{shown}'")
    times: list[float] = []
    values: list[float] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        t, h = _row(path, lineno, line)
        if not times and t != 0.0:
            raise ProfileError(f"{path}:{lineno}: the first time must be 0, got {t:g}")
        if times and t <= times[-1]:
            raise ProfileError(
                f"{path}:{lineno}: time must increase strictly, got {t:g} after {times[-1]:g}")
        if not HEAVE_MIN_M <= h <= HEAVE_MAX_M:
            raise ProfileError(f"{path}:{lineno}: heave must be in [{HEAVE_MIN_M:g}, "
                               f"{HEAVE_MAX_M:g}] m (HeavePosition's range), got {h:g}")
        times.append(t)
        values.append(h)
    if not times:
        raise ProfileError(f"{path}: no data rows after the header")
    return np.array(times), np.array(values)


def csv_setpoints(path: str | Path, duration_s: float) -> Setpoints:
    """A user heave record from a CSV file, sampled per 1 ms tick, in chunks.

    Format: first line ``t_s,heave_m``; then one row per point ``<time s>,<heave m>`` (plain
    decimals; blank lines ignored), times strictly increasing from exactly 0, heave within
    [-16, 15.9995] m (``WINCH_HEAVE.HeavePosition``'s range). Tick ``k``'s heave is the linear
    interpolation between the points around ``t = k ms``; after the last point its value is
    held. The file is read once, bounded (``CSV_MAX_BYTES``). No taper is applied: the record
    should start at (or near) 0 m itself.

    Raises ProfileError (one line, ``<file>[:<line>]: ...``) for a missing, unreadable, empty or
    too large file, wrong header, wrong number of fields, non-numeric or non-finite field, a
    first time other than 0, non-increasing time or heave out of range.
    """
    n = n_ticks(duration_s)
    ts, hs = _parse_csv(Path(path))
    return Setpoints(lambda ks: np.interp(ks * TICK_S, ts, hs).astype(np.float64), n)
