"""Checkpoints that can be trusted: atomic, checksummed, self-describing, with RNG states for exact resume.

A checkpoint file is ``MAGIC | sha256(payload) | payload`` where the payload is a ``torch.save`` of a plain
dict (loaded back with ``weights_only=True``)::

    format, kind, step, config (the full resolved config as a dict), state {name: state_dict},
    rng (python / numpy / torch / cuda states and any extra torch.Generator), dataset_hash, scaler, extra

Generic on purpose: ``train_repr.py`` stores a representation, the SAC tracker its actor/critics; both use
:func:`save_checkpoint`, :func:`load_checkpoint`, :func:`latest_checkpoint`, :func:`check_compatible` and
the RNG helpers. :func:`load_representation` rebuilds a trained representation from the stored model
config alone, without any training code.
"""

from __future__ import annotations

import hashlib
import io
import random
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from momo_rl.io import atomic_write_bytes

MAGIC = b"MOMO-RL-CKPT-v1\n"
FORMAT = 1
_DIGEST = 32
_NAME = re.compile(r"^step_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, or does not fit the run that loads it."""


@dataclass
class Checkpoint:
    kind: str
    step: int
    config: dict[str, Any]
    state: dict[str, Any]
    rng: dict[str, Any] | None = None
    dataset_hash: str | None = None
    scaler: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


# -- RNG state --------------------------------------------------------------------------------------------

def capture_rng_state(generators: Mapping[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Python, NumPy, torch CPU (and CUDA when initialised) RNG states, plus named extra generators."""
    np_state = np.random.get_state()  # noqa: NPY002 (the legacy global state is what code seeds)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any],
                      generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Inverse of :func:`capture_rng_state`; a named generator missing from ``state`` is an error.

    RNG states are CPU byte tensors whatever ``map_location`` the checkpoint was loaded with."""
    random.setstate(_as_tuple(state["python"]))
    n = state["numpy"]
    keys = n["keys"].cpu().numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached"]))  # noqa: NPY002
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    for name, gen in (generators or {}).items():
        if name not in state.get("generators", {}):
            raise CheckpointError(f"checkpoint has no state for the random generator {name!r}")
        gen.set_state(state["generators"][name].cpu())


def _as_tuple(x: Any) -> Any:
    return tuple(_as_tuple(v) for v in x) if isinstance(x, list | tuple) else x


# -- save / load ------------------------------------------------------------------------------------------

def _state_of(obj: Any) -> Any:
    return obj.state_dict() if hasattr(obj, "state_dict") else obj


def save_checkpoint(path: str | Path, *, kind: str, step: int, config: Mapping[str, Any],
                    state: Mapping[str, Any], rng: Mapping[str, Any] | None = None,
                    dataset_hash: str | None = None, scaler: Mapping[str, Any] | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically. ``state`` maps names to modules/optimizers (their ``state_dict()`` is
    stored) or to plain state dicts; ``rng`` is usually :func:`capture_rng_state` ()."""
    payload = {
        "format": FORMAT, "kind": kind, "step": int(step), "config": dict(config),
        "state": {k: _state_of(v) for k, v in state.items()}, "rng": None if rng is None else dict(rng),
        "dataset_hash": dataset_hash, "scaler": None if scaler is None else dict(scaler),
        "extra": dict(extra or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    return atomic_write_bytes(path, MAGIC + hashlib.sha256(body).digest() + body)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read and verify a checkpoint file (or the latest one in a run directory)."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"no checkpoint (step_*.pt) in {path} or {path / 'checkpoints'}")
        path = found
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise CheckpointError(f"{path} is not a momo-rl checkpoint (bad header)")
    digest, body = data[len(MAGIC): len(MAGIC) + _DIGEST], data[len(MAGIC) + _DIGEST:]
    if len(digest) != _DIGEST or hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is corrupt or truncated (checksum mismatch, {len(data)} bytes)")
    try:
        p = torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
    except Exception as e:  # a checksummed payload that still fails to unpickle
        raise CheckpointError(f"{path} could not be read: {e}") from e
    if p.get("format") != FORMAT:
        raise CheckpointError(f"{path} has checkpoint format {p.get('format')!r}, this code reads {FORMAT}")
    return Checkpoint(kind=p["kind"], step=p["step"], config=p["config"], state=p["state"], rng=p["rng"],
                      dataset_hash=p["dataset_hash"], scaler=p["scaler"], extra=p["extra"], path=path)


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:09d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of every ``step_*.pt`` under ``run_dir/checkpoints`` (or ``run_dir`` itself), by step."""
    run_dir = Path(run_dir)
    found = []
    for d in (run_dir / "checkpoints", run_dir):
        if d.is_dir():
            found += [(int(m.group(1)), f) for f in d.iterdir() if (m := _NAME.match(f.name))]
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def prune_checkpoints(run_dir: str | Path, keep: int) -> None:
    """Delete all but the ``keep`` most recent checkpoints (keep ≤ 0 keeps everything)."""
    if keep > 0:
        for _, f in list_checkpoints(run_dir)[:-keep]:
            f.unlink(missing_ok=True)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_compatible(ckpt: Checkpoint, *, config: Mapping[str, Any] | None = None,
                     dataset_hash: str | None = None, kind: str | None = None,
                     may_differ: Iterable[str] = ()) -> None:
    """Raise :class:`CheckpointError` naming every mismatch: kind, dataset hash, or config keys other than
    ``may_differ`` (dotted keys; a key ending in ``.*`` or a prefix ``a.`` covers its whole section)."""
    where = ckpt.path or "checkpoint"
    if kind is not None and ckpt.kind != kind:
        raise CheckpointError(f"{where} holds a {ckpt.kind!r} checkpoint, expected {kind!r}")
    if dataset_hash is not None and ckpt.dataset_hash != dataset_hash:
        raise CheckpointError(f"{where} was trained on dataset {ckpt.dataset_hash!r}, "
                              f"but the dataset given has content hash {dataset_hash!r}")
    if config is not None:
        allowed = [k.removesuffix("*") for k in may_differ]
        old, new = _flatten(ckpt.config), _flatten(config)
        diff = [k for k in sorted(set(old) | set(new)) if old.get(k, "<missing>") != new.get(k, "<missing>")
                and not any(k == a or (a.endswith(".") and k.startswith(a)) for a in allowed)]
        if diff:
            shown = ", ".join(f"{k}: {old.get(k, '<missing>')!r} -> {new.get(k, '<missing>')!r}"
                              for k in diff)
            raise CheckpointError(f"{where} has an incompatible config ({shown})")


# -- representations --------------------------------------------------------------------------------------

REPRESENTATION_KIND = "representation"


def load_representation(path: str | Path, device: str | torch.device = "cpu"):
    """A trained representation (``encode``, ``transition``) from a checkpoint file or run directory.

    Needs only the checkpoint: the model config stored in it rebuilds the architecture. The returned
    module is in eval mode; its ``delta_scaler`` attribute holds the dataset's Δ scaler state (or None) and
    ``dataset_hash`` the content hash of the data it was trained on.
    """
    from momo_rl.config import from_dict
    from momo_rl.models.config import ModelConfig
    from momo_rl.models.representation import make_representation

    ckpt = load_checkpoint(path, map_location=device)
    if ckpt.kind != REPRESENTATION_KIND:
        raise CheckpointError(f"{ckpt.path} holds a {ckpt.kind!r} checkpoint, not a representation")
    if "model" not in ckpt.config or "model" not in ckpt.state:
        raise CheckpointError(f"{ckpt.path} has no model config or weights")
    model = make_representation(from_dict(ModelConfig, ckpt.config["model"]), device=device)
    try:
        model.load_state_dict(ckpt.state["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt.path}: weights do not fit the stored model config: {e}") from e
    model.eval()
    model.delta_scaler = ckpt.scaler
    model.dataset_hash = ckpt.dataset_hash
    model.trained_steps = ckpt.step
    return model
