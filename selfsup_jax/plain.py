"""Plain Python values for JSON files: reports, configs, and what differs between two configs.

One home for these conversions, so that every report and marker file writes numbers, arrays and
configs the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_ready(value: Any) -> Any:
    """A report tree (dicts, lists, tuples, NumPy arrays and scalars) as JSON-ready plain values.

    Arrays become lists and NumPy scalars Python scalars (as they are: a NaN stays NaN); a non-finite
    Python float becomes None (JSON has no NaN; the summaries use None for "undefined"). Keys beginning with '_' hold working values of the caller (e.g. arrays kept for a plot) and are
    left out.
    """
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items() if not str(k).startswith("_")}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def plain_config(config: Any) -> Any:
    """A ConfigDict / mapping / sequence tree as plain dicts, lists and scalars (JSON-able).

    Tuples and arrays become lists, NumPy scalars Python scalars; any other non-JSON leaf is written as its str.
    """
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    if isinstance(config, Mapping):
        return {str(k): plain_config(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [plain_config(v) for v in config]
    if isinstance(config, np.ndarray):
        return config.tolist()
    if isinstance(config, np.generic):
        return config.item()
    if config is None or isinstance(config, (bool, int, float, str)):
        return config
    return str(config)


def config_differences(saved: Any, requested: Any, prefix: str = "") -> list[str]:
    """'field: saved (saved) vs requested (requested)' for every leaf that differs between two nested
    configs (ConfigDicts or mappings; a tuple equals the list with the same items)."""
    as_dict = lambda c: c.to_dict() if hasattr(c, "to_dict") else dict(c)
    saved, requested = as_dict(saved), as_dict(requested)
    out = []
    for key in sorted(set(saved) | set(requested)):
        a, b = saved.get(key, "<missing>"), requested.get(key, "<missing>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{name}.")
        elif (list(a) if isinstance(a, (list, tuple)) else a) != (list(b) if isinstance(b, (list, tuple)) else b):
            out.append(f"{name}: {a!r} (saved) vs {b!r} (requested)")
    return out


def dataclass_from_config(cls: type, config: Any, what: str) -> Any:
    """`cls(**config)` for a frozen settings dataclass, from a mapping / ConfigDict with any subset of its
    field names (the others keep their defaults); an unknown name is an error naming `what`."""
    values = dict(config)
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {unknown}")
    return cls(**values)
