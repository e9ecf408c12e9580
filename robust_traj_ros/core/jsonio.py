"""Plain-JSON conversion shared by every ``--json`` output and the campaign files."""

from __future__ import annotations

import json
import math

import numpy as np


def json_safe(o):
    """Plain JSON values: NaN/inf -> null, numpy scalars (bool too) -> Python values,
    numpy arrays -> lists, keys -> str."""
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        o = o.item()
    if isinstance(o, np.ndarray):
        o = o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    return o


def print_json(obj) -> None:
    print(json.dumps(json_safe(obj), indent=2))
