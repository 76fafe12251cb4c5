"""``--env-config KEY=VALUE[,KEY=VALUE]``: environment settings for the stock environments."""

from __future__ import annotations

import json


def parse_env_config(text: str | None) -> dict:
    """Parse ``KEY=VALUE`` pairs, each value as JSON (``lanes_count=4,vehicles_density=2``).

    Commas inside brackets or quotes belong to the value (``observation={"type": "TTC"}``).

    Raises
    ------
    ValueError
        Naming the pair without ``=``, the empty or repeated key, or the value that is not JSON.
    """
    if text is None or not text.strip():
        return {}
    items, depth, quoted, start = [], 0, False, 0
    for k, char in enumerate(text):
        if char == '"':
            quoted = not quoted
        elif not quoted and char in "[{":
            depth += 1
        elif not quoted and char in "]}":
            depth -= 1
        elif char == "," and depth == 0 and not quoted:
            items.append(text[start:k])
            start = k + 1
    items.append(text[start:])
    config: dict = {}
    for item in (part.strip() for part in items):
        if not item:
            continue
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--env-config: {item!r} is not KEY=VALUE")
        if key in config:
            raise ValueError(f"--env-config: key {key!r} given twice")
        try:
            config[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"--env-config: value {value!r} of {key!r} is not JSON ({exc.msg}); write "
                'strings in double quotes, e.g. other_vehicles_type="highway_env.vehicle.'
                'behavior.IDMVehicle"'
            ) from exc
    return config
