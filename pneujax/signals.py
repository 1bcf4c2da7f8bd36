"""Open-loop test signals u1..u6 of thesis App. A, (A.1)–(A.6).

The thesis writes them as 0–10 V commands, ``5 sin(2π f t) + 5`` and ``5 square(2π f t) + 5``;
here they are returned about the 5 V offset (Remark 1), i.e. in ±5 V, as the plant takes them.
``square`` follows MATLAB's convention: +1 on the first half of each period, −1 on the second.
"""

from __future__ import annotations

import numpy as np

APPENDIX_A_SIGNALS = {
    "u1": ("sine", 1.0),
    "u2": ("sine", 0.5),
    "u3": ("sine", 0.1),
    "u4": ("square", 1.0),
    "u5": ("square", 0.5),
    "u6": ("square", 0.1),
}
"""Name → (shape, frequency in Hz), (A.1)–(A.6)."""


def appendix_a_signal(name: str, t) -> np.ndarray:
    """Command of App. A signal ``name`` ("u1".."u6") at times ``t`` (s), V about the offset."""
    if name not in APPENDIX_A_SIGNALS:
        raise ValueError(f"unknown App. A signal {name!r}; valid: {list(APPENDIX_A_SIGNALS)}")
    shape, freq = APPENDIX_A_SIGNALS[name]
    t = np.asarray(t, dtype=float)
    if shape == "sine":
        return 5.0 * np.sin(2 * np.pi * freq * t)
    phase = np.mod(freq * t, 1.0)
    return np.where(phase < 0.5, 5.0, -5.0)
