"""The trust policy for code a config or a file names (stdlib only: imported by the stage CLI, the
pipeline and the `module:attribute` references of csa_lightning.envs.reference alike).

Naming a class or a module is running code: importing it runs the module's top-level code. So only
the import paths in `TRUSTED_IMPORTS` (this package, Lightning, torch's optimisers and layers,
torchmetrics) are imported on a config's, a dataset's or a checkpoint's say-so.
`CSA_TRUSTED_IMPORTS=pkg1,pkg2` trusts more import paths (e.g. `examples`, or your own package);
`CSA_TRUST_CONFIG=1` trusts every config entirely. Both are environment variables, so that no
config can grant itself trust.
"""

from __future__ import annotations

import os
from typing import Sequence

TRUST_ENV = "CSA_TRUST_CONFIG"  # "1": trust every import path and callable a config names
TRUSTED_IMPORTS_ENV = "CSA_TRUSTED_IMPORTS"  # comma-separated import paths trusted besides TRUSTED_IMPORTS
TRUSTED_IMPORTS = (
    "csa_lightning",
    "lightning.pytorch",
    "lightning.fabric",
    "pytorch_lightning",
    "lightning_fabric",
    "torch.optim",
    "torch.nn",
    "torchmetrics",
)
TRUSTED_CALLABLES = ("csa_lightning",)  # modules whose functions a config may name as a Callable value


class UntrustedImportError(ImportError):
    """A module a config, a dataset or a checkpoint names, refused before it is imported."""


def trusted() -> bool:
    return os.environ.get(TRUST_ENV, "") == "1"


def trusted_imports() -> tuple[str, ...]:
    extra = [p.strip() for p in os.environ.get(TRUSTED_IMPORTS_ENV, "").split(",") if p.strip()]
    return (*TRUSTED_IMPORTS, *extra)


def under(path: str, prefixes: Sequence[str]) -> bool:
    return any(path == p or path.startswith(p + ".") for p in prefixes)


def may_import(path: str) -> bool:
    return trusted() or under(path, trusted_imports())


def untrusted_message(path: str, where: str) -> str:
    return (f"{where.rstrip(': ')}: refusing to import {path!r}: a config may name classes and functions of "
            f"{', '.join(trusted_imports())} only (set {TRUSTED_IMPORTS_ENV}=<package> to trust a package, "
            f"or {TRUST_ENV}=1 to trust this config entirely)")


def check_import_path(path: str, where: str = "config") -> None:
    """SystemExit unless `path` (a class_path or callable a config names) may be imported: for code
    that imports a config's class_path itself (e.g. the pipeline reading a model's init arguments)."""
    if not may_import(path):
        raise SystemExit(untrusted_message(path, where))


def check_module(module: str, where: str) -> None:
    """UntrustedImportError (an ImportError) unless `module` may be imported: for library code that
    imports what a config, a dataset's metadata or a checkpoint names."""
    if not may_import(module):
        raise UntrustedImportError(untrusted_message(module, where))


__all__ = ["TRUST_ENV", "TRUSTED_IMPORTS_ENV", "TRUSTED_IMPORTS", "TRUSTED_CALLABLES", "UntrustedImportError",
           "trusted", "trusted_imports", "under", "may_import", "untrusted_message", "check_import_path", "check_module"]
