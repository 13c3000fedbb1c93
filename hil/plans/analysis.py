"""Signal measures that plans compute from sim-time traces."""
from __future__ import annotations

import math
from typing import Sequence


def settle_time_s(t: Sequence[float], x: Sequence[float], band: float, t0: float | None = None) -> float:
    """Time from t0 (default: first sample) until |x| enters the band and stays there to the end.

    Returns math.inf if the last sample is outside the band: it never settled.
    """
    if not t:
        return math.inf
    start = t[0] if t0 is None else t0
    last_out = None
    for ti, xi in zip(t, x):
        if abs(xi) >= band:
            last_out = ti
    if last_out is None:
        return 0.0
    if last_out >= t[-1]:
        return math.inf
    # it entered the band for good at the sample after the last one outside
    idx = list(t).index(last_out)
    return t[idx + 1] - start


def rms(x: Sequence[float]) -> float:
    if not x:
        return math.nan
    return math.sqrt(sum(v * v for v in x) / len(x))


def hf_rms(t: Sequence[float], x: Sequence[float], above_hz: float) -> float:
    """RMS of x's part above about above_hz: x minus its centred moving average over 1/above_hz
    seconds (a boxcar: -3 dB near 0.44 above_hz, so most of what passes is above it). The ends,
    half a window each, are left out."""
    if len(t) < 3:
        return math.nan
    dt = (t[-1] - t[0]) / (len(t) - 1)
    half = max(1, round(0.5 / above_hz / dt))
    if len(x) <= 2 * half:
        return math.nan
    sums = [0.0]
    for v in x:
        sums.append(sums[-1] + v)
    n = 2 * half + 1
    resid = [x[i] - (sums[i + half + 1] - sums[i - half]) / n for i in range(half, len(x) - half)]
    return rms(resid)


def overshoot(x: Sequence[float], initial: float) -> float:
    """Peak excursion past zero on the side opposite to the initial value (0 if it never crosses)."""
    sign = -1.0 if initial > 0 else 1.0
    crossed = False
    peak = 0.0
    for v in x:
        if not crossed and v * sign >= 0:
            crossed = True
        if crossed:
            peak = max(peak, v * sign)
    return peak


def window(t: Sequence[float], x: Sequence[float], t_from: float) -> list[float]:
    return [xi for ti, xi in zip(t, x) if ti >= t_from]


def step_response(t: Sequence[float], x: Sequence[float], start: float, target: float,
                  final_window_s: float = 1.0) -> dict[str, float]:
    """Rise time (10-90 %), overshoot past the final value, and final error of one step."""
    direction = 1.0 if target >= start else -1.0
    t_end = t[-1]
    final_vals = [xi for ti, xi in zip(t, x) if ti >= t_end - final_window_s]
    final = sum(final_vals) / len(final_vals)

    def crossing(fraction: float) -> float:
        level = start + fraction * (target - start)
        for ti, xi in zip(t, x):
            if (xi - level) * direction >= 0:
                return ti
        return math.nan

    return {"rise_s": crossing(0.9) - crossing(0.1),
            "overshoot": max(0.0, max((xi - final) * direction for xi in x)),
            "final_error": final - target}
