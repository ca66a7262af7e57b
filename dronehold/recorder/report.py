"""One way to print a flat result mapping: JSON for scripts, aligned lines for people."""

from __future__ import annotations

import json


def print_mapping(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=2))
        return
    width = max((len(k) for k in result), default=0)
    for k, v in result.items():
        print(f"{k:>{width}}: {v}")
