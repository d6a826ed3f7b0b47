"""avtd-dist: AVTD (automatic model selection by validation TD error) as a library and an actor-learner service.

    from avtd_dist import AVTD
    model = AVTD("demo", steps=2_000)
    result = model.learn()
"""

from __future__ import annotations

from typing import Any

from avtd_dist.version import __version__

__all__ = ["AVTD", "Result", "configure", "__version__"]


def __getattr__(name: str) -> Any:
    # The API on first use: `import avtd_dist` alone stays light (no torch), as the CLI's error paths need.
    if name in ("AVTD", "Result", "configure"):
        from avtd_dist import api

        return getattr(api, name)
    raise AttributeError(f"module 'avtd_dist' has no attribute {name!r}")
