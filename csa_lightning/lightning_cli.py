"""LightningCLI for one training stage: the datamodule's dims and statistics are linked into the model.

Configs are code: a `class_path` imports its module (running the module's top-level code) before
its type is checked, and a value of a `Callable` parameter (e.g. a `LambdaCallback` hook) names a
function that the run will call. So this CLI trusts only the import paths in `TRUSTED_IMPORTS` (this
package, Lightning, torch's optimisers and layers, torchmetrics): jsonargparse refuses any other
import path *before* importing it, and a callable value must be a function of this package.
`CSA_TRUSTED_IMPORTS=pkg1,pkg2` trusts more import paths; `CSA_TRUST_CONFIG=1` trusts the config
entirely (both: environment variables, so that no config can grant itself trust; the policy lives in
csa_lightning/trust.py, shared with the pipeline and the `module:attribute` references).

Every mistake in a config is one line on stderr and exit status 1, never a traceback: a value
the parser refuses, a class whose constructor refuses its arguments (a missing or damaged dataset
or checkpoint), an unreadable `--ckpt_path`, an unwritable output folder (found before training).
`CSA_DEBUG=1` keeps the full traceback of a constructor's error.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
from argparse import ArgumentError
from typing import Any, Iterator, Sequence

from lightning.pytorch.cli import LightningCLI

from csa_lightning.arguments import config_path
from csa_lightning.artefacts import ArtefactError, read_checkpoint
from csa_lightning.atomic import ensure_writable
from csa_lightning.datamodules import TransitionDataModule
from csa_lightning.trust import (  # noqa: F401 - re-exported: the policy's old home
    TRUST_ENV, TRUSTED_CALLABLES, TRUSTED_IMPORTS, TRUSTED_IMPORTS_ENV, check_import_path, trusted, trusted_imports,
    under, untrusted_message,
)

DEBUG_ENV = "CSA_DEBUG"
_under = under  # the name this module used before the policy moved to csa_lightning.trust


@contextlib.contextmanager
def import_policy() -> Iterator[None]:
    """While open, jsonargparse refuses every import path outside `trusted_imports()`, before
    importing it. jsonargparse keeps this policy process-wide: it is put back as it was on exit
    (where this jsonargparse's settings cannot be put back, the policy stays: it fails closed), and
    a jsonargparse that cannot enforce it is an error unless the config is trusted."""
    if trusted():
        yield
        return
    from jsonargparse import set_parsing_settings

    try:
        from jsonargparse._common import parsing_settings  # private: only to put the policy back
        saved = {k: parsing_settings[k] for k in ("import_path_verdicts", "import_paths_enforced")}
    except (ImportError, KeyError):
        parsing_settings, saved = None, None
    try:
        set_parsing_settings(import_path_denylist=["*"], import_path_allowlist=list(trusted_imports()))
    except TypeError:
        raise SystemExit("this jsonargparse cannot restrict the imports a config names (needs jsonargparse >= 4.54): "
                         f"upgrade it, or set {TRUST_ENV}=1 to trust every config") from None
    except ValueError as err:
        raise SystemExit(f"{TRUSTED_IMPORTS_ENV}: {err}") from None
    try:
        yield
    finally:
        if saved is not None:
            parsing_settings.update(saved)


class CSALightningCLI(LightningCLI):
    def __init__(self, **kwargs) -> None:
        kwargs.setdefault("datamodule_class", TransitionDataModule)
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        self._config_file = config_path(kwargs.get("args"))
        with import_policy():  # parsing, instantiation and the run (a --ckpt_path's hyperparameters name classes too)
            super().__init__(**kwargs)

    def init_parser(self, **kwargs: Any):
        kwargs.setdefault("exit_on_error", False)  # parse errors raise: parse_arguments makes them one line
        return super().init_parser(**kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        # known only once the dataset is opened: apply_on="instantiate"
        parser.link_arguments("data.state_dim", "model.init_args.state_dim", apply_on="instantiate")
        parser.link_arguments("data.action_dim", "model.init_args.action_dim", apply_on="instantiate")
        parser.link_arguments("data.normalizer_stats", "model.init_args.normalizer_stats", apply_on="instantiate")

    def parse_arguments(self, parser, args) -> None:
        try:
            super().parse_arguments(parser, args)
        except ArgumentError as err:
            denied = re.search(r"Importing '([\w.]+)' is not allowed", str(err))
            key = re.match(r'\s*Parser key "([^"]+)"', str(err))
            if denied:
                raise SystemExit(f"error: {untrusted_message(denied.group(1), self._where() + (key.group(1) if key else 'config'))}") from None
            raise SystemExit(f"error: {self._where()}{condense(str(err))}") from None
        if not trusted():
            for key, value in callables(self.config):
                name = _callable_name(value)
                if not _under(name, TRUSTED_CALLABLES):
                    raise SystemExit(f"error: {self._where()}{key}: refusing the callable {name!r}: a config may name "
                                     f"functions of {', '.join(TRUSTED_CALLABLES)} only (set {TRUST_ENV}=1 to trust this config)")
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and ckpt_path not in ("last", "best", "hpc", "registry"):
            try:
                read_checkpoint(ckpt_path, "--ckpt_path checkpoint")
            except (ArtefactError, OSError) as err:
                raise SystemExit(f"error: {err}") from None

    def instantiate_classes(self) -> None:
        try:
            super().instantiate_classes()
        except Exception as err:  # noqa: BLE001 - a constructor refusing its config values: one line
            if os.environ.get(DEBUG_ENV) == "1":
                raise
            root = root_cause(err)
            raise SystemExit(f"error: {self._where()}{_message(root)}") from None

    def after_instantiate_classes(self) -> None:
        """The folders this run writes are writable, checked before any training."""
        if self.subcommand not in (None, "fit"):
            return
        folders = [logger.save_dir for logger in self.trainer.loggers if getattr(logger, "save_dir", None)]
        folders.append(self.trainer.default_root_dir)
        for folder in folders:
            try:
                ensure_writable(folder, "output folder")
            except PermissionError as err:
                raise SystemExit(f"error: {self._where()}{err}") from None

    def _where(self) -> str:
        return f"{self._config_file}: " if self._config_file else ""


def run_lightning_cli(args: Sequence[str]) -> CSALightningCLI:
    """Run LightningCLI in-process; returns the CLI object (its .trainer, .model, .datamodule).

    sys.argv is left as it is, although LightningCLI warns when it sees both `args` and a command line:
    DDP relaunches the other ranks from sys.argv (hiding it hung a two-process run)."""
    return CSALightningCLI(args=list(args))


# --- helpers --------------------------------------------------------------------------------------
def callables(node: Any, key: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every function-like value in a parsed config (classes are not: their
    class_path is checked by the import policy and their type by the parser)."""
    import inspect
    from functools import partial

    if isinstance(node, partial) or inspect.isroutine(node):
        yield key, node
        return
    items = vars(node).items() if type(node).__name__ == "Namespace" else node.items() if isinstance(node, dict) else \
        enumerate(node) if isinstance(node, (list, tuple)) else ()
    for k, v in items:
        yield from callables(v, f"{key}.{k}" if key else str(k))


def _callable_name(value: Any) -> str:
    from functools import partial

    while isinstance(value, partial):
        value = value.func
    return f"{getattr(value, '__module__', None) or '?'}.{getattr(value, '__qualname__', type(value).__name__)}"


def root_cause(err: BaseException) -> BaseException:
    """The innermost cause: the constructor's own error that jsonargparse wraps in its own."""
    seen = {id(err)}
    while True:
        nxt = err.__cause__ if err.__cause__ is not None else None if err.__suppress_context__ else err.__context__
        if nxt is None or id(nxt) in seen:
            return err
        seen.add(id(nxt))
        err = nxt


def _message(err: BaseException) -> str:
    if isinstance(err, (pickle.UnpicklingError, EOFError)) or any(s in str(err) for s in ("weights_only", "PytorchStreamReader")):
        # a torch.load of a checkpoint the config names failed; never relay torch's advice to unpickle the file
        return ("a checkpoint named in the config is empty, damaged or not a weights-only torch file (refused unread): "
                "produce it again")
    text = condense(str(err)) or type(err).__name__
    builtin = type(err).__module__ == "builtins" and not isinstance(err, (OSError, ValueError))
    return f"{type(err).__name__}: {text}" if builtin else text


def condense(message: str, limit: int = 400) -> str:
    """A jsonargparse error (key, nested reasons, given value over many lines) as one line."""
    lines = [ln.strip() for ln in message.strip().splitlines() if ln.strip()]
    if not lines:
        return ""
    key = re.match(r'Parser key "([^"]+)":?$', lines[0])
    expected = [re.sub(r"^typing\.", "", m) for ln in lines for m in re.findall(r"Expected a <class '([\w.]+)'>", ln)]
    given = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("Given value:")), None)
    reasons = [ln[2:] for ln in lines if ln.startswith("- ") and not ln.startswith("- Expected a")]
    if key is None:
        text = " ".join(lines)
    else:
        parts = reasons or ([f"expected {' or '.join(dict.fromkeys(expected))}"] if expected else
                            [ln for ln in lines[1:] if not ln.startswith(("Given value", "Subtypes:", "Errors:"))][:2])
        text = f"{key.group(1)}: {'; '.join(parts)}"
        if given is not None and not reasons:
            text += f", got {given[:80]!r}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


__all__ = ["CSALightningCLI", "TRUSTED_IMPORTS", "TRUST_ENV", "TRUSTED_IMPORTS_ENV", "check_import_path",
           "import_policy", "run_lightning_cli", "trusted"]
