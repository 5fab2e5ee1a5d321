"""One way to configure every entry point: a typed dataclass, YAML files, and ``key=value`` overrides.

A script declares a dataclass whose defaults are the paper's values, then calls :func:`parse_config`::

    python train_repr.py --config configs/repr/four_obstacles.yaml model.kind=ivi steps=2000 device=cuda

Later ``--config`` files override earlier ones, dotted overrides win over all files. OmegaConf validates
types and rejects unknown keys, so a typo is an error that names the key, never a silently ignored value.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"


def git_commit() -> str | None:
    """The checked-out commit of this repository (provenance of results), or None outside a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                             check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


class ConfigError(ValueError):
    """A config file or override that does not fit the schema."""


def _describe(e: OmegaConfBaseException) -> str:
    key = getattr(e, "full_key", None)
    msg = str(e).splitlines()[0]
    return f"config key {key!r}: {msg}" if key else msg


def split_argv(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate ``--config PATH`` (repeatable) from ``key=value`` overrides."""
    files: list[str] = []
    overrides: list[str] = []
    it = iter(argv)
    for arg in it:
        if arg in ("--config", "-c"):
            try:
                files.append(next(it))
            except StopIteration:
                raise ConfigError("--config needs a path") from None
        elif arg.startswith("--config="):
            files.append(arg.split("=", 1)[1])
        elif "=" in arg and not arg.startswith("-"):
            overrides.append(arg)
        else:
            raise ConfigError(f"unrecognised argument {arg!r}: use --config FILE or key=value")
    return files, overrides


def load_config(schema: type[T], files: Sequence[str | Path] = (), overrides: Sequence[str] = (),
                values: Mapping[str, Any] | None = None) -> T:
    """Merge ``schema`` defaults, YAML ``files``, dotted ``overrides`` and then ``values`` (a nested dict of
    already-typed values, e.g. an entry point's explicit flags) into a validated dataclass."""
    import yaml

    cfg = OmegaConf.structured(schema)
    try:
        for f in files:
            cfg = OmegaConf.merge(cfg, _load_yaml(Path(f)))
        if overrides:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        if values:
            cfg = OmegaConf.merge(cfg, OmegaConf.create(dict(values)))
        obj = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as e:
        raise ConfigError(_describe(e)) from e
    except yaml.YAMLError as e:  # an override value that is not valid YAML
        raise ConfigError(f"override is not valid YAML: {' '.join(str(e).split())}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as e:  # a value out of its range: a config error, named by the schema's check
            raise ConfigError(str(e)) from e
    return obj  # type: ignore[return-value]


def _load_yaml(path: Path) -> Any:
    """One config file as an OmegaConf node; a missing, unreadable or malformed file is a ConfigError."""
    import yaml

    if not path.exists():
        raise ConfigError(f"config file not found: {path} (check the --config path)")
    if path.is_dir():
        raise ConfigError(f"config path {path} is a directory, not a YAML file (give a .yaml file)")
    try:
        node = OmegaConf.load(path)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"config file {path} is not valid YAML ({problem} at{where})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path} cannot be read: {e}") from None
    if not isinstance(node, DictConfig):
        raise ConfigError(f"config file {path} must hold a mapping of keys (key: value), not a list or value")
    return node


def parse_config(schema: type[T], argv: Sequence[str] | None = None) -> T:
    """Command-line form of :func:`load_config` (``argv`` defaults to ``sys.argv[1:]``)."""
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if "-h" in argv or "--help" in argv:
        print(config_help(schema, sys.modules["__main__"].__doc__))
        raise SystemExit(0)
    files, overrides = split_argv(argv)
    return load_config(schema, files, overrides)


def split_flags(parser: argparse.ArgumentParser, argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate an argparse command line into its flags (with their values) and ``key=value`` overrides.

    A token is a flag's value when it follows a flag that takes one (or a run of them after an ``nargs="+"``
    flag such as ``--checkpoints a=x b=y``), so a flag's ``name=PATH`` value is never taken for an override;
    any other token holding ``=`` is an override."""
    counts: dict[str, Any] = {opt: a.nargs for a in parser._actions for opt in a.option_strings}
    flags: list[str] = []
    overrides: list[str] = []
    pending, greedy = 0, False
    for token in argv:
        if token.startswith("-") and not _is_number(token):
            name, has_value, _ = token.partition("=")
            matches = [opt for opt in counts if opt.startswith(name)]  # argparse accepts unique prefixes
            nargs = counts.get(name, counts[matches[0]] if len(matches) == 1 else 0)
            pending = 1 if nargs is None and not has_value else (nargs if isinstance(nargs, int) else 0)
            greedy = nargs in ("+", "*") and not has_value
            flags.append(token)
        elif pending or greedy:
            flags.append(token)
            pending = max(pending - 1, 0)
        elif "=" in token:
            overrides.append(token)
        else:
            flags.append(token)  # argparse reports it
    return flags, overrides


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def parse_flags(schema: type[T], parser: argparse.ArgumentParser, argv: Sequence[str],
                flag_values: Callable[[argparse.Namespace], Mapping[str, Any]]) -> T:
    """An entry point whose argparse flags are a thin layer over a config dataclass.

    ``parser`` must be built with ``argument_default=argparse.SUPPRESS`` (only the flags given appear) and
    have a repeatable ``--config FILE`` flag; ``flag_values`` maps the given flags to config keys (a nested
    dict). Precedence: the schema's defaults < ``--config`` files (in order) < ``key=value`` overrides <
    explicit flags."""
    flags, overrides = split_flags(parser, argv)
    namespace = parser.parse_args(flags)
    files = getattr(namespace, "config", [])
    if hasattr(namespace, "config"):
        del namespace.config
    return load_config(schema, files, overrides, flag_values(namespace))


class UsageExit(SystemExit):
    """A bad command line, already printed as one line: exit status 2; ``str()`` is the message."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def flag_parser(schema: type, doc: str | None, prog: str | None = None) -> argparse.ArgumentParser:
    """The parser of a script whose flags are a thin layer over ``schema`` (see :func:`parse_flags`): only
    the flags given are set, ``--config FILE`` is repeatable, ``--help`` lists every key and its default."""
    epilog = config_help(schema) + "\n\nexplicit flags win over --config files and key=value"
    p = argparse.ArgumentParser(prog=prog, description=doc, epilog=epilog, argument_default=argparse.SUPPRESS,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", action="append", metavar="FILE", help=f"a YAML file of {schema.__name__} keys")
    return p


def list_flags(*names: str) -> Callable[[argparse.Namespace], dict[str, Any]]:
    """A ``flag_values`` for :func:`parse_flags`: the given flags as keys, those in ``names`` split at commas
    (``--maps a,b`` -> ``maps: [a, b]``)."""
    def values(flags: argparse.Namespace) -> dict[str, Any]:
        given = dict(vars(flags))
        for name in names:
            if name in given:
                given[name] = [x.strip() for x in given[name].split(",") if x.strip()]
        return given

    return values


def parse_command_line(schema: type[T], parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                       flag_values: Callable[[argparse.Namespace], Mapping[str, Any]], prog: str) -> T:
    """:func:`parse_flags` of ``argv`` (default ``sys.argv[1:]``) for a script: a bad key or value is printed
    as one line ``<prog>: error: ...`` and raised as :class:`UsageExit` (exit status 2)."""
    import sys

    try:
        return parse_flags(schema, parser, list(sys.argv[1:] if argv is None else argv), flag_values)
    except ConfigError as e:
        message = f"{prog}: error: {e}"
        print(message, file=sys.stderr)
        raise UsageExit(message) from None


def config_help(schema: type, doc: str | None = None) -> str:
    """``--help`` text: the script's docstring, the calling convention and every key with its default."""
    usage = "usage: --config FILE [--config FILE ...] key=value [key.sub=value ...]"
    defaults = OmegaConf.to_yaml(OmegaConf.structured(schema)).rstrip()
    parts = ((doc or "").strip(), usage, "keys and defaults:\n" + defaults)
    return "\n\n".join(part for part in parts if part)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain, JSON-serialisable dict of a config dataclass (stored in checkpoints and metadata)."""
    if dataclasses.is_dataclass(cfg):
        return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)  # type: ignore[return-value]
    return dict(cfg)


def from_dict(schema: type[T], data: dict[str, Any]) -> T:
    """Rebuild a config dataclass from :func:`to_dict` output, rejecting unknown keys."""
    try:
        obj = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.create(data)))
    except OmegaConfBaseException as e:
        raise ConfigError(_describe(e)) from e
    return obj  # type: ignore[return-value]


# ----------------------------------------------------------------------------- resource limits


def available_memory(device: str = "cpu") -> int | None:
    """Bytes a run may still allocate on ``device`` (CPU: MemAvailable; CUDA: free memory), or None."""
    if str(device).startswith("cuda"):
        try:
            import torch

            free, _total = torch.cuda.mem_get_info(torch.device(device))
            return int(free)
        except (ImportError, RuntimeError, AssertionError, ValueError):
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**27 else f"{n / 2**20:.0f} MiB"


def check_memory(need_bytes: float, device: str, what: str, key: str) -> None:
    """Refuse a run whose estimated peak memory ``need_bytes`` exceeds what ``device`` has free.

    ``what`` names the estimate (e.g. ``"the B×B logits"``), ``key`` the config key that sets it."""
    free = available_memory(device)
    if free is not None and need_bytes > free:
        raise ConfigError(f"{key}: {what} need about {_gib(need_bytes)} but {device} has {_gib(free)} "
                          f"available (lower {key})")
