"""Reading the service's Prometheus endpoint in tests: the text exposition as {(name, labels): value}."""

from __future__ import annotations

import re
import urllib.request

SAMPLE = re.compile(r'^(avtd_[a-z_]+)(?:\{([^}]*)\})? ([-+0-9.eEnaNIf]+)$')


def scrape(port: int) -> dict[tuple[str, frozenset], float]:
    """name and label set → value, from the text exposition."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        m = SAMPLE.match(line)
        if m:
            labels = frozenset(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
            out[(m.group(1), labels)] = float(m.group(3))
    return out


def key(name: str, **labels: str) -> tuple[str, frozenset]:
    return name, frozenset(labels.items())
