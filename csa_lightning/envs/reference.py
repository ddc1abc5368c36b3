"""`module.path:attribute` references: how a config names user code without editing the package.

A pipeline config's ``data.env: my_pkg.envs:make_env`` or ``data.expert: my_pkg.experts:MyExpert``
is a plain string, recorded in datasets and checkpoints like a built-in name; the registries import
it on first use in each process. That is why references (not only `register_*` calls) are the way
to name a task for the CLI: evaluation workers are spawned processes that never run the user's
script, but they can import its module.

A reference is imported only when its module is trusted (csa_lightning/trust.py, the policy of the
stage CLI): a config, a dataset's metadata.json or a checkpoint names it, and importing a module runs
its code. Opt your own package in with `CSA_TRUSTED_IMPORTS=my_pkg` (e.g. `examples` for
examples/point_reach), or trust everything with `CSA_TRUST_CONFIG=1`.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

from csa_lightning.trust import check_module


def is_reference(name: str) -> bool:
    """A registry name with a ':' is a `module.path:attribute` reference."""
    return isinstance(name, str) and ":" in name


def resolve(reference: str, what: str) -> Any:
    """The attribute `reference` names (``"pkg.module:attr"``, ``attr`` may be dotted), imported now.

    `what` ("env", "expert") only words the errors, which say what to fix.
    """
    module_name, sep, attribute = reference.partition(":")
    if not sep or not module_name or not attribute or ":" in attribute:
        raise ValueError(
            f"{what} reference {reference!r} must look like 'package.module:attribute' (exactly one ':')"
        )
    if not _locatable(module_name.split(".")[0]):  # located, not imported: no code of it runs
        raise _not_found(reference, what, module_name, f"No module named {module_name.split('.')[0]!r}")
    check_module(module_name, f"{what} reference {reference!r}")  # UntrustedImportError before any import
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise _not_found(reference, what, module_name, str(err)) from err
    value: Any = module
    for part in attribute.split("."):
        try:
            value = getattr(value, part)
        except AttributeError:
            raise AttributeError(f"{what} reference {reference!r}: module {module_name!r} has no attribute {attribute!r}") from None
    return value


def _locatable(top_level: str) -> bool:
    """Whether a top-level module can be found (importlib.util.find_spec of a top-level name only
    searches sys.path: it runs nothing)."""
    import importlib.util

    if top_level in sys.modules:
        return True
    try:
        return importlib.util.find_spec(top_level) is not None
    except (ImportError, ValueError):
        return False


def _not_found(reference: str, what: str, module_name: str, why: str) -> ModuleNotFoundError:
    return ModuleNotFoundError(
        f"{what} reference {reference!r}: cannot import {module_name!r} ({why}); run from the folder that "
        "holds the package (`python -m csa_lightning` puts the current folder on sys.path), add it to "
        "PYTHONPATH, or pip install it"
    )


__all__ = ["is_reference", "resolve"]
