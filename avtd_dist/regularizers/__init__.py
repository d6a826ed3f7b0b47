"""Critic regularizers as plug-ins: the API (`Regularizer`, `register`), the built-ins, and loading a
user's module (`load_plugins`).

Built-in tokens: the paper's ``none``, ``ln``, ``wd``, ``do``, ``droq``, ``sn``, ``fn``, ``reset``
(`paper`), the residual critic ``res`` (`residual`) and shrink-and-perturb ``snp`` (`shrink_perturb`).
A plug-in is any module that registers more: ``avtd-dist train --plugins my_module --agents ln mytoken``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Iterable
from pathlib import Path

from avtd_dist.regularizers.base import (
    AgentControl,
    Regularizer,
    Site,
    SpecError,
    WeightSite,
    grammar_help,
    parse_token,
    register,
    registry,
)

__all__ = ["AgentControl", "Regularizer", "Site", "SpecError", "WeightSite", "grammar_help", "load_plugins",
           "parse_token", "register", "registry"]

# The built-ins register on import (they import torch only inside their hooks, so this stays light).
from avtd_dist.regularizers import paper, residual, shrink_perturb  # noqa: E402, F401


def load_plugins(plugins: Iterable[str]) -> None:
    """Imports each plug-in once: a module name (``my_pkg.regs``) or the path of a ``.py`` file.

    Raises:
        SpecError: the module cannot be found or fails to import (the message names it).
    """
    for plugin in plugins:
        path = Path(plugin)
        try:
            if plugin.endswith(".py"):
                if not path.is_file():
                    raise SpecError(f"plug-in file {plugin!r} does not exist")
                resolved = path.resolve()
                # One module name per file, so re-loading the same file is a no-op.
                name = f"avtd_plugin_{resolved.stem}_{hashlib.sha1(str(resolved).encode()).hexdigest()[:8]}"
                if name in sys.modules:
                    continue
                spec = importlib.util.spec_from_file_location(name, resolved)
                assert spec is not None and spec.loader is not None
                module = importlib.util.module_from_spec(spec)
                sys.modules[name] = module
                try:
                    spec.loader.exec_module(module)
                except BaseException:
                    del sys.modules[name]
                    raise
            else:
                importlib.import_module(plugin)
        except SpecError:
            raise
        except ModuleNotFoundError as e:
            raise SpecError(f"plug-in {plugin!r} cannot be imported: {e}") from None
        except Exception as e:
            raise SpecError(f"plug-in {plugin!r} failed to import: {type(e).__name__}: {e}") from None
