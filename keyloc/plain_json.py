"""numpy values -> the plain types the json module writes: one walker for the JSON files keyloc writes
(keyloc.control.randomize.json_ready: frame parameters and configs; keyloc.score.evaluate.clean_json: metrics)."""

from __future__ import annotations

import math

import numpy as np


def json_ready(x, finite: bool = False):
    """Plain JSON types: numpy scalars/arrays to Python floats/ints/lists, tuples to lists, dict keys to str.
    finite: NaN and inf to None (null; JSON has neither), else they stay floats."""
    if isinstance(x, dict):
        return {str(k): json_ready(v, finite) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_ready(v, finite) for v in x]
    if isinstance(x, np.ndarray):
        return json_ready(x.tolist(), finite)
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if not finite or math.isfinite(float(x)) else None
    return x
