"""One exit path for user errors in every entry point: ``error: <what> (<how to fix>)``, exit code 2.

    if __name__ == "__main__":
        sys.exit(run_cli(main))            # main(argv) reads the command line; its return value is the code

A user error (a bad config, a missing or corrupt input, an output that may not be replaced, a second
writer) prints one line to stderr and exits 2, without a traceback; ``--debug`` on the command line or
``MOMO_DEBUG=1`` in the environment re-raises it with its traceback. Anything else is a bug and keeps its
traceback. The module imports nothing heavy, so a script may use it before importing torch.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence

from momo_rl.config import ConfigError
from momo_rl.io import ExistsError, LockError

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A mistake in what the user asked for: ``what`` went wrong and ``fix`` says how to do it right."""

    def __init__(self, what: str, fix: str = "") -> None:
        super().__init__(f"{what} ({fix})" if fix else what)


# (module, class name, default hint): error types of heavy modules, matched only once they are imported.
_LAZY_TYPES = (
    ("momo_rl.data.dataset", "DatasetError",
     "regenerate it: python datasets/generate.py --config configs/datasets/<map>.yaml out=<dir>"),
    ("momo_rl.checkpoint", "CheckpointError", "give a checkpoint file or a run directory that holds one"),
    ("momo_rl.evaluation.cli", "EvaluationError", "see evaluate --help"),
)
_HINTS: tuple[tuple[type[BaseException], str], ...] = (
    (ConfigError, "--help lists every key with its type and default"),
    (LockError, "wait for the other run to finish"),
    (ExistsError, "choose another output path"),
    (UserError, "see --help"),
    (FileNotFoundError, "check the path"),
)


def user_error_hint(error: BaseException, extra: Sequence[type[BaseException]] = ()) -> str | None:
    """The default how-to-fix hint when ``error`` is a user error, else None (a bug)."""
    for module_name, class_name, hint in _LAZY_TYPES:
        cls = getattr(sys.modules.get(module_name), class_name, None)
        if isinstance(cls, type) and isinstance(error, cls):
            return hint
    for cls, hint in _HINTS:
        if isinstance(error, cls):
            return hint
    if isinstance(error, tuple(extra)):
        return "see --help"
    return None


def one_line(error: BaseException, hint: str) -> str:
    """``error: <what> (<how to fix>)`` on one line; a message that already ends in a hint keeps it."""
    what = " ".join(str(error).split()) or type(error).__name__
    if isinstance(error, FileNotFoundError) and error.filename and str(error.filename) not in what:
        what = f"{what}: {error.filename}"
    return f"error: {what}" if what.endswith(")") else f"error: {what} ({hint})"


def debug_requested(argv: list[str]) -> bool:
    """True when ``--debug`` is in ``argv`` (removed from it) or ``MOMO_DEBUG`` is set to 1."""
    flag = "--debug" in argv
    while "--debug" in argv:
        argv.remove("--debug")
    return flag or os.environ.get("MOMO_DEBUG", "") not in ("", "0")


def run_cli(main: Callable[[list[str]], int | object | None], argv: Sequence[str] | None = None,
            user_errors: Sequence[type[BaseException]] = ()) -> int:
    """Call ``main(argv)`` and turn a user error into one line on stderr and exit code 2.

    ``user_errors`` adds exception types this entry point counts as user errors (e.g. ``ValueError`` for
    a script whose every ``ValueError`` is input validation). Returns ``main``'s int result, else 0.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(args)
    try:
        result = main(args)
    except KeyboardInterrupt:
        print("error: interrupted (rerun it; a training run continues with resume=true)", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 (classified below; bugs are re-raised)
        hint = user_error_hint(e, user_errors)
        if hint is None or debug:
            raise
        print(one_line(e, hint), file=sys.stderr)
        return EXIT_USER_ERROR
    return result if isinstance(result, int) else 0
