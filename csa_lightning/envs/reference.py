"""`module.path:attribute` references: how a config names user code without editing the package.

A pipeline config's ``data.env: my_pkg.envs:make_env`` or ``data.expert: my_pkg.experts:MyExpert``
is a plain string, recorded in datasets and checkpoints like a built-in name; the registries import
it on first use in each process. That is why references (not only `register_*` calls) are the way
to name a task for the CLI: evaluation workers are spawned processes that never run the user's
script, but they can import its module.
"""

from __future__ import annotations

import importlib
from typing import Any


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
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"{what} reference {reference!r}: cannot import {module_name!r} ({err}); run from the folder that "
            "holds the package (`python -m csa_lightning` puts the current folder on sys.path), add it to "
            "PYTHONPATH, or pip install it"
        ) from err
    value: Any = module
    for part in attribute.split("."):
        try:
            value = getattr(value, part)
        except AttributeError:
            raise AttributeError(f"{what} reference {reference!r}: module {module_name!r} has no attribute {attribute!r}") from None
    return value


__all__ = ["is_reference", "resolve"]
